"""Identify a vehicle from one `mavquad fly --log` folder: hover thrust and inner-loop response.

A user's vehicle file is never quite right, and the controller models exactly two things of the
vehicle between its command and the motion: the thrust that holds it up and how fast a command
turns into body rates.  This estimates both from a short flight and writes the base vehicle file
with the corrected numbers:

- hover thrust share: the normalized collective thrust (`Mixer.normalize`) that held altitude,
  averaged over steady hover ticks of flight.csv, gives the effective mass
  share · 4 f_max / g (the mass that the base's thrust normalization needs);
- inner loop, per axis, while airborne:
  - ``actuator`` output: the rotor commands of flight.csv through a rotor speed lag (thrust ∝
    speed², as `mavquad.sim.physics` models rotors) drive ω̇ with a gain b per normalized torque:
    the lag is the motor time constant, torque_scale / b the effective inertia;
  - ``rates`` output: the body-rate setpoints sent and the ATTITUDE (or ODOMETRY) rates
    received (flight.tlog), both put on the vehicle's clock by the tlog's own per-message wall
    stamps (`_vehicle_clock`: an autopilot's boot time and mavquad's clock are unrelated):
    ω = lag(ω_sp delayed), the autopilot's closed rate loop.  It is
    reported, not written: on mavquad-sitl's px4 profile that lag (25-28 ms) flew the step worse
    than the plant's motor lag (70 ms), which is what the rates output's lead needs
    (`mavquad.offboard.outputs`), and the offboard side cannot see it through the rate loop.

The lag is first order, fitted by scipy.optimize.least_squares for each dead time of 0..10 ticks;
the best fit wins.  With rotor speed lagged and thrust ∝ speed² (the model of
`mavquad.sim.physics`), a rotor that oscillates delivers less than its mean command: with the
actuator output the delivered share is computed through that model.  The attitude output
sends no rates: only the hover share is identified from it.

The file written always loads and describes a physical body (`identified_vehicle`): effective
inertias fitted per axis (or fitted beside the base's values for axes the flight did not
excite) can break the triangle inequality, and are then moved onto it, the base's values
first; a hover share that would leave no thrust to steer with is capped.  The file's comments
say what was moved and why.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from pymavlink import mavutil
from scipy.optimize import least_squares
from scipy.signal import lfilter

from mavquad.analysis.flightlog import read_csv
from mavquad.analysis.tlog import of_vehicle, vehicle_system
from mavquad.core.mixer import Mixer
from mavquad.core.vehicle import GRAVITY_MPS2, Vehicle, vehicle_toml

AXES = ("roll", "pitch", "yaw")
NEEDED_COLUMNS = ("t", "z", "vz", "roll", "pitch", "p", "q", "r", "thrust_n", "m1", "m2")
NEEDED_COLUMNS += ("m3", "m4", "force_z_hat", "safe")
HOVER_MIN_S = 1.0  # fewer steady (or airborne) seconds are no hover to average
HOVER_VZ_MPS = 0.05  # steady: vertical speed below this,
HOVER_TILT_RAD = math.radians(10.0)  # level within this (PX4 SIH hovers at 5.7 deg median tilt,
# with its own file: within 3 deg it held 26 ticks of a 6 s hover at 50 Hz, within 10: 122),
AIRBORNE_M = 0.2  # and this far above the start height
MAX_DEAD_TICKS = 10
EXCITED_RATE_RADPS = 0.05  # an axis whose rates stay below this RMS is not identified
MIN_FIT = 0.5  # nor one whose fit explains less than this share of the variance
LAG_BOUNDS_S = (1e-3, 2.0)
MAX_HOVER_SHARE = 0.9  # a hover share above this leaves no thrust to steer with
TRIANGLE_MARGIN = 1e-4  # relative: a projected inertia stays this far inside the inequality
CLOCK_WINDOW_S = 2.0  # real time: the fastest arrival in each window of this gives the offset


class IdentifyError(ValueError):
    """A log folder that cannot be identified from (missing files, columns, or hover)."""


@dataclass(frozen=True)
class AxisFit:
    """One axis's inner-loop response: first-order lag, dead time, gain (actuator output)."""

    axis: str
    lag_s: float
    dead_time_s: float
    gain: float  # rad/s² per normalized torque (actuator); 1 for a rate loop
    fit: float  # share of the measured variance explained (1 = perfect)
    rate_rms_radps: float


