"""Run a campaign's flights on Dask and keep each flight's rows in Parquet as it finishes.

Without a scheduler address a `LocalCluster` of single-threaded worker processes flies them
(the simulation holds the GIL); with one, the user's cluster does.  `workers=0` flies them in
this process, one after another, without Dask.  Rows go to OUT/flights/part-*.parquet every few
seconds, so a killed campaign keeps what it had and `resume` flies only the missing indices.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
import traceback
import uuid
from collections.abc import Callable, Iterator
from dataclasses import MISSING, asdict, fields
from functools import partial
from importlib.util import find_spec
from pathlib import Path

import pyarrow as pa
import pyarrow.dataset as ds
import pyarrow.parquet as pq

from mavquad.analysis.campaign.flight import INT_COLUMNS, STRING_COLUMNS, columns, fly_index
from mavquad.analysis.campaign.spec import Spec

FLUSH_S = 2.0  # write the rows gathered so far at least this often
PROGRESS_S = 5.0  # print a progress line at least this often


def _say(line: str) -> None:
    """Progress goes to stderr, so stdout keeps only the summary."""
    print(line, file=sys.stderr, flush=True)


class CampaignError(ValueError):
    """A campaign that cannot start as asked (an out folder of another campaign, say)."""


def schema(spec: Spec) -> pa.Schema:
    """The Parquet schema of the rows: every part file of a campaign has exactly this one."""

    def kind(name):
        if name in STRING_COLUMNS:
            return pa.string()
        return pa.int64() if name in INT_COLUMNS else pa.float64()

    return pa.schema([(name, kind(name)) for name in columns(spec)])


def read_rows(out_dir: Path, spec: Spec) -> pa.Table:
    """Every row written so far (an empty table before the first flight)."""
    folder = Path(out_dir) / "flights"
    if not folder.is_dir():
        return schema(spec).empty_table()
    return ds.dataset(folder, format="parquet", schema=schema(spec)).to_table()


NOT_IDENTITY = ("path", "flights", "failure_map", "worst")  # --resume --flights N extends


def _identity(spec: Spec) -> dict:
    """What makes two runs the same campaign: what a flight's row depends on."""
    fields = json.loads(json.dumps(asdict(spec), default=str))
    return {k: v for k, v in fields.items() if k not in NOT_IDENTITY}


def _with_defaults(identity: dict) -> dict:
    """A campaign's identity as written, with the spec fields added since at their defaults
    (a campaign flown before a field existed flew what its default means)."""
    defaults = {
        f.name: json.loads(json.dumps(f.default, default=str))
        for f in fields(Spec)
        if f.default is not MISSING and f.name not in NOT_IDENTITY
    }
    return defaults | identity


def _prepare(out_dir: Path, spec: Spec, resume: bool) -> list[int]:
    """Check the out folder against the spec; return the indices still to fly."""
    marker = out_dir / "campaign.json"
    if marker.exists():
        if not resume:
            raise CampaignError(
                f"{out_dir} already holds a campaign: pass --resume or another --out"
            )
        if _with_defaults(json.loads(marker.read_text())) != _identity(spec):
            raise CampaignError(f"{out_dir} holds a different campaign (spec or seed differ)")
    out_dir.mkdir(parents=True, exist_ok=True)
    marker.write_text(json.dumps(_identity(spec), indent=2))
    table = read_rows(out_dir, spec)
    counts: dict[int, int] = {}
    for index in table.column("index").to_pylist():
        counts[index] = counts.get(index, 0) + 1
    complete = {i for i, n in counts.items() if n == len(spec.controllers)}
    return [i for i in range(spec.flights) if i not in complete]


