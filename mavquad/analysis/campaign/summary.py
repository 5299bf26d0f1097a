"""A campaign's summary: success rates with confidence intervals, error percentiles, MPC
against LQR on the same draws, the worst flights with the command that replays each, and plots.
"""

from __future__ import annotations

import json
import re
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
from scipy.stats import binomtest

from mavquad.analysis.campaign.runner import read_rows
from mavquad.analysis.campaign.spec import Spec
from mavquad.analysis.plots import plt  # with the Agg backend chosen there

CONFIDENCE = 0.95
PERCENTILES = (50, 90, 99)
DPI = 80  # scatter and step plots: small files suffice


def _columns(out_dir: Path, spec: Spec) -> dict[str, np.ndarray]:
    """The rows as numpy columns (None becomes NaN in numeric ones)."""
    table = read_rows(out_dir, spec)
    table = table.filter(pc.field("index") < spec.flights)  # --flights N: the first N draws
    table = table.sort_by([("index", "ascending"), ("controller", "ascending")])
    data = {}
    for name in table.column_names:
        values = table.column(name).to_pylist()
        numeric = table.schema.field(name).type.equals("double")
        data[name] = np.array([np.nan if v is None else v for v in values] if numeric else values)
    return data


def _wilson(ok: int, n: int) -> tuple[float, float]:
    """Wilson score interval of a success rate."""
    interval = binomtest(ok, n).proportion_ci(CONFIDENCE, method="wilson")
    return interval.low, interval.high


def _percentiles(values: np.ndarray) -> dict[str, float | None]:
    values = values[np.isfinite(values)]
    keys = [f"p{q}" for q in PERCENTILES] + ["max"]
    if values.size == 0:
        return dict.fromkeys(keys)
    return dict(zip(keys, [*np.percentile(values, PERCENTILES), values.max()], strict=True))


def _reason_kind(reason: str) -> str:
    """A failure reason without its numbers, so like failures count together."""
    return re.sub(r"-?\d+(\.\d+)?", "#", reason)


def controller_stats(data: dict, controller: str) -> dict:
    """Success, percentiles and failure reasons of one controller's flights."""
    mine = data["controller"] == controller
    status = data["status"][mine]
    ok = status == "ok"
    n, held = int(mine.sum()), int(ok.sum())
    low, high = _wilson(held, n) if n else (None, None)
    reasons = Counter(
        _reason_kind(r) for r, s in zip(data["reason"][mine], status, strict=True) if s != "ok"
    )
    return {
        "flights": n,
        "ok": held,
        "failed": int((status == "failed").sum()),
        "errors": int((status == "error").sum()),
        "success_rate": held / n if n else None,
        "success_ci": [low, high],
        "rmse_m": _percentiles(data["rmse_m"][mine][ok]),
        "max_error_m": _percentiles(data["max_error_m"][mine][ok]),
        "max_tilt_deg": _percentiles(data["max_tilt_deg"][mine][ok]),
        "solve_p99_ms_median": float(np.nanmedian(data["solve_p99_ms"][mine])) if n else None,
        "reasons": reasons.most_common(3),
    }


def paired(data: dict, a: str = "mpc", b: str = "lqr") -> dict | None:
    """Controller a against b on the same draws: who holds where the other fails, and the
    ratio of their RMSE where both hold."""
    if not {a, b} <= set(data["controller"]):
        return None

    def by_index(controller):
        mine = data["controller"] == controller
        return {
            i: (s, r)
            for i, s, r in zip(
                data["index"][mine], data["status"][mine], data["rmse_m"][mine], strict=True
            )
        }

    first, second = by_index(a), by_index(b)
    common = sorted(first.keys() & second.keys())
    holds = Counter((first[i][0] == "ok", second[i][0] == "ok") for i in common)
    both = [i for i in common if first[i][0] == second[i][0] == "ok"]
    ratio = np.array([first[i][1] / second[i][1] for i in both])
    return {
        "draws": len(common),
        "both_hold": holds[(True, True)],
        f"only_{a}_holds": holds[(True, False)],
        f"only_{b}_holds": holds[(False, True)],
        "neither_holds": holds[(False, False)],
        f"{a}_lower_rmse_share": float(np.mean(ratio < 1)) if both else None,
        "rmse_ratio": _percentiles(ratio)
        | {"p10": float(np.percentile(ratio, 10)) if both else None},
    }