@dataclass(frozen=True)
class Identification:
    hover_share: float
    hover_ticks: int
    force_z_hat_n: float  # mean estimated external force over the hover ticks (N, NED down)
    output: str
    axes: dict[str, AxisFit]  # only the identified axes


def _flight_table(log_dir: Path) -> dict[str, np.ndarray]:
    path = log_dir / "flight.csv"
    if not path.is_file():
        raise IdentifyError(f"{log_dir}: no flight.csv (a folder written by `mavquad fly --log`)")
    log = read_csv(path)
    missing = [c for c in NEEDED_COLUMNS if c not in log]
    if missing:
        raise IdentifyError(f"{path}: missing column(s): {', '.join(missing)}")
    return log


def _tlog_series(path: Path) -> tuple[str, dict[str, np.ndarray]]:
    """(output kind, series) from a tlog: setpoint commands u_*, rates w_*, heights z, times.

    Every series is on the vehicle's clock (its time_boot_ms).  The setpoints' own time
    stamps are not: mavquad stamps them with its clock or the sample's, and an autopilot's
    boot time starts long before mavquad does, so they are placed by the tlog's per-message
    wall-clock stamp (`msg._timestamp`, written as each was sent) through `_vehicle_clock`.
    """
    if not path.is_file():
        raise IdentifyError(f"{path.parent}: no flight.tlog")
    rows = _tlog_rows(path)
    if rows["SET_ACTUATOR_CONTROL_TARGET"]:
        output, commands = "actuator", rows["SET_ACTUATOR_CONTROL_TARGET"]
    elif rows["SET_ATTITUDE_TARGET"]:
        output, commands = "rates", rows["SET_ATTITUDE_TARGET"]
    elif rows["attitude_setpoints"]:
        return "attitude", {}
    else:
        raise IdentifyError(
            f"{path}: no setpoints (SET_ACTUATOR_CONTROL_TARGET, SET_ATTITUDE_TARGET)"
        )
    rates = rows["ATTITUDE"] if len(rows["ATTITUDE"]) >= 2 else rows["ODOMETRY"]
    heights = rows["LOCAL_POSITION_NED"] if len(rows["LOCAL_POSITION_NED"]) >= 2 else []
    heights = heights or rows["odometry_z"]
    if len(rates) < 2 or len(heights) < 2:
        raise IdentifyError(
            f"{path}: no ATTITUDE or LOCAL_POSITION_NED (nor ODOMETRY) from the vehicle"
        )
    w = np.array(rates)  # wall s, boot s, p, q, r
    lockstep = _lockstep(path.parent)
    u = np.array(commands)  # wall s, three commands
    u[:, 0] = _vehicle_clock(u[:, 0], w[:, 0], w[:, 1], lockstep)
    inside = (u[:, 0] >= w[0, 1]) & (u[:, 0] <= w[-1, 1])
    series = {
        "u": u[inside],
        "w": w[:, 1:],
        "z": np.array(heights),
    }
    return output, series


def _tlog_rows(path: Path) -> dict[str, list]:
    """The tlog's setpoints (wall-clock stamped) and vehicle messages (wall and boot stamped),
    up to the first time_boot_ms that goes back (a restarted vehicle); the flown vehicle's
    only (`vehicle_system`)."""
    system = vehicle_system(path)
    log = mavutil.mavlink_connection(str(path))
    types = ["SET_ACTUATOR_CONTROL_TARGET", "SET_ATTITUDE_TARGET", "ATTITUDE"]
    types += ["LOCAL_POSITION_NED", "ODOMETRY"]
    rows = {name: [] for name in types}
    rows["attitude_setpoints"], rows["odometry_z"] = [], []
    while (msg := log.recv_match(type=types)) is not None:
        kind, wall = msg.get_type(), float(msg._timestamp)
        if not of_vehicle(msg, system):
            continue
        if kind == "SET_ACTUATOR_CONTROL_TARGET":
            rows[kind].append((wall, *msg.controls[:3]))
        elif kind == "SET_ATTITUDE_TARGET":
            if msg.type_mask & 7 == 0:  # rates used (the attitude and safe setpoints: none)
                rate = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
                rows[kind].append((wall, *rate))
            else:
                rows["attitude_setpoints"].append(wall)
        elif kind in ("ATTITUDE", "ODOMETRY"):
            boot = msg.time_boot_ms * 1e-3 if kind == "ATTITUDE" else msg.time_usec * 1e-6
            if rows[kind] and boot < rows[kind][-1][1]:
                break  # the vehicle restarted: its clock went back
            rows[kind].append((wall, boot, msg.rollspeed, msg.pitchspeed, msg.yawspeed))
            if kind == "ODOMETRY":
                rows["odometry_z"].append((boot, msg.z))
        else:
            rows[kind].append((msg.time_boot_ms * 1e-3, msg.z))
    log.close()
    return rows


