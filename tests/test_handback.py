"""The hand-back ladder against `mavquad-sitl` autopilots that will not land: LAND refused,
LAND unanswered, a landing that never disarms, a land detector that never fires; an
exception in the telemetry handler, a non-finite command, SIGQUIT in the hand-back.  Each
ends with the vehicle landed and disarmed (SIGQUIT: disarmed), the documented exit status and
the reason in summary.json.

Lockstep: the flights are the same on a loaded host (the SITL's time waits for our setpoints;
once they stop, it runs on after its lockstep timeout).  The SITL's px4 profile ends a flight
in its own LAND, as PX4 and ArduPilot do; the generic one is landed by mavquad itself.
"""

from __future__ import annotations

import signal

from sitl_harness import Watched

HOVER = ("--trajectory", "hover", "--duration", "2", "--lockstep")
PX4 = ("--profile", "px4", "--lockstep")
GENERIC = ("--profile", "generic", "--lockstep")
NO_FAILSAFE_LANDING = ("--hold-before-land-s", "600")  # its failsafe must not land it for us


def landed_and_disarmed(flight: Watched) -> dict:
    """The SITL's own state once disarmed: on the ground (its truth), for at most 10 s."""
    stats = flight.vehicle(lambda s: not s["armed"], timeout_s=10.0)
    assert stats["on_ground"], stats
    return stats


def test_land_refused_mavquad_lands_it_itself(watched):
    flight = watched(*PX4, "--refuse-land", *NO_FAILSAFE_LANDING)
    assert flight.run(*HOVER) == 0, flight.stderr()
    summary = flight.summary()
    assert summary["landed_by"] == "mavquad"
    assert summary["handback"][:3] == ["landing: AUTO.LAND: MAV_RESULT_DENIED"] * 3
    assert "the autopilot did not land it: mavquad lands it" in summary["handback"]
    assert summary["states"][-1][1] == "done"
    landed_and_disarmed(flight)


def test_land_unanswered_mavquad_lands_it_itself(watched):
    flight = watched(*PX4, "--ignore-land", *NO_FAILSAFE_LANDING)
    assert flight.run(*HOVER) == 0, flight.stderr()
    summary = flight.summary()
    assert summary["landed_by"] == "mavquad"
    assert summary["handback"][:3] == ["landing: AUTO.LAND: no answer"] * 3
    landed_and_disarmed(flight)


def test_a_landing_that_never_disarms_is_disarmed_on_the_ground(watched):
    flight = watched(*PX4, "--never-disarm")
    assert flight.run(*HOVER) == 0, flight.stderr()
    summary = flight.summary()
    assert summary["landed_by"] == "autopilot"
    assert "on the ground 5 s and still armed: disarming" in summary["handback"]
    landed_and_disarmed(flight)


def test_a_land_detector_that_never_fires_is_forced_to_disarm_on_the_ground(watched):
    """As ArduPilot after a hard landing: its LAND never ends and every disarm is refused as
    in flight; mavquad lands it itself and forces the disarm once it rests on the ground."""
    flight = watched(*PX4, "--land-undetected")
    assert flight.run(*HOVER) == 0, flight.stderr()
    summary = flight.summary()
    assert summary["landed_by"] == "mavquad"
    assert "on the ground 5 s and still armed: disarming" in summary["handback"]
    assert summary["handback"][-2:] == [
        "our landing: disarm refused: MAV_RESULT_TEMPORARILY_REJECTED: the vehicle is armed; "
        "resting on the ground: forcing the disarm",
        "mavquad landed and disarmed the vehicle",
    ]
    landed_and_disarmed(flight)


def test_an_exception_in_the_telemetry_handler_hands_back(watched):
    """The handler raises once (injected) 3 s into the flight: exit 1 (an error in flight,
    handed back), the autopilot's hold, then its LAND, which lands and disarms."""
    flight = watched(*GENERIC)
    assert flight.run(*HOVER, "--inject-fault", "telemetry@3") == 1, flight.stderr()
    summary = flight.summary()
    assert summary["outcome"] == "error"
    assert summary["outcome_reason"] == (
        "the telemetry handler raised RuntimeError: injected fault in the telemetry handler"
    )
    # the handler's error ended it (the reason above), not a telemetry timeout.  In lockstep
    # the sample it raised on is lost and the vehicle waits for that tick's setpoint, so the
    # flight's clock mostly stands still while the error is pending: this bounds when the
    # fault went in, at the first supervisor period (50 ms of wall time) past 3 s, 0.4 s of
    # flight time at lockstep's 8x (measured 3.19-3.64 s)
    assert 3.0 <= summary["ended_at_s"] < 4.5
    assert summary["handback"][:2] == [
        "handing back: HOLD: MAV_RESULT_ACCEPTED",
        "handing back: LAND: MAV_RESULT_ACCEPTED",
    ]
    assert summary["landed_by"] == "autopilot"
    landed_and_disarmed(flight)


def test_a_non_finite_command_trips_the_guard_and_is_never_sent(watched):
    """The controller's command turns NaN (its reference poisoned, injected) 3 s in: the guard
    trips (exit 3) and the vehicle never receives it (the SITL counts every non-finite
    setpoint it refuses); the autopilot lands it."""
    flight = watched(*GENERIC)
    fault = ("--inject-fault", "nan-command@3", "--controller", "lqr")
    assert flight.run(*HOVER, *fault) == 3, flight.stderr()
    summary = flight.summary()
    assert summary["outcome"] == "guard"
    assert summary["outcome_reason"] == "guard tripped: the controller's command is not finite"
    stats = landed_and_disarmed(flight)
    assert stats["rejected"].get("setpoint", {}).get("nan", 0) == 0, stats["rejected"]
    assert summary["landed_by"] == "autopilot"


def test_sigquit_in_the_hand_back_disarms_at_once(watched):
    """LAND unanswered, so the hand-back is still asking for it when SIGQUIT comes: the
    vehicle is disarmed (forced) where it is, exit 4."""
    flight = watched(*PX4, "--ignore-land", *NO_FAILSAFE_LANDING)
    flight.start(*HOVER)
    flight.pump_until(lambda: "landing: AUTO.LAND: no answer" in flight.stderr(), 120.0)
    flight.proc.send_signal(signal.SIGQUIT)
    assert flight.finish() == 4, flight.stderr()
    assert "SIGQUIT: emergency stop, disarming now" in flight.stderr()
    assert not flight.vehicle(lambda s: not s["armed"], timeout_s=5.0)["armed"]
    assert flight.summary()["outcome_reason"] == "SIGQUIT: emergency stop"
