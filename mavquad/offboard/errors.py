"""How a `mavquad fly` ends early, and the exit status of each way.

Exit status: 0 flown, 1 refused or lost (EXIT_REFUSED), 2 bad input or no vehicle (EXIT_USAGE),
3 the guard tripped (EXIT_GUARD), 4 interrupted by a signal (EXIT_INTERRUPTED); the whole
contract is in `mavquad.offboard.flight`'s docstring.
"""

from __future__ import annotations

EXIT_REFUSED, EXIT_USAGE, EXIT_GUARD, EXIT_INTERRUPTED = 1, 2, 3, 4


class FlightError(Exception):
    """A flight that cannot go on; `code` is the exit status."""

    def __init__(self, message: str, code: int = EXIT_REFUSED, hand_back: bool = True):
        super().__init__(message)
        self.code = code
        self.hand_back = hand_back  # False: the vehicle is not ours to land (another pilot)


class GuardTripped(FlightError):
    """The guard found the flight outside its envelope."""

    def __init__(self, reason: str):
        super().__init__(f"guard tripped: {reason}", EXIT_GUARD)


class Interrupted(Exception):
    """A signal arrived before take-off."""


class EmergencyStopped(Exception):
    """SIGQUIT: the vehicle was disarmed where it was (forced)."""


class LinkLost(FlightError):
    """No HEARTBEAT for --heartbeat-timeout-s: the autopilot's own failsafe has the vehicle."""

    def __init__(self, lost_s: float):
        super().__init__(
            f"no heartbeat for {lost_s:g} s: the link is lost; the autopilot's own failsafe "
            "has the vehicle",
            hand_back=False,
        )