def _lockstep(log_dir: Path) -> bool:
    """Whether the flight was flown in lockstep (summary.json); not known: real time."""
    try:
        return bool(json.loads((log_dir / "summary.json").read_text()).get("lockstep"))
    except (OSError, ValueError, AttributeError):
        return False


def _vehicle_clock(
    wall_s: np.ndarray, vehicle_wall_s: np.ndarray, vehicle_boot_s: np.ndarray, lockstep: bool
) -> np.ndarray:
    """Wall-clock times (the tlog's stamps) on the vehicle's clock, by its messages' stamps.

    Lockstep: the vehicle's clock stops while it waits for us, so each of our messages lies
    between the vehicle's messages it was sent between (the tlog's order): interpolated.
    Real time: a message arrives its transit after it was stamped, which jitters with a
    busy host, so the offset wall - boot is taken at its fastest arrival (the minimum) in
    each CLOCK_WINDOW_S and interpolated between windows (this follows a vehicle clock that
    drifts from the wall clock, as a SITL that runs slower than real time does).
    """
    boot = np.maximum.accumulate(vehicle_boot_s)
    if lockstep:
        return np.interp(wall_s, vehicle_wall_s, boot)
    offset = vehicle_wall_s - boot
    edges = np.arange(vehicle_wall_s[0], vehicle_wall_s[-1] + CLOCK_WINDOW_S, CLOCK_WINDOW_S)
    bins = np.clip(np.searchsorted(edges, vehicle_wall_s, side="right") - 1, 0, len(edges) - 1)
    centres, fastest = [], []
    for b in np.unique(bins):
        members = np.flatnonzero(bins == b)
        centres.append(float(vehicle_wall_s[members].mean()))
        fastest.append(float(offset[members].min()))
    return wall_s - np.interp(wall_s, centres, fastest)


def _airborne(height_m: np.ndarray, dt: float) -> slice:
    """The ticks from the first to the last more than AIRBORNE_M above the start height."""
    airborne = np.flatnonzero(height_m > AIRBORNE_M)
    if len(airborne) * dt < HOVER_MIN_S:
        raise IdentifyError(f"less than {HOVER_MIN_S:g} s airborne: nothing to identify from")
    return slice(airborne[0], airborne[-1] + 1)


def _rate_grid(series: dict[str, np.ndarray]) -> tuple[float, np.ndarray, np.ndarray]:
    """(dt, rate setpoints held, rates interpolated) on the vehicle's clock while airborne."""
    u, w, z = series["u"], series["w"], series["z"]
    u = u[np.argsort(u[:, 0], kind="stable")]
    steps = np.diff(u[:, 0])
    dt = float(np.median(steps[steps > 0])) if (steps > 0).any() else 0.0
    if len(u) < 2 or not dt > 0:
        raise IdentifyError("setpoints in flight.tlog carry no usable time stamps")
    grid = np.arange(max(u[0, 0], w[0, 0]), min(u[-1, 0], w[-1, 0]), dt)
    held = u[np.clip(np.searchsorted(u[:, 0], grid, side="right") - 1, 0, len(u) - 1), 1:]
    rates = np.column_stack([np.interp(grid, w[:, 0], w[:, i]) for i in (1, 2, 3)])
    up = _airborne(z[0, 1] - np.interp(grid, z[:, 0], z[:, 1]), dt)
    return dt, held[up], rates[up]


def _first_order(u: np.ndarray, lag_s: float, dt: float) -> np.ndarray:
    """u through a zero-order-hold first-order lag of time constant lag_s, from rest at u[0]."""
    a = math.exp(-dt / lag_s)
    return lfilter([1.0 - a], [1.0, -a], u, axis=0, zi=a * u[:1])[0]


