"""What a flight is asked to do, as one typed value: `Flight` reads this, never the command
line's namespace, so a flight can be set up from code (or a test) as from `mavquad fly`."""

from __future__ import annotations

from dataclasses import dataclass, fields

from mavquad.planning.trajectories import TAKEOFF_ALTITUDE_M


@dataclass(frozen=True)
class FlightOptions:
    """The supervisor's settings of one flight (`mavquad fly --help` says what each does)."""

    connect: str = "udpin:0.0.0.0:14540"
    target_system: int = 1
    heartbeat_timeout_s: float = 10.0
    telemetry_delay_ms: float | None = None  # None: measured with TIMESYNC
    lockstep: bool = False
    trajectory: str = "hover"
    duration: float | None = None  # s in the pattern; None: its own
    takeoff_altitude_m: float = TAKEOFF_ALTITUDE_M
    pattern_frame: str = "ned"  # or "heading": turned to the vehicle's heading
    output: str = "auto"
    attitude_p: tuple[float, float, float] | None = None  # None: read from the autopilot
    set_guid_options: bool = False
    takeover: str = "hold"  # an airborne vehicle: hold it where it is, or refuse
    end: str = "land"  # or "hold": hand back in the air
    inject_fault: tuple[str, float] | None = None  # (kind, flight time s), for the tests
    quiet: bool = False

    @classmethod
    def from_args(cls, args) -> FlightOptions:
        """The options of a parsed `mavquad fly` command line."""
        return cls(**{f.name: getattr(args, f.name) for f in fields(cls)})
