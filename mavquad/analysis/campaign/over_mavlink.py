"""One campaign flight as real processes (`mavquad campaign --over-mavlink`): `mavquad-sitl` in
lockstep with the drawn plant, wind and sensor noise, flown by `mavquad fly --lockstep` over
UDP on a free loopback port, as a user flies it: take-off, the pattern, landing.

The row is the in-process one's (`flight.columns`), its metrics taken over the pattern alone
(summary.json's `pattern` phase, timed from its start).  What the SITL cannot draw is refused
by `check` before any worker starts: telemetry delay and loss (the relay's, not a SITL's),
an initial offset (the pattern starts where the take-off ends), a motor time constant and
the noise experiment's filter (neither has a flag), and a wind that rises (the SITL's blows
from the start).
"""

from __future__ import annotations

import json
import math
import subprocess
import tempfile
from pathlib import Path

from mavquad.analysis.campaign.draws import stream_seed
from mavquad.analysis.experiments import STEADY_LAST_S
from mavquad.analysis.flightlog import read_csv
from mavquad.analysis.metrics import flight_metrics, steady_state_error_m
from mavquad.loopback import fly_command, free_udp_port, sitl_command, sitl_links, spawn, stop
from mavquad.offboard.errors import EXIT_GUARD

# what a draw may vary over MAVLink; the others must stay at their defaults
DRAWN = (
    "wind_speed_mps",
    "wind_direction_deg",
    "turbulence_w20_mps",
    "noise_position_m",
    "noise_attitude_deg",
    "mass_scale",
    "inertia_scale",
    "heading_deg",
)
DRYDEN_ALTITUDE_M = 2.0  # as in process


def check(spec) -> list[str]:
    """The spec's mistakes for a flight over MAVLink, one line each (none: it can fly)."""
    errors = [
        f"[draws] {name}: not drawn over MAVLink (--over-mavlink draws {', '.join(DRAWN)})"
        for name in spec.draws
        if name not in DRAWN
    ]
    if spec.filter != "default":
        errors.append('[campaign] filter: over MAVLink only "default" (the flight\'s own)')
    return errors


def _sitl_config(spec, index: int, p: dict) -> str:
    """The SITL's TOML for this draw."""
    speed, toward = p["wind_speed_mps"], math.radians(p["wind_direction_deg"])
    lines = [
        'profile = "generic"',
        f'vehicle = "{spec.vehicle}"',
        f"plant_mass_scale = {p['mass_scale']!r}",
        f"plant_inertia_scale = {p['inertia_scale']!r}",
        f"start_yaw_deg = {p['heading_deg']!r}",
        "lockstep = true",
        f"seed = {stream_seed(spec.seed, index, 'sitl') % 2**31}",
        'log_level = "warning"',
    ]
    if spec.plant == "rotorpy":
        lines += ['physics = "rotorpy"', f'rotorpy_vehicle = "{spec.rotorpy_vehicle}"']
    lines += [
        "[wind]",
        f"constant_ned = [{speed * math.cos(toward)!r}, {speed * math.sin(toward)!r}, 0.0]",
    ]
    if p["turbulence_w20_mps"]:
        airspeed = max(speed, 1.0)  # Dryden's own floor, as in process
        lines += [
            "[wind.dryden]",
            f"altitude_m = {DRYDEN_ALTITUDE_M}",
            f"mean_wind_speed_mps = {airspeed!r}",
            f"sigma_scale = {p['turbulence_w20_mps'] / airspeed!r}",
        ]
    lines += [
        "[noise]",
        f"sigma_position_m = {p['noise_position_m']!r}",
        f"sigma_attitude_rad = {math.radians(p['noise_attitude_deg'])!r}",
    ]
    return "\n".join(lines) + "\n"


def fly_pair(spec, index: int, controller: str, p: dict) -> tuple[dict, dict | None, dict]:
    """Fly draw p with `controller` as a SITL + `mavquad fly` pair; (outcome, pattern log or
    None, metrics or {}): outcome has "status" (ok, failed, error) and "reason"."""
    with tempfile.TemporaryDirectory(prefix="mavquad-campaign-") as folder:
        folder = Path(folder)
        port = free_udp_port()
        config = folder / "sitl.toml"
        config.write_text(_sitl_config(spec, index, p))
        settings = folder / "controller.toml"
        settings.write_text(f"horizon = {spec.horizon}\n")
        sitl_log = (folder / "sitl.log").open("w")
        sitl = spawn(
            sitl_command("--config", str(config), *sitl_links(port)),
            stdout=sitl_log,
            stderr=subprocess.STDOUT,
        )
        command = fly_command(
            port,
            "--trajectory",
            spec.trajectory,
            "--duration",
            f"{spec.duration_s:g}",
            "--vehicle",
            spec.vehicle,
            "--controller-config",
            str(settings),
            *(["--pattern-frame", "heading"] if p["heading_deg"] else []),
            log_dir=folder / "flight",
            lockstep=True,
            controller=controller,
        )
        try:
            done = subprocess.run(
                command, capture_output=True, text=True, timeout=spec.wall_limit_s
            )
        except subprocess.TimeoutExpired:
            return (
                {
                    "status": "failed",
                    "reason": f"past its wall-clock limit of {spec.wall_limit_s:g} s",
                },
                None,
                {},
            )
        finally:
            stop(sitl)
            sitl_log.close()
        return _outcome(spec, done, folder / "flight", p)


def _outcome(spec, done, flight: Path, p: dict) -> tuple[dict, dict | None, dict]:
    summary_path = flight / "summary.json"
    if not summary_path.exists():
        tail = (done.stderr.strip().splitlines() or ["no output"])[-1]
        return (
            {"status": "error", "reason": f"mavquad fly exited {done.returncode}: {tail}"},
            None,
            {},
        )
    summary = json.loads(summary_path.read_text())
    log = read_csv(flight / "flight.csv")
    start_s, end_s = summary["phases"].get("pattern", (0.0, 0.0))
    inside = (log["t"] >= start_s) & (log["t"] < end_s)
    pattern = {name: column[inside] for name, column in log.items()}
    pattern["t"] = pattern["t"] - start_s
    metrics = {}
    if pattern["t"].size:
        options = {"rmse_after_s": spec.rmse_after_s, "heading_rad": math.radians(p["heading_deg"])}
        if spec.trajectory == "step":
            options["step_axes"] = ("x", "y", "z")
        metrics = flight_metrics(pattern, summary["controller_settings"]["tilt_max_deg"], **options)
        metrics["steady_state_error_m"] = steady_state_error_m(pattern, STEADY_LAST_S)
        metrics["wall_s"] = summary["wall_s"]
    if done.returncode == 0:
        return {"status": "ok", "reason": None}, pattern, metrics
    reason = summary.get("outcome_reason") or f"mavquad fly exited {done.returncode}"
    if done.returncode != EXIT_GUARD:
        return {"status": "error", "reason": reason}, pattern, metrics
    # worded as in process (`campaign.flight.fly_one`), so both modes' reasons group alike
    return (
        {"status": "failed", "reason": "guard: " + reason.removeprefix("guard tripped: ")},
        pattern,
        metrics,
    )
