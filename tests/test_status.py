"""The live status line and the progress of waits: what is shown, how often, and where."""

import io

from pymavlink.dialects.v20 import common as mavlink2

from mavquad.offboard.loop import LoopStats
from mavquad.offboard.outputs import AUTOPILOTS
from mavquad.offboard.status import (
    PLAIN_PERIOD_S,
    PROGRESS_PERIOD_S,
    Progress,
    StatusLine,
    StatusSnapshot,
    status_text,
)

SNAPSHOT = StatusSnapshot(
    phase="helix",
    mode="OFFBOARD",
    armed=True,
    position_error_m=0.0123,
    tilt_deg=4.56,
    on_time_share=0.998,
    link_share=0.97,
)


class Clock:
    def __init__(self):
        self.now_s = 100.0

    def __call__(self):
        return self.now_s


class Terminal(io.StringIO):
    def isatty(self):
        return True


def test_status_text_shows_every_field_with_its_unit():
    text = status_text(SNAPSHOT)
    assert (
        text == "helix | OFFBOARD armed | error 12 mm | tilt 4.6 deg | on time 99.8 % | link 97 %"
    )
    unknown = StatusSnapshot("takeoff", "HOLD", False, None, float("nan"), None, None)
    assert status_text(unknown) == (
        "takeoff | HOLD disarmed | error n/a | tilt n/a | on time n/a | link n/a"
    )


def test_plain_stream_gets_a_line_every_plain_period():
    stream, clock = io.StringIO(), Clock()
    line = StatusLine(stream, clock=clock)
    for _ in range(int(3 * PLAIN_PERIOD_S * 10) + 1):  # 3 periods at 10 Hz
        line.update(SNAPSHOT)
        clock.now_s += 0.1
    lines = stream.getvalue().splitlines()
    assert len(lines) in (3, 4)  # at 0 s, 5 s, 10 s, 15 s (rounding of 0.1 s steps)
    assert all(x == "mavquad: " + status_text(SNAPSHOT) for x in lines)
    assert "\r" not in stream.getvalue()


def test_terminal_line_is_rewritten_in_place_each_second():
    stream, clock = Terminal(), Clock()
    line = StatusLine(stream, clock=clock)
    line.update(SNAPSHOT)
    clock.now_s += 0.5
    shorter = StatusSnapshot("landing", "HOLD", True, None, None, None, None)
    line.update(shorter)  # too soon
    clock.now_s += 0.6
    line.update(shorter)
    shown = stream.getvalue()
    assert shown.count("\r") == 2 and "\n" not in shown
    first, second = shown.split("\r")[1:]
    assert "helix" in first and "landing" in second
    assert len(second) == len(first)  # padded over the longer line it replaces
    line.end()
    assert stream.getvalue().endswith("\n")


def test_a_wait_whose_text_changes_is_one_wait_by_its_key():
    stream = io.StringIO()
    progress = Progress(stream)
    for tenth in range(0, 101):  # 10 s, the speed told changing every poll
        progress(f"the estimate to rest (it says {tenth / 100:.2f} m/s)", tenth / 10, 60.0, "rest")
    assert stream.getvalue().splitlines() == [
        "mavquad: waiting for the estimate to rest (it says 0.50 m/s): 5 s of 60 s",
        "mavquad: waiting for the estimate to rest (it says 1.00 m/s): 10 s of 60 s",
    ]


def test_quiet_shows_nothing():
    stream = Terminal()
    line = StatusLine(stream, quiet=True)
    line.update(SNAPSHOT)
    line.end()
    progress = Progress(stream, quiet=True)
    progress("heartbeat", 30.0, 60.0)
    assert stream.getvalue() == ""


def test_progress_at_most_once_a_period_and_not_for_short_waits():
    stream = io.StringIO()
    progress = Progress(stream)
    for tenth in range(0, 201):  # 20 s of waiting, polled at 10 Hz
        progress("a heartbeat on udpin:0.0.0.0:14540", tenth / 10, 60.0)
    lines = stream.getvalue().splitlines()
    assert lines == [
        f"mavquad: waiting for a heartbeat on udpin:0.0.0.0:14540: {s:.0f} s of 60 s"
        for s in (
            PROGRESS_PERIOD_S,
            2 * PROGRESS_PERIOD_S,
            3 * PROGRESS_PERIOD_S,
            4 * PROGRESS_PERIOD_S,
        )
    ]
    stream.truncate(0)
    stream.seek(0)
    for tenth in range(0, 61):  # a new wait, of 6 s: its own first line at 5 s
        progress("a heartbeat on udpin:0.0.0.0:14540", tenth / 10, 60.0)
    assert stream.getvalue().splitlines() == [
        f"mavquad: waiting for a heartbeat on udpin:0.0.0.0:14540: {PROGRESS_PERIOD_S:.0f} s of "
        "60 s"
    ]


def test_modes_are_named_for_every_autopilot():
    """Ours for the offboard and landing modes, pymavlink's for PX4's and ArduPilot's others
    (not a raw custom_mode such as 50593792), the number for the generic SITL's."""
    px4 = AUTOPILOTS[mavlink2.MAV_AUTOPILOT_PX4]
    ardupilot = AUTOPILOTS[mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA]
    generic = AUTOPILOTS[mavlink2.MAV_AUTOPILOT_GENERIC]

    def heartbeat(autopilot: int, custom_mode: int):
        flags = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        quadrotor = mavlink2.MAV_TYPE_QUADROTOR
        return mavlink2.MAVLink_heartbeat_message(quadrotor, autopilot, flags, custom_mode, 4, 3)

    assert px4.name_mode(heartbeat(mavlink2.MAV_AUTOPILOT_PX4, px4.custom_mode)) == "OFFBOARD"
    assert px4.name_mode(heartbeat(mavlink2.MAV_AUTOPILOT_PX4, 50593792)) == "LOITER"
    named = ardupilot.name_mode(heartbeat(mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 5))
    assert named == "LOITER"
    assert generic.name_mode(heartbeat(mavlink2.MAV_AUTOPILOT_GENERIC, 77)) == "mode 77"
    assert generic.name_mode(None) == "mode unknown"


def test_on_time_share_counts_skipped_ticks_as_due():
    """3 ticks run after 5 skipped: 5 of 8 due missed, never a share below 0."""
    stats = LoopStats(ticks=3, skipped_ticks=5, missed_deadlines=5)
    assert stats.on_time_share == 3 / 8
    assert LoopStats().on_time_share is None
