"""How the SITL makes its counters visible without letting a flood of input flood its output.

Rejection summaries go out as STATUSTEXT at most once per period and only when they changed;
per-event texts (a refused command) pass a Throttle; the machine-readable counters are a JSON
file replaced atomically, so a reader never sees half of it.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

from mavquad.mavlink.stats import LinkStats
from sitl.counters import pairs

LINK_REJECTIONS = (  # LinkStats fields that count input the link refused
    "rx_bad_crc",
    "rx_bad_signature",
    "rx_replayed",
    "rx_unsigned_rejected",
    "rx_mavlink1",
    "rx_unknown_id",
    "rx_other_errors",
    "rx_junk_bytes",
    "rx_queue_overflow",
)


def link_rejections(stats: LinkStats) -> dict[str, int]:
    """The nonzero refusal counters of a link, without their rx_ prefix."""
    counts = {name: getattr(stats, name) for name in LINK_REJECTIONS}
    return {name.removeprefix("rx_"): n for name, n in counts.items() if n}


def link_rejection_line(name: str, stats: LinkStats) -> str | None:
    """e.g. 'Link offboard rejected: bad_crc=3 junk_bytes=120', None when nothing was refused."""
    counts = link_rejections(stats)
    return f"Link {name} rejected: {pairs(counts)}" if counts else None


class ChangedLines:
    """Hands out the keyed lines that changed since last time, at most once per period_s."""

    def __init__(self, period_s: float) -> None:
        self.period_s = period_s
        self._sent: dict[str, str] = {}
        self._last_s = -math.inf

    def due(self, now_s: float, lines: dict[str, str]) -> list[str]:
        if now_s - self._last_s < self.period_s:
            return []
        changed = [text for key, text in lines.items() if self._sent.get(key) != text]
        if changed:
            self._last_s = now_s
            self._sent.update(lines)
        return changed


class Throttle:
    """At most `limit` events pass per window of period_s."""

    def __init__(self, limit: int, period_s: float) -> None:
        self.limit, self.period_s = limit, period_s
        self._window_start_s = -math.inf
        self._passed = 0

    def allow(self, now_s: float) -> bool:
        if now_s - self._window_start_s >= self.period_s:
            self._window_start_s, self._passed = now_s, 0
        if self._passed < self.limit:
            self._passed += 1
            return True
        return False


def write_json(path: str | Path, data: dict) -> None:
    """Replace path with data as JSON (write a temporary file, then rename over it)."""
    path = Path(path)
    temporary = path.with_name(f".{path.name}.tmp")
    temporary.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    os.replace(temporary, path)