def conditions(data: dict, spec: Spec) -> dict:
    """What the held and the failed flights drew, per controller and drawn quantity: the held
    ones' mean, the failed ones' mean and range (where each controller stops holding)."""
    result = {}
    for name in spec.draws:
        if name not in data:
            continue
        result[name] = {}
        for controller in spec.controllers:
            mine = data["controller"] == controller
            values = data[name][mine].astype(float)
            held = data["status"][mine] == "ok"
            failed = data["status"][mine] == "failed"
            result[name][controller] = {
                "held_mean": float(values[held].mean()) if held.any() else None,
                "failed_mean": float(values[failed].mean()) if failed.any() else None,
                "failed_range": [float(values[failed].min()), float(values[failed].max())]
                if failed.any()
                else None,
            }
    return result


def worst_flights(data: dict, spec: Spec, out_dir: Path) -> list[dict]:
    """The spec.worst worst flights per controller (failures first, then by RMSE), each with
    the command that flies it again alone and plots it."""
    worst = []
    for controller in spec.controllers:
        mine = np.nonzero(data["controller"] == controller)[0]
        badness = [
            (data["status"][k] != "ok", np.nan_to_num(data["rmse_m"][k], nan=np.inf)) for k in mine
        ]
        for k in [
            mine[j] for j in sorted(range(len(mine)), key=lambda j: badness[j], reverse=True)
        ][: spec.worst]:
            index = int(data["index"][k])
            worst.append(
                {
                    "index": index,
                    "controller": controller,
                    "status": str(data["status"][k]),
                    "rmse_m": float(data["rmse_m"][k]),
                    "reason": data["reason"][k],
                    "replay": f"mavquad campaign {spec.path} --seed {spec.seed} --replay {index} "
                    + ("--over-mavlink " if spec.over_mavlink else "")
                    + f"--out {out_dir}/replay-{index}",
                }
            )
    return worst


