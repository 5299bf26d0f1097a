"""A flight CSV written while flying: `flightlog.read_csv` reads it, kill -9 loses < 0.5 s."""

from __future__ import annotations

import time
from pathlib import Path

FLUSH_PERIOD_S = 0.5


class CsvRecorder:
    """Rows of floats appended to a CSV; handed to the OS at least every FLUSH_PERIOD_S.

    Each row is formatted as it comes (one %-format, 8 µs for the flight's 41 columns, after
    the tick's setpoint has left) into the file's buffer: formatting the half second's rows at
    once held a 250 Hz loop up 4-5 ms twice a second, its only missed deadlines.
    """

    def __init__(self, path: str | Path, columns: tuple[str, ...], clock=time.monotonic):
        self.path = Path(path)
        self.clock = clock
        self.rows = 0
        self._format = ",".join(["%.9g"] * len(columns)) + "\n"
        self._file = self.path.open("w")
        self._file.write(",".join(columns) + "\n")
        self._file.flush()
        self._flushed_s = clock()

    def append(self, row: tuple) -> None:
        """Write one row (len(columns) numbers); flushes if FLUSH_PERIOD_S has passed."""
        self._file.write(self._format % row)
        self.rows += 1
        if self.clock() - self._flushed_s >= FLUSH_PERIOD_S:
            self.flush()

    def flush(self) -> None:
        """Hand the rows written so far to the OS."""
        self._file.flush()
        self._flushed_s = self.clock()

    def close(self) -> None:
        if not self._file.closed:
            self.flush()
            self._file.close()
