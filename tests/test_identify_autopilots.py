"""`mavquad identify` on real autopilots' flights: ArduCopter 4.6.2 and PX4 1.15 SIH (../shared).

The user's story of issue 14: the first flight is flown with a vehicle file that is wrong (the
default: ArduPilot's "+" model needs a hover share of 0.369 and PX4's SIH 0.490 where the
default says 0.500), `mavquad identify` fits a file from that flight's folder, and that file
flies the step with nothing left to learn and at least as well as the default did (which
learns the hover thrust in its take-off since issue 14, so it is no longer far worse).  (That
identify finds each autopilot's hover
thrust and fits its rate loop on its own clock from the default file's demo flight is checked
in tests/test_ardupilot.py and tests/test_px4.py, which `make test` runs; this module is run
by hand: its four flights an autopilot take about 2 min more.)

A default file that never holds a hover leaves nothing to identify from ("no usable hover",
as it should); then the matched file's hover is identified from instead, with the default as
the base, so the rest of the story is still flown.  The step is judged only if the SITL kept
real time: starved (a busy host), its clock ran at 0.36 x real time in a measured flight and
both files tripped the guard in the take-off.

Each autopilot boots here on an instance of its own (ArduPilot 5, PX4 5: ports 25510-25539),
not the session's (tests/autopilots.py), so this module may run beside test_ardupilot.py and
test_px4.py; its SITLs are stopped by their pids when the module ends.
"""

from __future__ import annotations

import json
import os
import subprocess

import autopilots
import numpy as np
import pytest
from autopilots import ARDUPILOT, PX4
from pymavlink import mavutil

pytestmark = [pytest.mark.autopilot, pytest.mark.slow]
FLIGHT_TIMEOUT_S = 240.0  # a first flight waits ~42 s (ArduPilot) for the estimate after the boot
KINDS = {
    "ardupilot": autopilots.on_instance(ARDUPILOT, 5, 25510),
    "px4": autopilots.on_instance(PX4, 5, 25520),
}
STARVED_SHARE = 0.5  # of the ticks on time: below, the flight is the host's, not the file's
VEHICLES = {"ardupilot": ARDUPILOT.vehicle, "px4": PX4.vehicle}


@pytest.fixture(scope="module", params=["ardupilot", "px4"])
def flights(request, tmp_path_factory):
    """The user's story flown once per autopilot: the default file's hover (its folder is what
    is identified from), the default's step, the identified file's step."""
    kind = KINDS[request.param]
    if kind.folder() is None:
        pytest.skip(kind.skip_reason())
    root = tmp_path_factory.mktemp(kind.name)
    sitl = autopilots.AutopilotSitl(kind)
    try:
        codes = {"default-hover": _fly(sitl, root / "default-hover", "default", "hover")}
        done = _identify(root / "default-hover", root / "identified.toml")
        if done.returncode != 0:  # the default never held a hover (PX4's roll limit cycle,
            # measured): identify from the matched file's hover, the default as the base
            matched = str(VEHICLES[kind.name])
            codes["matched-hover"] = _fly(sitl, root / "matched-hover", matched, "hover")
            done = _identify(root / "matched-hover", root / "identified.toml")
        if done.returncode == 0:
            codes["default-step"] = _fly(sitl, root / "default-step", "default", "step")
            identified = str(root / "identified.toml")
            codes["identified-step"] = _fly(sitl, root / "identified-step", identified, "step")
    finally:
        sitl.stop()
    return kind.name, root, done, codes


def _fly(sitl, log_dir, vehicle: str, trajectory: str) -> tuple[int, str]:
    """One flight with vehicle file `vehicle`; (exit status, stderr).  A flight whose loop
    was starved skips the module's tests (`_starved`): it says nothing of the vehicle file."""
    extra = ("--set-guid-options",) if sitl.kind.name == "ardupilot" else ()
    proc = autopilots.fly(sitl, log_dir, "--vehicle", vehicle, "--trajectory", trajectory, *extra)
    code, _, err = autopilots.finish(proc, FLIGHT_TIMEOUT_S)
    if reason := _starved(log_dir):
        pytest.skip(f"{sitl.kind.name}: {vehicle} {trajectory}: {reason}")
    return code, err


