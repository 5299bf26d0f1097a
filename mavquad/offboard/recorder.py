"""A flight CSV written while flying: `flightlog.read_csv` reads it, kill -9 loses < 0.5 s."""

from __future__ import annotations

import time
from pathlib import Path

FLUSH_PERIOD_S = 0.5


class CsvRecorder:
    """Rows of floats appended to a CSV; handed to the OS at least every FLUSH_PERIOD_S.

    Rows are kept as tuples and formatted only when flushed, so a control tick pays for an
    append, not for text formatting.
    """

    def __init__(self, path: str | Path, columns: tuple[str, ...], clock=time.monotonic):
        self.path = Path(path)
        self.clock = clock
        self.rows = 0
        self._pending: list[tuple] = []
        self._file = self.path.open("w")
        self._file.write(",".join(columns) + "\n")
        self._file.flush()
        self._flushed_s = clock()

    def append(self, row: tuple) -> None:
        """Queue one row (len(columns) numbers); flushes if FLUSH_PERIOD_S has passed."""
        self._pending.append(row)
        self.rows += 1
        if self.clock() - self._flushed_s >= FLUSH_PERIOD_S:
            self.flush()

    def flush(self) -> None:
        """Write the queued rows and hand them to the OS."""
        self._file.writelines(",".join(f"{v:.9g}" for v in row) + "\n" for row in self._pending)
        self._file.flush()
        self._pending.clear()
        self._flushed_s = self.clock()

    def close(self) -> None:
        if not self._file.closed:
            self.flush()
            self._file.close()