def _fmt(value, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "-"
    return f"{value:.{digits}g}"


def markdown(summary: dict) -> str:
    """The summary as Markdown tables, as the tool prints them."""
    lines = [
        f"Campaign {summary['name']}: {summary['draws']} draws, seed {summary['seed']}",
        "",
        "| controller | flights | held | failed | errors | success [95% CI] "
        "| RMSE p50 / p90 / p99 / max, m | max error p99, m | max tilt p99, deg | solve p99, ms |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for controller, s in summary["controllers"].items():
        low, high = s["success_ci"]
        rate = f"{100 * s['success_rate']:.1f} % [{100 * low:.1f}, {100 * high:.1f}]"
        rmse = " / ".join(_fmt(s["rmse_m"][k]) for k in ("p50", "p90", "p99", "max"))
        lines.append(
            f"| {controller} | {s['flights']} | {s['ok']} | {s['failed']} | {s['errors']} | {rate} "
            f"| {rmse} | {_fmt(s['max_error_m']['p99'])} | {_fmt(s['max_tilt_deg']['p99'])} "
            f"| {_fmt(s['solve_p99_ms_median'])} |"
        )
    if pair := summary.get("paired"):
        ratio = pair["rmse_ratio"]
        lines += [
            "",
            "MPC against LQR on the same draws:",
            "",
            "| draws | both hold | only MPC holds | only LQR holds | neither | MPC lower RMSE "
            "| RMSE MPC/LQR p10 / p50 / p90 |",
            "|---|---|---|---|---|---|---|",
            f"| {pair['draws']} | {pair['both_hold']} | {pair['only_mpc_holds']} "
            f"| {pair['only_lqr_holds']} | {pair['neither_holds']} "
            f"| {_fmt(100 * (pair['mpc_lower_rmse_share'] or 0), 3)} % "
            f"| {_fmt(ratio['p10'])} / {_fmt(ratio['p50'])} / {_fmt(ratio['p90'])} |",
        ]
    reasons = [(c, r, n) for c, s in summary["controllers"].items() for r, n in s["reasons"]]
    if reasons:
        lines += [
            "",
            "| controller | why it failed (# stands for a number) | flights |",
            "|---|---|---|",
        ]
        lines += [f"| {c} | {r} | {n} |" for c, r, n in reasons]
    if summary["conditions"]:
        controllers = list(summary["controllers"])
        lines += [
            "",
            "What the flights drew, held against failed (failed: mean [min, max]):",
            "",
            "| drawn | " + " | ".join(f"{c} held | {c} failed" for c in controllers) + " |",
            "|---|" + "---|---|" * len(controllers),
        ]
        for name, by_controller in summary["conditions"].items():
            cells = []
            for c in controllers:
                row = by_controller[c]
                spread = row["failed_range"]
                failed = (
                    f"{_fmt(row['failed_mean'])} [{_fmt(spread[0])}, {_fmt(spread[1])}]"
                    if spread
                    else "-"
                )
                cells += [_fmt(row["held_mean"]), failed]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
    if summary["worst"]:
        lines += ["", "Worst flights (replay one alone, with its plots):", ""]
        lines += [
            f"- {w['controller']} #{w['index']} {w['status']}, RMSE {_fmt(w['rmse_m'])} m"
            f"{': ' + w['reason'] if w['reason'] else ''}\n  `{w['replay']}`"
            for w in summary["worst"]
        ]
    return "\n".join(lines)


def _scatter(ax, data: dict, x: str, spec: Spec) -> None:
    """RMSE of held flights against one drawn quantity, failures marked at the top."""
    for controller in spec.controllers:
        mine = data["controller"] == controller
        ok = mine & (data["status"] == "ok")
        ax.scatter(data[x][ok], data["rmse_m"][ok], s=6, alpha=0.5, label=f"{controller} held")
        bad = mine & (data["status"] != "ok")
        if bad.any():
            top = np.nanmax(data["rmse_m"]) if np.isfinite(data["rmse_m"]).any() else 1.0
            ax.scatter(
                data[x][bad],
                np.full(bad.sum(), top * 1.1),
                marker="x",
                s=14,
                label=f"{controller} failed",
            )
    ax.set_xlabel(x)
    ax.set_ylabel("RMSE, m")
    ax.set_yscale("log")
    ax.legend(fontsize=7)


def plot_summary(data: dict, spec: Spec, out_dir: Path) -> list[Path]:
    """The CDF of RMSE per controller, RMSE against wind speed and mass error, and the map of
    failures over the spec's two chosen quantities."""
    paths = []
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for controller in spec.controllers:
        ok = (data["controller"] == controller) & (data["status"] == "ok")
        rmse = np.sort(data["rmse_m"][ok])
        n = (data["controller"] == controller).sum()
        ax.step(rmse, np.arange(1, rmse.size + 1) / max(n, 1), where="post", label=controller)
    ax.set_xscale("log")
    ax.set_xlabel("RMSE, m (held flights)")
    ax.set_ylabel("share of all flights")
    ax.set_title(f"{spec.name}: CDF of RMSE (plateau = success rate)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend()
    paths.append(_save_small(fig, out_dir / "cdf_rmse.png"))
    for x, name in (("wind_speed_mps", "rmse_vs_wind.png"), ("mass_scale", "rmse_vs_mass.png")):
        fig, ax = plt.subplots(figsize=(5, 3.5))
        _scatter(ax, data, x, spec)
        ax.set_title(f"{spec.name}: RMSE against {x}", fontsize=9)
        paths.append(_save_small(fig, out_dir / name))
    x, y = spec.failure_map
    fig, axes = plt.subplots(
        1, len(spec.controllers), figsize=(4 * len(spec.controllers), 3.5), squeeze=False
    )
    for ax, controller in zip(axes[0], spec.controllers, strict=True):
        mine = data["controller"] == controller
        ok = mine & (data["status"] == "ok")
        bad = mine & (data["status"] != "ok")
        ax.scatter(data[x][ok], data[y][ok], s=5, c="tab:green", alpha=0.4, label="held")
        ax.scatter(data[x][bad], data[y][bad], s=12, c="tab:red", marker="x", label="failed")
        ax.set_xlabel(x)
        ax.set_ylabel(y)
        ax.set_title(f"{controller}: {int(bad.sum())} of {int(mine.sum())} failed", fontsize=9)
        ax.legend(fontsize=7)
    paths.append(_save_small(fig, out_dir / "failure_map.png"))
    return paths


def _save_small(fig, path: Path) -> Path:
    """Write a figure as a small PNG and close it."""
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def summarize(out_dir: str | Path, spec: Spec) -> tuple[dict, str]:
    """Write summary.json, summary.md and the plots into out_dir; return (summary, Markdown)."""
    out_dir = Path(out_dir)
    data = _columns(out_dir, spec)
    summary = {
        "name": spec.name,
        "seed": spec.seed,
        "draws": len(set(data["index"].tolist())),
        "controllers": {c: controller_stats(data, c) for c in spec.controllers},
        "paired": paired(data),
        "conditions": conditions(data, spec),
        "worst": worst_flights(data, spec, out_dir),
    }
    text = markdown(summary)
    plots = plot_summary(data, spec, out_dir)
    summary["plots"] = [str(p) for p in plots]
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    (out_dir / "summary.md").write_text(text + "\n")
    return summary, text