def _delayed(u: np.ndarray, ticks: int) -> np.ndarray:
    return np.concatenate([np.repeat(u[:1], ticks, axis=0), u[: len(u) - ticks]])


def _delivered_torque(rotors: np.ndarray, lag_s: float, dt: float, mixer: Mixer) -> np.ndarray:
    """Normalized torques the rotors deliver: commands (shares of f_max) through a speed lag,
    thrust ∝ speed², as `mavquad.sim.physics` models them."""
    thrusts = _first_order(np.sqrt(rotors), lag_s, dt) ** 2 * mixer.thrust_max_n
    return (thrusts @ mixer.matrix[1:].T) / mixer.torque_scale_nm  # Mixer.normalize's torques


def _fit_axis(axis: str, drive, w: np.ndarray, dt: float, integrating: bool) -> AxisFit | None:
    """Best first-order fit over the dead times; None if the axis was not excited or fits badly.

    drive(lag_s, dead_ticks) is the lagged command; integrating: it drives ω̇ with a gain.
    """
    rms = float(np.sqrt(np.mean((w - w.mean()) ** 2)))
    if rms < EXCITED_RATE_RADPS:
        return None
    target = np.diff(w) / dt if integrating else w[1:]
    best = None
    for dead in range(MAX_DEAD_TICKS + 1):

        def residual(p, dead=dead):
            lagged = drive(p[0], dead)
            if integrating:  # ω[k+1] - ω[k] over dt: the mean lagged torque over the step
                return p[1] * 0.5 * (lagged[:-1] + lagged[1:]) - target
            return lagged[:-1] - target

        start, lower, upper = [0.05], [LAG_BOUNDS_S[0]], [LAG_BOUNDS_S[1]]
        if integrating:  # the gain to start from: least squares at the starting lag
            lagged = 0.5 * (drive(start[0], dead)[:-1] + drive(start[0], dead)[1:])
            start.append(float(lagged @ target / max(lagged @ lagged, 1e-12)))
            lower.append(-np.inf)
            upper.append(np.inf)
        result = least_squares(residual, start, bounds=(lower, upper))
        cost = float(np.mean(result.fun**2))
        if best is None or cost < best[0]:
            best = (cost, dead, result.x)
    cost, dead, params = best
    fit = 1.0 - cost / max(float(np.var(target)), 1e-12)
    if fit < MIN_FIT:
        return None
    gain = float(params[1]) if integrating else 1.0
    return AxisFit(axis, float(params[0]), dead * dt, gain, fit, rms)


def _delivered_share(log: dict[str, np.ndarray], lag_s: float | None) -> np.ndarray:
    """Collective thrust share each tick: rotor commands through a speed lag, thrust ∝ speed²."""
    rotors = _rotors(log)
    if lag_s is None:
        return rotors.mean(axis=1)
    return (_first_order(np.sqrt(rotors), lag_s, _tick_s(log)) ** 2).mean(axis=1)


def _rotors(log: dict[str, np.ndarray]) -> np.ndarray:
    return np.column_stack([np.clip(log[f"m{i}"], 0.0, 1.0) for i in (1, 2, 3, 4)])


def _tick_s(log: dict[str, np.ndarray]) -> float:
    return float(np.median(np.diff(log["t"])))


def _hover(log: dict[str, np.ndarray], share: np.ndarray, source: Path) -> tuple[float, int, float]:
    """Mean vertical thrust share (share · cos tilt: what holds the weight), tick count and
    mean force_z_hat over the steady hover ticks."""
    vertical = np.clip(np.cos(log["roll"]) * np.cos(log["pitch"]), -1.0, 1.0)
    tilt = np.arccos(vertical)
    steady = (
        (log["z"][0] - log["z"] > AIRBORNE_M)
        & (np.abs(log["vz"]) < HOVER_VZ_MPS)
        & (tilt < HOVER_TILT_RAD)
        & (log["safe"] == 0)
    )
    ticks, needed = int(steady.sum()), math.ceil(HOVER_MIN_S / _tick_s(log) - 1e-9)
    if ticks < needed:
        raise IdentifyError(
            f"{source}: no usable hover: {ticks} steady ticks (need {needed}, {HOVER_MIN_S:g} s: "
            f"{AIRBORNE_M} m up, |vz| < {HOVER_VZ_MPS} m/s, "
            f"tilt < {math.degrees(HOVER_TILT_RAD):.0f} deg)"
        )
    # the thrust went out times the hover thrust learned in flight (logs before it: none)
    sent = share * log.get("thrust_scale", 1.0)
    hover = float((sent * vertical)[steady].mean())
    return hover, ticks, float(log["force_z_hat"][steady].mean())


