"""What `mavquad fly` tells the pilot while it runs: a live status line and progress of waits.

Both write to stderr (stdout keeps the summary).  They take plain values, not the Flight, so
the supervisor hands them a snapshot and they can be tested alone; `--quiet` turns both off.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from typing import TextIO

TTY_PERIOD_S = 1.0  # a terminal's line is rewritten in place this often
PLAIN_PERIOD_S = 5.0  # a pipe or file gets a whole line this often, so logs stay short
PROGRESS_PERIOD_S = 5.0  # a wait says how long it has waited at most this often


@dataclass(frozen=True)
class StatusSnapshot:
    """The flight as the status line shows it (None: not known yet)."""

    phase: str  # mission segment: takeoff, step, helix, landing, ...
    mode: str  # the autopilot's mode name, as HEARTBEAT shows it
    armed: bool
    position_error_m: float | None  # |position - reference|
    tilt_deg: float | None
    on_time_share: float | None  # of ticks due so far, the share run before their deadline
    link_share: float | None  # of telemetry expected lately, the share that arrived


def status_text(snapshot: StatusSnapshot) -> str:
    """One line, fixed field order, each field with its unit."""
    s = snapshot
    fields = (
        s.phase,
        f"{s.mode} {'armed' if s.armed else 'disarmed'}",
        f"error {_number(s.position_error_m, 1e3, 'mm', 0)}",
        f"tilt {_number(s.tilt_deg, 1, 'deg', 1)}",
        f"on time {_number(s.on_time_share, 100, '%', 1)}",
        f"link {_number(s.link_share, 100, '%', 0)}",
    )
    return " | ".join(fields)


def _number(value: float | None, scale: float, unit: str, decimals: int) -> str:
    if value is None or not math.isfinite(value):
        return "n/a"
    return f"{value * scale:.{decimals}f} {unit}"


class StatusLine:
    """Renders StatusSnapshots on a stream: rewritten in place on a terminal about once a
    second, a plain line every PLAIN_PERIOD_S otherwise, nothing when quiet."""

    def __init__(self, stream: TextIO | None = None, quiet: bool = False, clock=time.monotonic):
        self.stream = stream if stream is not None else sys.stderr
        self.quiet, self.clock = quiet, clock
        self.tty = self.stream.isatty()
        self.period_s = TTY_PERIOD_S if self.tty else PLAIN_PERIOD_S
        self._shown_s = -math.inf
        self._width = 0  # of the line on the terminal now (0: the cursor is at a line start)
        global _active
        _active = self

    def update(self, snapshot: StatusSnapshot) -> None:
        """Show snapshot if a period has passed since the last line shown."""
        now = self.clock()
        if self.quiet or now - self._shown_s < self.period_s:
            return
        self._shown_s = now
        text = "mavquad: " + status_text(snapshot)
        if self.tty:  # pad over the longer line it replaces
            self.stream.write("\r" + text.ljust(self._width))
            self._width = len(text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def end(self) -> None:
        """End the line in place so that what is printed next starts on its own line."""
        if self._width:
            self.stream.write("\n")
            self.stream.flush()
            self._width = 0


def progress_text(what: str, waited_s: float, timeout_s: float) -> str:
    return f"mavquad: waiting for {what}: {waited_s:.0f} s of {timeout_s:g} s"


class Progress:
    """`progress(what, waited_s, timeout_s)`: a line for a long wait, at most one per
    PROGRESS_PERIOD_S of it, the first after PROGRESS_PERIOD_S (short waits stay silent).
    A wait is known by its key, what unless told: a text that changes as it goes (a speed it
    reports) is still one wait."""

    def __init__(self, stream: TextIO | None = None, quiet: bool = False):
        self.stream, self.quiet = stream, quiet
        self._next_s: dict[str, float] = {}  # per wait: the waited time of its next line

    def __call__(self, what: str, waited_s: float, timeout_s: float, key: str = "") -> None:
        key = key or what
        due_s = self._next_s.get(key, PROGRESS_PERIOD_S)
        if waited_s < due_s - PROGRESS_PERIOD_S:  # waited less than last time: a new wait
            due_s = PROGRESS_PERIOD_S
        if self.quiet or waited_s < due_s:
            self._next_s[key] = due_s
            return
        self._next_s[key] = waited_s + PROGRESS_PERIOD_S
        stream = self.stream if self.stream is not None else sys.stderr
        print(progress_text(what, waited_s, timeout_s), file=stream, flush=True)


_active: StatusLine | None = None  # the status line of this process, if one was made


def end_status_line() -> None:
    """Before a message on stderr: end the status line in place, if one is showing."""
    if _active is not None:
        _active.end()