def _starved(log_dir) -> str | None:
    """Why the flight's control loop was starved by the host, None if it was not.

    Measured here (load 5-9 on 2 cores): all 9 flights with under STARVED_SHARE of their
    ticks on time tripped the guard 0.7-2.7 s into the take-off at 66-87 deg of estimated
    tilt (measured tilt under 1 deg), the matched vehicle files as well as the default; all
    5 with 0.76 or more flew on."""
    try:
        summary = json.loads((log_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    share = summary.get("deadline_share")
    if share is None or share >= STARVED_SHARE:
        return None
    return (
        f"the host starved the control loop: {share:.0%} of {summary['ticks']} ticks on time, "
        f"{summary['missed_deadlines']} deadlines missed (load {os.getloadavg()[0]:.1f})"
    )


def _identify(log_dir, out) -> subprocess.CompletedProcess:
    """`mavquad identify` with the default file as the base (the user's story), whichever file
    the folder's flight was flown with."""
    return autopilots.identify_cli(log_dir, out, "--vehicle", "default")


def _worst_overshoot(log_dir) -> float | None:
    """The step's worst overshoot (%), None if the flight did not fly the step to the end."""
    summary = json.loads((log_dir / "summary.json").read_text())
    steps = summary.get("step") or {}
    values = [s.get("overshoot_pct") for s in steps.values()]
    if summary.get("outcome") != "flown" or not values or any(v is None for v in values):
        return None
    return max(values)


def _slowest_vehicle_clock(log_dir) -> float:
    """The slowest rate of the vehicle's clock (ATTITUDE.time_boot_ms) against the wall clock
    of the tlog over 2 s windows: a SITL starved by a busy host runs slower than real time
    (measured 0.36 with a load of 8 on 2 cores), its arming and spool-up outlast what mavquad
    waits, and the take-off is flown against a vehicle not yet flying (README of the lead)."""
    reader = mavutil.mavlink_connection(str(log_dir / "flight.tlog"))
    stamps = []
    while (msg := reader.recv_match(type="ATTITUDE")) is not None:
        stamps.append((msg._timestamp, msg.time_boot_ms * 1e-3))
    reader.close()
    wall, boot = np.array(stamps).T
    rates = []
    for start in np.arange(wall[0], wall[-1] - 2.0, 2.0):
        inside = (wall >= start) & (wall < start + 2.0)
        if inside.sum() > 10:
            rates.append(np.polyfit(wall[inside], boot[inside], 1)[0])
    return float(min(rates))


OVERSHOOT_NOISE_PCT = 1.0  # two files' steps on ArduPilot: worst axis 1.57 / 1.75 % (x 0.6 /
# 0.2, y 1.6 / 0.9, z 1.4 / 1.75): the noise between flights, not the files
LEARNED_SCALE_TOLERANCE = 0.03  # measured 1.001 (ArduPilot), 1.004 (PX4); default 0.739, 0.991


def test_the_identified_file_needs_no_learning_and_flies_the_step_as_well(flights):
    """The hover thrust learned with the identified file is the file's own; its step's worst
    overshoot is the default's or better, but for the flights' noise (a default flight that
    does not finish counts as worse than any that does).  Judged only on flights the SITL kept
    real time in (>= 0.8 in every 2 s): on a starved host both files trip the guard in the
    take-off (measured: ArduPilot at 0.36 x real time, identified file, 79 deg of estimated
    tilt with 0.1 deg measured)."""
    name, root, done, codes = flights
    assert done.returncode == 0, done.stderr
    slowest = min(_slowest_vehicle_clock(root / n) for n in ("default-step", "identified-step"))
    if slowest < 0.8:
        pytest.skip(f"the {name} SITL ran at {slowest:.2f} x real time: no flight to judge")
    code, err = codes["identified-step"]
    assert code == 0, err[-3000:]
    learned = json.loads((root / "identified-step" / "summary.json").read_text())
    assert learned["hover_thrust_scale"] == pytest.approx(1.0, abs=LEARNED_SCALE_TOLERANCE)
    default_worst = _worst_overshoot(root / "default-step")
    identified_worst = _worst_overshoot(root / "identified-step")
    assert identified_worst is not None
    assert default_worst is None or identified_worst < default_worst + OVERSHOOT_NOISE_PCT