def identify(log_dir: str | Path, base: Vehicle) -> Identification:
    """Hover share and inner-loop fits of one flight folder; IdentifyError if it has neither."""
    log_dir = Path(log_dir)
    log = _flight_table(log_dir)
    output, series = _tlog_series(log_dir / "flight.tlog")
    axes = {}
    if output == "actuator":  # the rotor commands of flight.csv drive the rates it logs
        dt, mixer = _tick_s(log), Mixer.for_vehicle(base)
        up = _airborne(log["z"][0] - log["z"], dt)
        rotors = _rotors(log)[up]
        rates = np.column_stack([log[c][up] for c in ("p", "q", "r")])

        def drive(lag_s, dead, i):
            return _delivered_torque(_delayed(rotors, dead), lag_s, dt, mixer)[:, i]
    elif output == "rates":
        dt, commands, rates = _rate_grid(series)

        def drive(lag_s, dead, i):
            return _first_order(_delayed(commands[:, i], dead), lag_s, dt)

    for i, axis in enumerate(AXES if output != "attitude" else ()):
        fitted = _fit_axis(
            axis, lambda lag, dead, i=i: drive(lag, dead, i), rates[:, i], dt, output == "actuator"
        )
        if fitted is not None:
            axes[axis] = fitted
    motor_lag = _motor_lag(axes) if output == "actuator" else None
    share, ticks, force = _hover(log, _delivered_share(log, motor_lag), log_dir / "flight.csv")
    return Identification(share, ticks, force, output, axes)


def _motor_lag(axes: dict[str, AxisFit]) -> float | None:
    """The lag of the best-fitting axis (all share the motors), None if none was identified."""
    if not axes:
        return None
    return max(axes.values(), key=lambda a: a.fit).lag_s


def identified_vehicle(
    base: Vehicle, found: Identification, name: str
) -> tuple[Vehicle, list[str]]:
    """base with the effective mass and, from the actuator output, the motor lag and the
    effective inertia of the identified axes; and a line for each number that was not
    written as estimated because no vehicle has it (`_physical_mass`, `_physical_inertia`)."""
    mixer = Mixer.for_vehicle(base)
    mass, notes = _physical_mass(base, found.hover_share)
    inertia, lag = list(base.inertia_kg_m2), base.motor_time_constant_s
    identified = set()
    if found.output == "actuator":
        for i, axis in enumerate(AXES):
            fitted = found.axes.get(axis)
            if fitted is None:
                continue
            if not (math.isfinite(fitted.gain) and fitted.gain > 0):
                notes.append(
                    f"{axis}: gain {fitted.gain:.4g} is no inertia (not > 0): the base's "
                    f"{base.inertia_kg_m2[i]:.6g} kept"
                )
                continue
            inertia[i] = float(mixer.torque_scale_nm[i] / fitted.gain)
            identified.add(i)
        lag = _motor_lag(found.axes) or lag
    inertia, note = _physical_inertia(tuple(inertia), identified, base)
    if note:
        notes.append(note)
    vehicle = replace(
        base, name=name, mass_kg=mass, inertia_kg_m2=inertia, motor_time_constant_s=lag
    )
    return vehicle, notes


def _physical_mass(base: Vehicle, share: float) -> tuple[float, list[str]]:
    """The mass the base's thrust normalization needs for the hover share, if some vehicle can
    have it: a share of all thrust at or above MAX_HOVER_SHARE leaves no thrust to steer
    with (and at 1 none to climb: the file would not load), so it is capped there."""
    if not (math.isfinite(share) and share > 0):
        return base.mass_kg, [f"hover share {share:.4g} is no thrust: the base's mass kept"]
    if share > MAX_HOVER_SHARE:
        note = (
            f"hover share {share:.4f} leaves no thrust to steer with: capped at "
            f"{MAX_HOVER_SHARE} (the vehicle needs more thrust than the base's rotors give)"
        )
        share, notes = MAX_HOVER_SHARE, [note]
    else:
        notes = []
    return share * 4.0 * base.motor_thrust_max_n / GRAVITY_MPS2, notes