class _Writer:
    """Gathers rows and writes them as one Parquet part file every FLUSH_S (atomically: a
    part is written under a dot name, which the dataset reader skips, then renamed)."""

    def __init__(self, out_dir: Path, spec: Spec):
        self.folder = out_dir / "flights"
        self.folder.mkdir(exist_ok=True)
        self.schema = schema(spec)
        self.rows: list[dict] = []
        # a name no earlier run wrote: a --resume in the same second and process (its pid)
        # would otherwise replace the first run's part 0 with its own
        self.stamp = f"{time.strftime('%Y%m%dT%H%M%S')}-{uuid.uuid4().hex[:8]}"
        self.parts = 0
        self.flushed = time.monotonic()

    def add(self, rows: list[dict]) -> None:
        self.rows += rows
        if time.monotonic() - self.flushed >= FLUSH_S:
            self.flush()

    def flush(self) -> None:
        self.flushed = time.monotonic()
        if not self.rows:
            return
        name = f"part-{self.stamp}-{os.getpid()}-{self.parts:05d}.parquet"
        pq.write_table(pa.Table.from_pylist(self.rows, self.schema), self.folder / f".{name}")
        os.replace(self.folder / f".{name}", self.folder / name)
        self.parts, self.rows = self.parts + 1, []


def _error_rows(spec: Spec, index: int, exc: BaseException) -> list[dict]:
    """Rows of an index whose task itself failed (its workers died every time it ran)."""
    reason = f"{type(exc).__name__}: {exc}"
    text = "".join(traceback.format_exception(exc))
    return [
        dict.fromkeys(columns(spec))
        | {"index": index, "seed": spec.seed, "controller": c, "status": "error"}
        | {"reason": reason, "traceback": text}
        for c in spec.controllers
    ]


def _serial(spec: Spec, todo: list[int], say) -> Iterator[tuple[int, list[dict]]]:
    say("campaign: flying in this process, one flight after another")
    for index in todo:
        yield index, fly_index(spec, index)


def _on_dask(
    spec: Spec, todo: list[int], workers: int | None, scheduler: str | None, say
) -> Iterator[tuple[int, list[dict]]]:
    from distributed import Client, LocalCluster, as_completed

    if scheduler:
        client, cluster = Client(scheduler), None
    else:
        cluster = LocalCluster(
            n_workers=workers or os.cpu_count(),
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",
            silence_logs=logging.ERROR,
        )
        client = Client(cluster)
    try:
        count = len(client.scheduler_info(n_workers=-1)["workers"])
        say(f"campaign: Dask scheduler {client.scheduler.address}, {count} worker(s)")
        dashboard = client.dashboard_link if find_spec("bokeh") else "off (pip install bokeh)"
        say(f"campaign: dashboard {dashboard}")
        keys = [f"campaign-{spec.name}-{spec.seed}-{i}" for i in todo]
        futures = client.map(partial(fly_index, spec), todo, key=keys, pure=False)
        index_of = dict(zip(keys, todo, strict=True))
        for future in as_completed(futures):
            index = index_of[future.key]
            if future.status == "error":
                yield index, _error_rows(spec, index, future.exception())
            else:
                yield index, future.result()
            future.release()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def run_campaign(
    spec: Spec,
    out_dir: str | Path,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    say: Callable[[str], None] | None = None,
) -> int:
    """Fly every missing flight of the campaign into out_dir; returns how many were flown."""
    say = say or _say
    out_dir = Path(out_dir)
    todo = _prepare(out_dir, spec, resume)
    total = spec.flights * len(spec.controllers)
    say(
        f"campaign {spec.name}: {len(todo)} of {spec.flights} draws to fly, "
        f"each by {', '.join(spec.controllers)} ({len(todo) * len(spec.controllers)} flights)"
    )
    if not todo:
        return 0
    source = _serial if workers == 0 else partial(_on_dask, workers=workers, scheduler=scheduler)
    writer = _Writer(out_dir, spec)
    started, shown = time.monotonic(), 0.0
    done = failed = errors = 0
    try:
        for n, (_, rows) in enumerate(source(spec, todo, say=say), 1):
            writer.add(rows)
            done += len(rows)
            failed += sum(r["status"] == "failed" for r in rows)
            errors += sum(r["status"] == "error" for r in rows)
            elapsed = time.monotonic() - started
            if elapsed - shown >= PROGRESS_S or n == len(todo):
                shown = elapsed
                left_s = elapsed / n * (len(todo) - n)
                already = total - len(todo) * len(spec.controllers)
                say(
                    f"campaign: {already + done}/{total} flights done, {failed} failed, "
                    f"{errors} errors, {elapsed:.0f} s so far, about {left_s:.0f} s left"
                )
    except KeyboardInterrupt:
        say(f"campaign: interrupted; the rows so far are in {out_dir}, --resume flies the rest")
        raise
    finally:
        writer.flush()
    return done
