"""The summary of `mavquad experiment all`: the paper's Table II beside ours, and its Table III
(MPC vs LQR, in words in the paper) as measured rows.  Markdown, so the README can carry it.
"""

from __future__ import annotations

from mavquad.planning.paper import PAPER_TABLE_II


def _fmt(value, scale: float = 1.0, digits: int = 2) -> str:
    return "n/a" if value is None else f"{value * scale:.{digits}f}"


def table_ii(results: dict) -> str:
    """Step to (1, 1, 1) m: rise (10-90 %), settle (2 %), overshoot, per axis."""
    runs = results["step"]["runs"]
    lines = [
        "| axis | paper MPC rise / settle / overshoot | mavquad MPC | mavquad LQR |",
        "|---|---|---|---|",
    ]
    for axis, (rise, settle, overshoot) in PAPER_TABLE_II.items():
        cells = [f"{rise:.2f} s / {settle:.2f} s / {overshoot:.1f} %"]
        for label in ("mpc", "lqr"):
            step = runs[label]["step"][axis] if label in runs else None
            cells.append(
                "n/a"
                if step is None
                else f"{_fmt(step['rise_s'])} s / {_fmt(step['settle_s'])} s / "
                f"{_fmt(step['overshoot_pct'])} %"
            )
        lines.append(f"| {axis} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _get(results: dict, experiment: str, run: str, *keys):
    value = results.get(experiment, {}).get("runs", {}).get(run)
    for key in keys:
        if value is None:
            return None
        value = value.get(key)
    return value


def _worst_step(run: dict) -> str:
    steps = (run.get("step") or {}).values()
    if not steps or any(v is None for s in steps for v in s.values()):
        return "n/a"
    return (
        f"{max(s['rise_s'] for s in steps):.2f} s / {max(s['settle_s'] for s in steps):.2f} s"
        f" / {max(s['overshoot_pct'] for s in steps):.1f} %"
    )


def table_iii(results: dict) -> str:
    """The paper's qualitative MPC-vs-LQR comparison, measured."""
    rows = [
        ("Handling constraints", "shaped step: max tilt, deg", "step", ("max_tilt_deg",), 1, 1),
        (
            "Trajectory tracking",
            "helix r = 1 m, T = 8 s: RMSE after 1st period, mm",
            "helix",
            ("rmse_m",),
            1e3,
            2,
        ),
        ("Trajectory tracking", "line (0,1,3) -> (2,2,5) m: RMSE, mm", "line", ("rmse_m",), 1e3, 1),
        (
            "Adaptability",
            "wind 50 km/h: steady-state error, mm",
            "wind",
            ("steady_state_error_m",),
            1e3,
            2,
        ),
        (
            "Robustness",
            "sensor noise 2 cm / 0.5 deg: hover RMS error, mm",
            "noise",
            ("rmse_m",),
            1e3,
            1,
        ),
    ]
    lines = ["| feature (paper Table III) | measured | MPC | LQR |", "|---|---|---|---|"]
    raw = [(_get(results, "step", f"{c}_raw") or {}) for c in ("mpc", "lqr")]
    lines.append(
        "| Handling constraints | the paper's raw set-point step: max tilt, deg (limit 45) | "
        + " | ".join(_fmt(r.get("max_tilt_deg"), 1, 1) for r in raw)
        + " |"
    )
    lines.append(
        "| Handling constraints | raw step: ticks a rotor command was clipped by the mixer | "
        + " | ".join(str(r.get("motor_saturation_ticks", "n/a")) for r in raw)
        + " |"
    )
    lines.append(
        "| Handling constraints | raw step: ticks a rotor was commanded at full thrust "
        "(a plan on the limit counts) | "
        + " | ".join(str(r.get("full_thrust_ticks", "n/a")) for r in raw)
        + " |"
    )
    lines.append(
        "| Handling constraints | raw step: worst-axis rise / settle / overshoot | "
        + " | ".join(_worst_step(r) for r in raw)
        + " |"
    )
    for feature, what, experiment, keys, scale, digits in rows:
        cells = [_fmt(_get(results, experiment, c, *keys), scale, digits) for c in ("mpc", "lqr")]
        lines.append(f"| {feature} | {what} | {cells[0]} | {cells[1]} |")
    plain = _get(results, "wind", "mpc_plain", "steady_state_error_m")
    dryden = _get(results, "wind", "mpc_dryden", "rmse_m")
    lines.append(
        f"| Adaptability | wind 50 km/h, plain MPC (no force estimate): offset, mm | "
        f"{_fmt(plain, 1e3, 0)} | |"
    )
    wide = _get(results, "wind", "mpc_dryden_tilt55", "rmse_m")
    lines.append(
        "| Adaptability | wind 50 km/h + light Dryden turbulence: RMS error, mm "
        f"(tilt limit 45 deg / 55 deg) | {_fmt(dryden, 1e3, 0)} / {_fmt(wide, 1e3, 1)} | |"
    )
    mismatch = [
        ("mass +20 %, inertia +30 %: step overshoot (worst axis), %", "step"),
        ("mass +20 %, inertia +30 %: helix RMSE after 1st period, mm", "helix"),
    ]
    for what, kind in mismatch:
        cells = []
        for c in ("mpc", "lqr"):
            run = _get(results, "mismatch", f"{c}_{kind}")
            if run is None:
                cells.append("n/a")
            elif kind == "step":
                cells.append(_fmt(max(s["overshoot_pct"] for s in run["step"].values())))
            else:
                cells.append(_fmt(run["rmse_m"], 1e3, 2))
        lines.append(f"| Robustness | {what} | {cells[0]} | {cells[1]} |")
    cells = []
    for c in ("mpc", "lqr"):
        solve = _get(results, "helix", c, "solve_ms") or {}
        cells.append(f"{_fmt(solve.get('p50'), 1, 3)} / {_fmt(solve.get('p99'), 1, 3)}")
    lines.append(
        f"| Computational complexity | helix: compute per tick p50 / p99, ms | "
        f"{cells[0]} | {cells[1]} |"
    )
    fallbacks = sum(
        run.get("fallback_ticks") or 0
        for exp in results.values()
        for label, run in exp["runs"].items()
        if label.startswith("mpc")
    )
    lines.append(
        f"| Implementation | MPC ticks that fell back to LQR, all experiments | {fallbacks} | |"
    )
    return "\n".join(lines)


def table_heading(results: dict) -> str:
    """The step and the helix armed at each start heading (patterns turned with it, measured in
    its heading frame), and the references whose yaw moves."""
    runs = results.get("heading", {}).get("runs", {})
    lines = [
        "| start heading | MPC step: worst rise / settle / overshoot | LQR step | "
        "MPC helix RMSE after 1st period, mm |",
        "|---|---|---|---|",
    ]
    headings = [
        label.removeprefix("mpc_helix_") for label in runs if label.startswith("mpc_helix_")
    ]
    for deg in (h for h in headings if h not in ("nose",)):
        cells = [_worst_step(runs.get(f"{c}_step_{deg}", {})) for c in ("mpc", "lqr")]
        rmse = _fmt((runs.get(f"mpc_helix_{deg}") or {}).get("rmse_m"), 1e3, 3)
        lines.append(f"| {deg} deg | {cells[0]} | {cells[1]} | {rmse} |")
    for label, what in (
        ("mpc_helix_nose", "helix, nose along the path"),
        ("mpc_hover_spin", "hover turning 360 deg in 8 s"),
    ):
        rmse = _fmt((runs.get(label) or {}).get("rmse_m"), 1e3, 3)
        lines.append(f"| {what} | | | {rmse} |")
    return "\n".join(lines)