def _physical_inertia(
    inertia: tuple[float, ...], identified: set[int], base: Vehicle
) -> tuple[tuple[float, ...], str | None]:
    """inertia, moved onto the triangle inequality (Jxx + Jyy >= Jzz and the others: every
    rigid body has it, and a vehicle file must) if it violates it; and what was moved.

    Effective inertias are fitted per axis, and an axis the flight hardly excited (roll and
    pitch in a hover) or the base's value beside fitted ones can break the inequality.  At
    most one of the three can fail (two would need a negative moment).  The moved axes are
    the ones the data did not determine (the base's values) if the failing one involves any,
    else all three of it; the move is the least in relative terms (weights J_i², a closed
    form: the projection onto one hyperplane), to TRIANGLE_MARGIN inside so the six digits
    of the file keep it valid.
    """
    j = np.array(inertia, dtype=float)
    for big in range(3):
        normal = -np.ones(3)
        normal[big] = 1.0  # normal . j > 0: J_big exceeds the sum of the other two
        excess = float(normal @ j) + TRIANGLE_MARGIN * j[big]
        if excess <= 0:
            continue
        free = [i for i in range(3) if i not in identified] or [0, 1, 2]
        weights = np.zeros(3)
        weights[free] = j[free] ** 2
        moved = j - excess * weights * normal / float(weights.sum())
        names = ", ".join(AXES[i] for i in free)
        kind = "not identified: the base's values" if len(free) < 3 else "the estimate"
        note = (
            f"inertia_kg_m2 {_fmt3(j)} violates the triangle inequality (J{'xyz'[big] * 2} > "
            f"the sum of the others; no rigid body does): {names} ({kind}) moved onto it: "
            f"{_fmt3(moved)}"
        )
        return tuple(float(v) for v in moved), note
    return tuple(float(v) for v in j), None


def _fmt3(values) -> str:
    return "[" + ", ".join(f"{v:.6g}" for v in values) + "]"


def describe(base: Vehicle, found: Identification, log_dir: Path) -> list[str]:
    """What was identified from which log, as comment lines for the vehicle file."""
    lines = [
        f"identified by `mavquad identify` from {log_dir} ({found.output} output),",
        f"base vehicle {base.name!r}; the other numbers are the base's.",
        f"hover thrust share {found.hover_share:.4f} over {found.hover_ticks} steady ticks "
        f"(base: {base.weight_n / (4 * base.motor_thrust_max_n):.4f}; "
        f"mean force_z_hat {found.force_z_hat_n:+.3f} N)",
        f"  -> mass_kg = share * 4 * f_max {base.motor_thrust_max_n:.4g} N / g "
        f"(base {base.mass_kg:g} kg)",
    ]
    for axis in AXES:
        fitted = found.axes.get(axis)
        if fitted is None:
            lines.append(f"{axis}: not excited or no good fit: the base's numbers kept")
            continue
        gain = (
            f", gain {fitted.gain:.4g} rad/s^2 per unit torque"
            if found.output == "actuator"
            else ""
        )
        lines.append(
            f"{axis}: lag {fitted.lag_s * 1e3:.1f} ms, dead time {fitted.dead_time_s * 1e3:.0f} ms"
            f"{gain}, fit {fitted.fit:.3f}, rate RMS {fitted.rate_rms_radps:.3f} rad/s"
        )
    if found.output == "actuator":
        lines.append("motor_time_constant_s = the motor lag of the best-fitting axis")
        lines.append("inertia_kg_m2 = torque_scale / gain on the identified axes (effective)")
    else:
        lines.append("the closed rate loop's lag is reported only: motor_time_constant_s is the")
        lines.append("base's (the rates output needs the motor lag behind the autopilot's loop)")
    return lines


def write_identified(log_dir: str | Path, base: Vehicle, out: str | Path) -> Identification:
    """Identify from log_dir and write base with the identified numbers to out (TOML)."""
    log_dir, out = Path(log_dir), Path(out)
    found = identify(log_dir, base)
    vehicle, notes = identified_vehicle(base, found, out.stem)
    lines = describe(base, found, log_dir)
    if notes:
        lines += ["not written as estimated (a vehicle file must describe a physical body):"]
        lines += [f"  {note}" for note in notes]
    out.write_text(vehicle_toml(vehicle, lines))
    return found
