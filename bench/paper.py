"""The paper's evaluation on our environments: ``swarm bench paper [--quick]``.

Regenerates, from episodes run here and nothing else:

* ``reports/paper_raw.json.gz`` — every episode's metrics (gzip) (one JSON object per line inside
  ``"episodes"``), with the command, date, commit, machine and wall time;
* ``reports/paper_table1.md`` / ``paper_table1_leader.md`` — Table I: 5 robots on the
  ``test`` maps, communication ratio, makespan (ticks and largest distance travelled) as
  mean ± std, coverage and the runs that hit the tick cap; once with the default motion guard
  (``EpisodeConfig().pacing``) and once with ``pacing="leader"`` (closer to the paper);
* ``reports/paper_table2.md`` — Table II: 3 to 8 robots, the default policy (shield on) and
  the best baseline;
* ``reports/paper_generalisation.md`` — larger random maps and unseen maze/office maps;
* ``reports/paper_targets.md`` — the paper's claims as pass/fail checks on the numbers above;
* ``reports/paper_coverage.png`` (mean coverage over time, Table I setting) and
  ``reports/paper_training.png`` (training curves from the manifest's CSV logs, if any);
* the ``swarm bench paper`` section of ``BENCHMARKS.md`` (rewritten in place, between
  markers; the rest of the file is kept).

Learned rows come from ``policy/checkpoints/manifest.toml``::

    [methods.proposed]
    policy = "policy/checkpoints/default.onnx"   # .onnx or .pt
    label = "IL + MCTS"

    [training]
    imitation = "runs/train-il/train_log.csv"
    mcts = "runs/train-mcts/train_log.csv"

Relative paths are resolved against the manifest's folder first, then the repository root.
Without a manifest (or for a row a manifest leaves out) the four expected rows are looked up
at the shipped files: ``proposed`` = ``policy/checkpoints/default.onnx``, ``no_transformer``
and ``no_future_poses`` at ``policy/checkpoints/<name>.onnx``, ``imitation_only`` =
``policy/checkpoints/imitation.onnx``. A row whose file is missing is listed as "not trained
yet"; no number is ever filled in for it. Every learned row is run with the connectivity
shield on and off.

Episodes are independent and seeded (seed = map index * 1000 + seed index), run in a
``multiprocessing`` pool of spawned single-threaded workers, de-duplicated across tables and
sorted before aggregation, so the numbers do not depend on scheduling or worker count.
Mean ± std is the population std (``swarm eval``'s :func:`summarise`).
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import platform
import re
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from worldsim.errors import (
    InputError,
    check_writable,
    plain_float,
    plain_float_error,
    plain_int,
    plain_int_error,
)

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MANIFEST = Path("policy/checkpoints/manifest.toml")
CURVE_STEP = 10
"""Coverage curves are stored every this many ticks (tick 0, 10, 20, ... <= T)."""
SECTION_BEGIN = "<!-- BEGIN swarm bench paper (generated; edits here are overwritten) -->"
SECTION_END = "<!-- END swarm bench paper -->"

BASELINES: tuple[tuple[str, str], ...] = (
    ("nearest", "Nearest frontier, uncoordinated"),
    ("greedy-conn", "Connectivity-filtered greedy"),
    ("expert", "Expert reconnect rule"),
    ("hungarian", "Hungarian frontier assignment"),
)
LEARNED: tuple[tuple[str, str, str], ...] = (
    ("proposed", "IL + MCTS, proposed", "policy/checkpoints/default.onnx"),
    ("no_transformer", "No Transformer", "policy/checkpoints/no_transformer.onnx"),
    ("no_future_poses", "No future poses", "policy/checkpoints/no_future_poses.onnx"),
    ("imitation_only", "Imitation only", "policy/checkpoints/imitation.onnx"),  # as the shipped manifest names it
)
BEST_BASELINE = "greedy-conn"


# --------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------


def scaled_max_ticks(size: int) -> int:
    """The default tick cap (3000 on 100x100) scaled with the map's area."""
    from worldsim.config import EpisodeConfig

    return round(EpisodeConfig().max_ticks * (size / 100) ** 2)


@dataclass(frozen=True)
class MapSet:
    """A set of maps: ``swarm eval``'s ``--envs`` (``test``/``train`` or a generator name),
    the side in cells, how many maps (indices 0..n_maps-1) and seeds per map."""

    label: str
    envs: str
    size: int = 100
    n_maps: int = 50
    seeds: int = 3
    max_ticks: int = 3000


@dataclass(frozen=True)
class PaperConfig:
    """What ``swarm bench paper`` runs (see :func:`full_config` / :func:`quick_config`)."""

    table1: MapSet
    table2: MapSet
    generalisation: tuple[MapSet, ...]
    n_robots: int = 5
    """Team size of Table I and of the generalisation runs."""
    pacings: tuple[str, ...] = ("all", "leader")
    """Table I is reported once per motion guard; the first is the default (table1.md)."""
    table2_robots: tuple[int, ...] = (3, 4, 5, 6, 7, 8)
    baselines: tuple[str, ...] = tuple(name for name, _ in BASELINES)
    workers: int = 2
    quick: bool = False


def full_config(workers: int = 2) -> PaperConfig:
    test = MapSet("test maps (100x100)", "test", 100, 50, 3, scaled_max_ticks(100))
    gen = (
        MapSet("random 150x150", "random", 150, 10, 1, scaled_max_ticks(150)),
        MapSet("random 200x200", "random", 200, 10, 1, scaled_max_ticks(200)),
        MapSet("maze 100x100 (unseen)", "maze", 100, 10, 1, scaled_max_ticks(100)),
        MapSet("office 100x100 (unseen)", "office", 100, 10, 1, scaled_max_ticks(100)),
    )
    return PaperConfig(table1=test, table2=test, generalisation=gen, workers=workers)


def quick_config(workers: int = 2) -> PaperConfig:
    test = MapSet("test maps (100x100)", "test", 100, 8, 1, scaled_max_ticks(100))
    gen = (
        MapSet("random 150x150", "random", 150, 3, 1, scaled_max_ticks(150)),
        MapSet("maze 100x100 (unseen)", "maze", 100, 3, 1, scaled_max_ticks(100)),
        MapSet("office 100x100 (unseen)", "office", 100, 3, 1, scaled_max_ticks(100)),
    )
    return PaperConfig(table1=test, table2=test, generalisation=gen, workers=workers, quick=True)


# --------------------------------------------------------------------------------------
# Manifest: which rows exist
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Method:
    """One method row. ``spec`` is the decider spec (a baseline name or a policy path);
    ``missing`` says why a learned row has no numbers (then ``spec`` is empty)."""

    name: str
    label: str
    learned: bool
    spec: str = ""
    display: str = ""
    """The policy path as written in the manifest (for tables)."""
    missing: str = ""


@dataclass(frozen=True)
class Manifest:
    methods: tuple[Method, ...]
    training: dict[str, Path] = field(default_factory=dict)
    """name -> train_log.csv path (listed in ``[training]``; may not exist)."""
    path: Path | None = None
    named: frozenset[str] = frozenset()
    """The methods the manifest file itself names (the rest are the built-in defaults)."""


def _resolve(raw: str, manifest_dir: Path | None, root: Path) -> Path:
    p = Path(raw).expanduser()
    if p.is_absolute():
        return p
    tries = [d / p for d in (manifest_dir, root) if d is not None]
    return next((t for t in tries if t.exists()), tries[-1])


def load_manifest(path: Path | None, root: Path = REPO) -> Manifest:
    """Read the manifest (missing file = the four default rows); one-line InputError on a
    malformed one."""
    entries: dict[str, dict[str, str]] = {
        name: {"label": label, "policy": default} for name, label, default in LEARNED
    }
    training: dict[str, Path] = {}
    mdir: Path | None = None
    if path is not None and path.is_file():
        mdir = path.parent
        try:
            doc = tomllib.loads(path.read_text())
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"manifest '{path}' is not valid TOML ({exc}); fix it") from None
        unknown = set(doc) - {"methods", "training"}
        if unknown:
            raise InputError(
                f"manifest '{path}' has unknown table(s) {', '.join(sorted(unknown))}; "
                "use [methods.<name>] and [training]"
            )
        for name, entry in (doc.get("methods") or {}).items():
            if not isinstance(entry, dict) or not isinstance(entry.get("policy"), str):
                raise InputError(
                    f"manifest '{path}': [methods.{name}] needs policy = \"file.onnx\""
                )
            bad = set(entry) - {"policy", "label"}
            if bad:
                raise InputError(
                    f"manifest '{path}': [methods.{name}] has unknown key(s) "
                    f"{', '.join(sorted(bad))}; known: policy, label"
                )
            label = entry.get("label", entries.get(name, {}).get("label", name))
            entries[name] = {"label": str(label), "policy": entry["policy"]}
        for name, csv_path in (doc.get("training") or {}).items():
            if not isinstance(csv_path, str):
                raise InputError(f"manifest '{path}': training.{name} must be a CSV path string")
            training[name] = _resolve(csv_path, mdir, root)
    methods = []
    for name, e in entries.items():
        p = _resolve(e["policy"], mdir, root)
        if p.is_file():
            methods.append(Method(name, e["label"], True, str(p), e["policy"]))
        else:
            methods.append(
                Method(
                    name,
                    e["label"],
                    True,
                    "",
                    e["policy"],
                    f"not trained yet (`{e['policy']}` missing)",
                )
            )
    named = frozenset((doc.get("methods") or {}) if mdir is not None else ())
    return Manifest(tuple(methods), training, path if mdir is not None else None, named)


def check_loadable(methods: Iterable[Method]) -> tuple[Method, ...]:
    """Open each present learned policy once here, so a broken file becomes a row note
    (``missing``) instead of a crash in a worker."""
    from swarm.deciders import resolve_decider

    out = []
    for m in methods:
        if m.learned and m.spec:
            try:
                resolve_decider(m.spec)
            except InputError as exc:
                m = replace(m, spec="", missing=f"cannot be loaded: {exc}")
        out.append(m)
    return tuple(out)


# --------------------------------------------------------------------------------------
# Jobs and workers
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, order=True)
class Job:
    """One episode. Ordering/equality use the identity fields only (de-duplication)."""

    envs: str
    size: int
    map_index: int
    seed_index: int
    n_robots: int
    pacing: str
    max_ticks: int
    method: str
    shield: bool
    spec: str = field(compare=False)
    """Decider spec handed to resolve_decider (``shield:`` prefix included)."""
    n_maps: int = field(compare=False)
    learned: bool = field(default=False, compare=False)

    @property
    def seed(self) -> int:
        return self.map_index * 1000 + self.seed_index

    def key(self) -> tuple:
        return (
            self.envs,
            self.size,
            self.map_index,
            self.seed_index,
            self.n_robots,
            self.pacing,
            self.max_ticks,
            self.method,
            self.shield,
        )


_DECIDERS: dict[str, Any] = {}
_MAPS: dict[tuple[str, int, int], list] = {}


def _init_worker() -> None:
    """One thread per worker: onnxruntime is single-threaded via resolve_decider; torch
    (``.pt`` rows) is set to one thread when first needed."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"


def _decider(spec: str):
    if spec not in _DECIDERS:
        from swarm.deciders import resolve_decider

        if spec.lower().endswith((".pt", ".pth")):
            import torch

            torch.set_num_threads(1)
        _DECIDERS[spec] = resolve_decider(spec, threads=1)
    return _DECIDERS[spec]


def _map(envs: str, size: int, n_maps: int, k: int):
    from swarm.commands.eval import _episodes

    key = (envs, size, n_maps)
    if key not in _MAPS:
        _MAPS[key] = [g for g, _ in _episodes(envs, n_maps, size)]
    return _MAPS[key][k]


def run_job(job: Job) -> dict[str, Any]:
    """Run one episode (as ``swarm eval`` does) and return its JSON-plain record."""
    from policy.imitation import RewardTracker
    from worldsim.config import EpisodeConfig
    from worldsim.runner import run_episode

    grid = _map(job.envs, job.size, job.n_maps, job.map_index)
    cfg = EpisodeConfig(n_robots=job.n_robots, pacing=job.pacing, max_ticks=job.max_ticks)  # type: ignore[arg-type]
    cfg.validate()
    tracker = RewardTracker(cfg.n_robots, cfg.sensor.area)
    res = run_episode(
        grid,
        cfg,
        _decider(job.spec),
        seed=job.seed,
        on_tick=tracker.on_tick,
        on_decision=tracker.on_decision,
    )
    m = res.metrics
    rec: dict[str, Any] = {
        "method": job.method,
        "shield": job.shield,
        "learned": job.learned,
        "envs": job.envs,
        "size": job.size,
        "map_index": job.map_index,
        "seed_index": job.seed_index,
        "pacing": job.pacing,
        "max_ticks": job.max_ticks,
    }
    rec.update(m.summary())
    rec["return"] = float(tracker.episode_return())
    rec["capped"] = m.done_reason == "tick cap"
    rec["coverage_curve_step"] = CURVE_STEP
    rec["coverage_curve"] = m.coverage_curve[::CURVE_STEP]
    return rec


def record_key(r: dict[str, Any]) -> tuple:
    return (
        r["envs"],
        r["size"],
        r["map_index"],
        r["seed_index"],
        r["n_robots"],
        r["pacing"],
        r["max_ticks"],
        r["method"],
        r["shield"],
    )


def run_jobs(
    jobs: Sequence[Job], workers: int, log: Callable[[str], None] | None = None
) -> list[dict[str, Any]]:
    """Run every job (``workers`` spawned processes; 1 = in this process), sorted by key.

    The most expensive jobs go first, so the pool finishes evenly."""
    order = sorted(jobs, key=lambda j: (-estimate_cost(j), j.key()))
    out: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    every = max(1, len(order) // 20)

    def tick(n: int) -> None:
        if log is not None and (n % every == 0 or n == len(order)):
            el = time.perf_counter() - t0
            eta = el / n * (len(order) - n)
            log(f"  {n}/{len(order)} episodes, {el:.0f} s elapsed, ~{eta:.0f} s left")

    if workers <= 1:
        _init_worker()
        for i, job in enumerate(order, 1):
            out.append(run_job(job))
            tick(i)
    else:
        from worldsim.pools import end_pool, restore_sigterm, sigterm_as_ctrl_c, spawn_pool

        pool = spawn_pool(workers, _init_worker)  # its workers leave Ctrl-C to this process
        before = sigterm_as_ctrl_c()
        try:
            for i, rec in enumerate(pool.imap_unordered(run_job, order, chunksize=1), 1):
                out.append(rec)
                tick(i)
        except BaseException:
            end_pool(pool, stopped=True)
            raise
        else:
            end_pool(pool, stopped=False)
        finally:
            restore_sigterm(before)
    out.sort(key=record_key)
    return out


KIND_COST = {"maze": 9.0, "office": 4.0}
"""Relative episode cost of map kinds against random/test maps of the same size (their
episodes run several times more ticks; measured in the first --quick run)."""


def estimate_cost(job: Job) -> float:
    """Rough CPU seconds of one episode on one core of the 2-core dev box (measured 2026-12:
    ~0.9 s for a 5-robot episode on a 100x100 test map, learned or baseline alike)."""
    per = 1.0 if job.learned else 0.9
    kind = KIND_COST.get(job.envs, 1.0)
    return per * kind * (job.size / 100) ** 2 * (job.n_robots / 5)


# --------------------------------------------------------------------------------------
# The plan: which episodes each table needs
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Row:
    """One table row: a method (with shield on/off) on a map set with a team and guard."""

    method: Method
    shield: bool | None
    """True/False for learned rows; None for baselines (their own rule decides)."""
    maps: MapSet
    n_robots: int
    pacing: str

    @property
    def spec(self) -> str:
        if not self.method.spec:
            return ""
        return f"shield:{self.method.spec}" if self.shield else self.method.spec

    def jobs(self) -> list[Job]:
        if not self.method.spec:
            return []
        ms = self.maps
        return [
            Job(
                ms.envs,
                ms.size,
                k,
                s,
                self.n_robots,
                self.pacing,
                ms.max_ticks,
                self.method.name,
                bool(self.shield),
                self.spec,
                ms.n_maps,
                self.method.learned,
            )
            for k in range(ms.n_maps)
            for s in range(ms.seeds)
        ]

    def select(self, records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
        """This row's episodes among ``records`` (sorted as given)."""
        ms = self.maps
        return [
            r
            for r in records
            if r["method"] == self.method.name
            and r["shield"] == bool(self.shield)
            and r["envs"] == ms.envs
            and r["size"] == ms.size
            and r["n_robots"] == self.n_robots
            and r["pacing"] == self.pacing
            and r["max_ticks"] == ms.max_ticks
            and r["map_index"] < ms.n_maps
            and r["seed_index"] < ms.seeds
        ]


@dataclass(frozen=True)
class Plan:
    config: PaperConfig
    methods: tuple[Method, ...]
    table1: dict[str, list[Row]]
    """pacing -> rows."""
    table2: list[Row]
    generalisation: list[Row]
    notes: tuple[str, ...] = ()

    def rows(self) -> list[Row]:
        return (
            [r for rows in self.table1.values() for r in rows] + self.table2 + self.generalisation
        )

    def jobs(self) -> list[Job]:
        return sorted({j for r in self.rows() for j in r.jobs()})


def _baseline_methods(names: Sequence[str]) -> list[Method]:
    labels = dict(BASELINES)
    return [Method(n, labels.get(n, n), False, n, n) for n in names]


def make_plan(cfg: PaperConfig, manifest: Manifest) -> Plan:
    from worldsim.config import EpisodeConfig

    if cfg.pacings[0] != EpisodeConfig().pacing:
        raise InputError(f"the first pacing must be the default {EpisodeConfig().pacing!r}")
    base = _baseline_methods(cfg.baselines)
    learned = list(manifest.methods)
    methods = (*base, *learned)
    t1: dict[str, list[Row]] = {}
    for pacing in cfg.pacings:
        rows = [Row(m, None, cfg.table1, cfg.n_robots, pacing) for m in base]
        for m in learned:
            rows += [
                Row(m, True, cfg.table1, cfg.n_robots, pacing),
                Row(m, False, cfg.table1, cfg.n_robots, pacing),
            ]
        t1[pacing] = rows
    default_pacing = cfg.pacings[0]
    notes = []
    proposed = next((m for m in learned if m.name == "proposed" and m.spec), None)
    best = next(iter(_baseline_methods([BEST_BASELINE])))
    heads: list[tuple[Method, bool | None]] = []
    if proposed is not None:
        heads.append((proposed, True))
    else:
        why = next((m.missing for m in learned if m.name == "proposed"), "") or "not trained yet"
        notes.append(
            f"The default checkpoint (`proposed`) cannot be used ({why}): Tables II and the "
            f"generalisation table show the best baseline ({BEST_BASELINE}) only."
        )
    heads.append((best, None))
    t2 = [Row(m, sh, cfg.table2, n, default_pacing) for m, sh in heads for n in cfg.table2_robots]
    gen = [
        Row(m, sh, ms, cfg.n_robots, default_pacing) for ms in cfg.generalisation for m, sh in heads
    ]
    return Plan(cfg, methods, t1, t2, gen, tuple(notes))


# --------------------------------------------------------------------------------------
# Aggregation and tables
# --------------------------------------------------------------------------------------


def aggregate(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Mean/std of the table columns (``swarm eval``'s summarise) plus the capped count."""
    from swarm.commands.eval import summarise

    s = summarise(list(records))
    return {
        "n": len(records),
        "capped": sum(1 for r in records if r["capped"]),
        "mean": s["mean"],
        "std": s["std"],
    }


def fmt_pm(mean: float, std: float, scale: float = 1.0, digits: int = 1) -> str:
    return f"{mean * scale:.{digits}f} ± {std * scale:.{digits}f}"


STAT_HEADERS = (
    "comm ratio % (mean ± std)",
    "makespan ticks (mean ± std)",
    "max distance cells (mean ± std)",
    "coverage % (mean ± std)",
    "hit tick cap",
)


def stat_cells(agg: dict[str, Any]) -> list[str]:
    """The table cells of one aggregate (also used by the tests to re-derive them)."""
    mu, sd = agg["mean"], agg["std"]
    return [
        fmt_pm(mu["comm_ratio"], sd["comm_ratio"], 100.0),
        fmt_pm(mu["ticks"], sd["ticks"]),
        fmt_pm(mu["max_distance"], sd["max_distance"]),
        fmt_pm(mu["coverage"], sd["coverage"], 100.0),
        f"{agg['capped']}/{agg['n']}",
    ]


def _shield_cell(row: Row) -> str:
    if row.shield is None:
        return "built-in" if row.method.name == "greedy-conn" else "—"
    return "on" if row.shield else "off"


def _method_cell(m: Method) -> str:
    return f"{m.label} (`{m.name}`)"


def _md_table(headers: Sequence[str], rows: Sequence[Sequence[str]], left: int = 2) -> str:
    """A Markdown table; the first ``left`` columns are left-aligned, the rest right."""
    lines = ["| " + " | ".join(headers) + " |"]
    lines.append("|" + "|".join("---" if i < left else "---:" for i in range(len(headers))) + "|")
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _row_cells(row: Row, records: Sequence[dict[str, Any]]) -> list[str]:
    if not row.method.spec:
        return [row.method.missing or "not trained yet", *[""] * (len(STAT_HEADERS) - 1)]
    sel = row.select(records)
    if not sel:
        return ["not measured", *[""] * (len(STAT_HEADERS) - 1)]
    return stat_cells(aggregate(sel))


def table1_md(rows: Sequence[Row], records: Sequence[dict[str, Any]]) -> str:
    body = [[_method_cell(r.method), _shield_cell(r), *_row_cells(r, records)] for r in rows]
    return _md_table(("method", "shield", *STAT_HEADERS), body)


def table2_md(rows: Sequence[Row], records: Sequence[dict[str, Any]]) -> str:
    body = [
        [_method_cell(r.method), _shield_cell(r), str(r.n_robots), *_row_cells(r, records)]
        for r in rows
    ]
    return _md_table(("method", "shield", "robots", *STAT_HEADERS), body)


def generalisation_md(rows: Sequence[Row], records: Sequence[dict[str, Any]]) -> str:
    body = [
        [
            r.maps.label,
            _method_cell(r.method),
            _shield_cell(r),
            str(r.maps.max_ticks),
            *_row_cells(r, records),
        ]
        for r in rows
    ]
    return _md_table(("maps", "method", "shield", "tick cap", *STAT_HEADERS), body, left=3)


# --------------------------------------------------------------------------------------
# Targets
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Target:
    name: str
    pacing: str
    shield: bool
    measured: float | None
    """The comm ratio, or the makespan ratio; None = not measured."""
    threshold: float
    kind: str
    """'comm' (measured must be >= threshold) or 'ratio' (measured <= threshold)."""
    detail: str

    @property
    def passed(self) -> bool | None:
        if self.measured is None:
            return None
        if self.kind == "comm":
            return self.measured >= self.threshold - 1e-12
        return self.measured <= self.threshold + 1e-12

    @property
    def mark(self) -> str:
        return {True: "PASS", False: "FAIL", None: "not measured"}[self.passed]


def _mean(
    rows: Sequence[Row],
    name: str,
    shield: bool | None,
    pacing: str,
    key: str,
    records: Sequence[dict[str, Any]],
) -> float | None:
    row = next(
        (r for r in rows if r.method.name == name and r.shield == shield and r.pacing == pacing),
        None,
    )
    if row is None or not row.method.spec:
        return None
    sel = row.select(records)
    return float(aggregate(sel)["mean"][key]) if sel else None


def evaluate_targets(plan: Plan, records: Sequence[dict[str, Any]]) -> list[Target]:
    """The paper's claims, on Table I (each pacing): 100 % comm ratio for the proposed
    policy with the shield; makespan (mean ticks) <= 0.69 x imitation-only and <= 0.9 x
    greedy-conn, with the shield on and off (imitation-only compared with the same shield)."""
    out = []
    for pacing, rows in plan.table1.items():
        c = _mean(rows, "proposed", True, pacing, "comm_ratio", records)
        out.append(
            Target(
                "comm ratio 100 % (proposed, shield on)",
                pacing,
                True,
                c,
                1.0,
                "comm",
                "mean comm ratio" if c is not None else "proposed not measured",
            )
        )
        for shield in (True, False):
            p = _mean(rows, "proposed", shield, pacing, "ticks", records)
            il = _mean(rows, "imitation_only", shield, pacing, "ticks", records)
            g = _mean(rows, BEST_BASELINE, None, pacing, "ticks", records)
            r1 = p / il if p is not None and il is not None and il > 0 else None
            r2 = p / g if p is not None and g is not None and g > 0 else None
            out.append(
                Target(
                    "makespan proposed ≤ 0.69 × imitation-only",
                    pacing,
                    shield,
                    r1,
                    0.69,
                    "ratio",
                    _ratio_detail(p, il, "imitation-only"),
                )
            )
            out.append(
                Target(
                    "makespan proposed ≤ 0.9 × greedy-conn",
                    pacing,
                    shield,
                    r2,
                    0.9,
                    "ratio",
                    _ratio_detail(p, g, "greedy-conn"),
                )
            )
    return out


def _ratio_detail(p: float | None, other: float | None, name: str) -> str:
    if p is None:
        return "proposed not measured"
    if other is None:
        return f"{name} not measured"
    return f"{p:.1f} / {other:.1f} ticks"


def targets_md(targets: Sequence[Target]) -> str:
    body = []
    for t in targets:
        if t.measured is None:
            val = "not measured"
        elif t.kind == "comm":
            val = f"{100 * t.measured:.2f} %"
        else:
            val = f"{t.measured:.3f}"
        thr = f"{100 * t.threshold:.0f} %" if t.kind == "comm" else f"≤ {t.threshold:g}"
        body.append([t.name, t.pacing, "on" if t.shield else "off", val, thr, t.detail, t.mark])
    heads = ("target", "pacing", "shield", "result", "measured", "needed", "from")
    return _md_table(heads, [[*b[:3], b[6], *b[3:6]] for b in body], left=4)


# --------------------------------------------------------------------------------------
# Plots (OpenCV: already a dependency, so the bench needs nothing extra)
# --------------------------------------------------------------------------------------

PALETTE_RGB = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
)


def _bgr(i: int) -> tuple[int, int, int]:
    r, g, b = PALETTE_RGB[i % len(PALETTE_RGB)]
    return (b, g, r)


@dataclass
class Series:
    label: str
    x: np.ndarray
    y: np.ndarray
    color: tuple[int, int, int]
    dashed: bool = False


@dataclass
class Panel:
    title: str
    xlabel: str
    ylabel: str
    series: list[Series]
    ylim: tuple[float, float] | None = None


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """Round tick values covering [lo, hi]."""
    if not hi > lo:
        hi = lo + 1.0
    raw = (hi - lo) / max(n, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if raw <= m * mag)
    first = math.ceil(lo / step - 1e-9) * step
    count = math.floor((hi - first) / step + 1e-9) + 1
    return [round(first + i * step, 10) for i in range(count)]


def _text(
    img: np.ndarray,
    s: str,
    org: tuple[int, int],
    scale: float = 0.45,
    color: tuple[int, int, int] = (0, 0, 0),
    center: bool = False,
    right: bool = False,
) -> None:
    import cv2

    (w, _h), _ = cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x = org[0] - w // 2 if center else org[0] - w if right else org[0]
    cv2.putText(img, s, (x, org[1]), cv2.FONT_HERSHEY_SIMPLEX, scale, color, 1, cv2.LINE_AA)


def _vtext(img: np.ndarray, s: str, cx: int, cy: int, scale: float = 0.45) -> None:
    import cv2

    (w, h), base = cv2.getTextSize(s, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    tile = np.full((h + base + 4, w + 4, 3), 255, np.uint8)
    cv2.putText(tile, s, (2, h + 2), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    tile = cv2.rotate(tile, cv2.ROTATE_90_COUNTERCLOCKWISE)
    th, tw = tile.shape[:2]
    y0, x0 = max(0, cy - th // 2), max(0, cx - tw // 2)
    y1, x1 = min(img.shape[0], y0 + th), min(img.shape[1], x0 + tw)
    img[y0:y1, x0:x1] = np.minimum(img[y0:y1, x0:x1], tile[: y1 - y0, : x1 - x0])


def _polyline(img: np.ndarray, pts: np.ndarray, color: tuple[int, int, int], dashed: bool) -> None:
    import cv2

    if len(pts) < 2:
        if len(pts) == 1:
            cv2.circle(img, tuple(int(v) for v in pts[0]), 2, color, -1, cv2.LINE_AA)
        return
    if not dashed:
        cv2.polylines(img, [pts.astype(np.int32)], False, color, 2, cv2.LINE_AA)
        return
    on, left, period = True, 8.0, 8.0  # 8 px dash, 8 px gap
    for a, b in itertools.pairwise(pts):
        seg = b - a
        length = float(np.hypot(*seg))
        t = 0.0
        while t < length:
            step = min(left, length - t)
            if on:
                p0, p1 = a + seg * (t / length), a + seg * ((t + step) / length)
                cv2.line(
                    img, (int(p0[0]), int(p0[1])), (int(p1[0]), int(p1[1])), color, 2, cv2.LINE_AA
                )
            t += step
            left -= step
            if left <= 1e-9:
                on, left = not on, period


def _draw_panel(img: np.ndarray, x0: int, w: int, h: int, p: Panel) -> None:
    import cv2

    left, right, top, bottom = 85, 15, 35, 50
    ax0, ay0, ax1, ay1 = x0 + left, top, x0 + w - right, h - bottom
    xs = [s.x[np.isfinite(s.y)] for s in p.series]
    ys = [s.y[np.isfinite(s.y)] for s in p.series]
    allx = np.concatenate(xs) if xs else np.zeros(0)
    ally = np.concatenate(ys) if ys else np.zeros(0)
    xlo, xhi = (float(allx.min()), float(allx.max())) if allx.size else (0.0, 1.0)
    if p.ylim is not None:
        ylo, yhi = p.ylim
    elif ally.size:
        ylo, yhi = float(ally.min()), float(ally.max())
        pad = 0.05 * (yhi - ylo) if yhi > ylo else max(abs(yhi), 1.0) * 0.1
        ylo, yhi = ylo - pad, yhi + pad
    else:
        ylo, yhi = 0.0, 1.0
    if xhi <= xlo:
        xhi = xlo + 1.0
    xt, yt = nice_ticks(xlo, xhi), nice_ticks(ylo, yhi)

    def px(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        u = ax0 + (x - xlo) / (xhi - xlo) * (ax1 - ax0)
        v = ay1 - (y - ylo) / (yhi - ylo) * (ay1 - ay0)
        return np.stack([u, v], 1)

    for v in xt:
        u = round(ax0 + (v - xlo) / (xhi - xlo) * (ax1 - ax0))
        cv2.line(img, (u, ay0), (u, ay1), (225, 225, 225), 1)
        _text(img, f"{v:g}", (u, ay1 + 18), 0.4, center=True)
    for v in yt:
        q = round(ay1 - (v - ylo) / (yhi - ylo) * (ay1 - ay0))
        cv2.line(img, (ax0, q), (ax1, q), (225, 225, 225), 1)
        _text(img, f"{v:g}", (ax0 - 6, q + 4), 0.4, right=True)
    for s, sx, sy in zip(p.series, xs, ys, strict=True):
        if sx.size:
            _polyline(img, px(sx.astype(float), sy.astype(float)), s.color, s.dashed)
    cv2.rectangle(img, (ax0, ay0), (ax1, ay1), (0, 0, 0), 1)
    _text(img, p.title, ((ax0 + ax1) // 2, 22), 0.55, center=True)
    _text(img, p.xlabel, ((ax0 + ax1) // 2, h - 12), 0.45, center=True)
    _vtext(img, p.ylabel, x0 + 14, (ay0 + ay1) // 2)


def render_chart(
    path: Path, panels: Sequence[Panel], panel_w: int = 600, panel_h: int = 420
) -> Path:
    """Panels side by side plus one legend (unique labels) on the right; writes a PNG."""
    import cv2

    legend: list[Series] = []
    for p in panels:
        for s in p.series:
            if s.label not in {e.label for e in legend}:
                legend.append(s)
    leg_w = 330 if legend else 0
    h = max(panel_h, 40 + 22 * len(legend))
    img = np.full((h, panel_w * len(panels) + leg_w, 3), 255, np.uint8)
    for i, p in enumerate(panels):
        _draw_panel(img, i * panel_w, panel_w, panel_h, p)
    lx = panel_w * len(panels) + 10
    for i, s in enumerate(legend):
        y = 45 + 22 * i
        _polyline(img, np.array([[lx, y - 4], [lx + 34, y - 4]], float), s.color, s.dashed)
        _text(img, s.label, (lx + 42, y), 0.42)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise InputError(f"cannot write '{path}'; pass a writable --out folder")
    return path


def mean_coverage_curve(records: Sequence[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    """(ticks, mean coverage): each episode's curve, held at its final value after it ends."""
    if not records:
        return np.zeros(0), np.zeros(0)
    step = int(records[0]["coverage_curve_step"])
    length = max(len(r["coverage_curve"]) for r in records)
    grid = np.zeros((len(records), length))
    for i, r in enumerate(records):
        c = np.asarray(r["coverage_curve"], float)
        grid[i, : len(c)] = c
        grid[i, len(c) :] = float(r["coverage"])
    return np.arange(length) * step, grid.mean(0)


def coverage_plot(plan: Plan, records: Sequence[dict[str, Any]], path: Path) -> Path:
    colors = {m.name: _bgr(i) for i, m in enumerate(plan.methods)}
    panels = []
    for pacing, rows in plan.table1.items():
        series = []
        for r in rows:
            sel = r.select(records) if r.method.spec else []
            if not sel:
                continue
            x, y = mean_coverage_curve(sel)
            tag = "" if r.shield is None else (" +shield" if r.shield else " no shield")
            series.append(
                Series(
                    f"{r.method.name}{tag}", x, 100 * y, colors[r.method.name], r.shield is False
                )
            )
        ms = plan.config.table1
        panels.append(
            Panel(
                f"{plan.config.n_robots} robots, {ms.envs} maps, pacing={pacing}",
                "tick",
                "mean coverage %",
                series,
                (0.0, 100.0),
            )
        )
    return render_chart(path, panels)


def read_log(path: Path) -> dict[str, np.ndarray]:
    """A train_log.csv as columns of floats (blank/non-numeric cells are NaN)."""
    import csv

    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    cols: dict[str, list[float]] = {}
    for r in rows:
        for k, v in r.items():
            if k is None:
                continue
            try:
                f = float(v) if v not in (None, "") else math.nan
            except ValueError:
                f = math.nan
            cols.setdefault(k, []).append(f)
    return {k: np.asarray(v, float) for k, v in cols.items()}


def training_plot(
    logs: dict[str, Path], path: Path, root: Path = REPO
) -> tuple[Path | None, list[str]]:
    """Loss and eval return against round/iteration for each listed log that exists."""
    notes: list[str] = []
    loss, ret = [], []
    for i, (name, p) in enumerate(sorted(logs.items())):
        if not p.is_file():
            notes.append(f"training log `{name}` (`{_rel(p, root)}`) not found")
            continue
        cols = read_log(p)
        xkey = next((k for k in ("round", "iteration", "iter", "step") if k in cols), None)
        n = max((len(v) for v in cols.values()), default=0)
        x = cols[xkey] if xkey else np.arange(n, dtype=float)
        c = _bgr(i)
        if "loss" in cols:
            loss.append(Series(f"{name} loss", x, cols["loss"], c))
        if "val_loss" in cols and np.isfinite(cols["val_loss"]).any():
            loss.append(Series(f"{name} val_loss", x, cols["val_loss"], c, True))
        if "eval_return" in cols:
            ret.append(Series(f"{name} eval_return", x, cols["eval_return"], c))
    if not loss and not ret:
        return None, notes
    panels = [
        Panel("training loss", "round / iteration", "loss", loss),
        Panel("evaluation return", "round / iteration", "eval_return", ret),
    ]
    return render_chart(path, [p for p in panels if p.series]), notes


# --------------------------------------------------------------------------------------
# Provenance and output
# --------------------------------------------------------------------------------------


def git_commit(root: Path = REPO) -> str:
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            # what the benchmarks write (reports/, BENCHMARKS.md) is not the code that ran
            ["git", "status", "--porcelain", "--untracked-files=normal", "--", ".", ":(exclude)reports",
             ":(exclude)BENCHMARKS.md"],
            cwd=root,
            capture_output=True,
            text=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return sha + (" (with uncommitted changes)" if dirty else "") if sha else "unknown"


class ArgumentParser(argparse.ArgumentParser):
    """The bench scripts' argparse: an error is one line (the script, the error, ``--help``)
    and exit code 2, as the ``swarm`` commands say it."""

    def error(self, message: str) -> NoReturn:
        sys.stderr.write(f"{self.prog}: error: {message} (see --help)\n")
        raise SystemExit(2)


def at_least(low: int, high: int | None = None) -> Callable[[str], int]:
    """An argparse ``type`` for a count: an int in [low, high], else argparse's one-line
    usage error and exit code 2 (a count of 0 gave a traceback after the run, or a vacuous
    report)."""

    def parse(text: str) -> int:
        v = plain_int(text)  # int() took '1_0' as 10
        if v is None:
            raise argparse.ArgumentTypeError(plain_int_error(text))
        if v < low or (high is not None and v > high):
            raise argparse.ArgumentTypeError(f"{v} is out of range: use {low}" + (f"..{high}" if high is not None else " or more"))
        return v

    return parse


def fraction(text: str) -> float:
    """An argparse ``type`` for a probability in [0, 1)."""
    v = plain_float(text)  # float() took '0_5' as 5.0
    if v is None:
        raise argparse.ArgumentTypeError(plain_float_error(text))
    if not 0.0 <= v < 1.0:
        raise argparse.ArgumentTypeError(f"{v} is out of range: use 0 <= p < 1")
    return v


def script_main(main: Callable[[], int | None], name: str) -> None:
    """Run a bench script's ``main``: bad input it finds (an InputError: a checkpoint that
    does not load, a missing file) ends it with one line and exit code 2, no traceback."""
    try:
        rc = main()
    except InputError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    raise SystemExit(rc or 0)


def end_by_pid(procs: Sequence[subprocess.Popen], wait_s: float = 10.0) -> None:
    """End every process a bench trial started, by PID: SIGTERM, then SIGKILL after ``wait_s``."""
    import signal

    for p in procs:
        if p.poll() is None:
            os.kill(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=wait_s)
        except subprocess.TimeoutExpired:
            os.kill(p.pid, signal.SIGKILL)
            p.wait(timeout=wait_s)


OUT_HELP = "where the report goes: a file stem (STEM.md and STEM.json are written) or a folder"


def checkout(rel: str) -> str:
    """A bench script's default output, ``rel`` in this checkout wherever the script runs (as
    ``swarm bench paper``'s defaults); paths given on the command line are read from the
    current folder."""
    return str(REPO / rel)


def shown(path: str | Path) -> str:
    """``path`` as a report names it: from the checkout's root when it lies in this checkout (a
    default output is an absolute path, which would name this host's folders), else as given."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def out_stem(out: str | Path, name: str, exts: Sequence[str] = (".md", ".json")) -> Path:
    """The report's file stem for a bench script's ``--out``: a stem as given (a ``.md`` or
    ``.json`` ending dropped; other dots kept: the reports are STEM.md and STEM.json), or
    ``out/name`` when ``out`` is a folder or ends in a slash. Call it before measuring: an
    output that cannot be written is an InputError at once (:func:`script_main` makes it one
    line and exit code 2), not a traceback after the run. The folder is made."""
    text = str(out)
    p = Path(out)
    if p.is_dir() or text.endswith(("/", os.sep)):
        p = p / name
    elif p.suffix in (".md", ".json"):
        p = p.with_suffix("")
    for ext in exts:
        check_writable(p.with_name(p.name + ext), "--out")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out {text!r}: {exc.strerror or exc}; pass a folder or file stem you can write") from None
    return p


def commit_after(start: str, root: Path = REPO) -> str:
    """``start`` (what :func:`git_commit` said when the run began), and where HEAD is now
    if it moved during the run."""
    end = git_commit(root).split(" ")[0]
    return start if end == start.split(" ")[0] else f"{start}; HEAD moved to {end} during the run"


def host() -> str:
    """The machine, without a worker count (for benchmarks that have no pool)."""
    return machine(1).rsplit(",", 1)[0]


def header_line(start: str) -> str:
    """``> commit X · machine`` for a report whose run started at commit ``start``."""
    return f"> commit {commit_after(start)} · {host()}"


def machine(workers: int) -> str:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.machine()} {model}".strip() + f", {os.cpu_count()} cores, {workers} workers"


@dataclass
class Provenance:
    command: str
    date: str
    commit: str
    machine: str
    wall_s: float = 0.0

    def header(self) -> str:
        return (
            f"> `{self.command}` · {self.date} · commit {self.commit} · {self.machine} · "
            f"wall time {self.wall_s:.0f} s"
        )


@dataclass
class PaperResult:
    plan: Plan
    records: list[dict[str, Any]]
    targets: list[Target]
    provenance: Provenance
    files: dict[str, Path]
    tables: dict[str, str]
    notes: list[str]


def write_raw(path: Path, prov: Provenance, plan: Plan, records: Sequence[dict[str, Any]]) -> None:
    """One JSON document, each episode on its own line; gzip when ``path`` ends in ``.gz``."""
    meta = {
        **asdict(prov),
        "quick": plan.config.quick,
        "config": json.loads(json.dumps(asdict(plan.config))),
        "methods": [asdict(m) | {"spec": m.display if m.learned else m.spec} for m in plan.methods],
        "seed_rule": "seed = map_index * 1000 + seed_index",
        "std": "population (ddof=0)",
    }
    body = ",\n".join(json.dumps(r, sort_keys=True) for r in records)
    text = '{"meta": ' + json.dumps(meta, sort_keys=True) + ',\n"episodes": [\n' + body + "\n]}\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    if path.suffix == ".gz":  # 6.5 MB of JSON for the full protocol, 1.2 MB compressed
        import gzip

        with open(tmp, "wb") as f, gzip.GzipFile(filename="", mode="wb", fileobj=f, mtime=0) as gz:
            gz.write(text.encode())  # mtime 0: the same rows give the same bytes
    else:
        tmp.write_text(text)
    os.replace(tmp, path)


def read_raw(path: Path) -> dict[str, Any]:
    """What :func:`write_raw` wrote (gzip or plain, by the suffix)."""
    import gzip

    data = gzip.decompress(path.read_bytes()) if path.suffix == ".gz" else path.read_bytes()
    return json.loads(data)


def _doc(title: str, prov: Provenance, intro: str, table: str, notes: Sequence[str] = ()) -> str:
    parts = [f"# {title}", "", prov.header(), "", intro, "", table, ""]
    parts += [f"- {n}" for n in notes]
    return "\n".join(parts).rstrip() + "\n"


def benchmarks_file(path: str | Path, flag: str = "--benchmarks", report: Path | None = None) -> Path:
    """``path`` if a generated section may be written into it: a Markdown file (``.md``) that
    is a regular file or not there yet, writable, and not ``report`` (the script's own STEM.md,
    which would then hold the report twice). Said before any work: a CSV log, a state JSON or
    a manifest given here had the section appended to it after the run."""
    from worldsim.errors import InputError, check_writable, distinct_paths

    p = Path(path)
    if report is not None:
        distinct_paths({flag: p}, {"--out": report})
    check_writable(p, flag)  # a folder, a place nothing can be written: said in its words
    if p.suffix.lower() != ".md":
        raise InputError(f"{flag} {str(p)!r} is not a Markdown file: it gets a generated section rewritten in it; "
                         "pass BENCHMARKS.md or another .md file")
    if p.exists() and not p.is_file():
        raise InputError(f"{flag} {str(p)!r} is not a regular file; pass a .md file")
    return p


def rewrite_section(path: Path, section: str, name: str = "swarm bench paper") -> None:
    """Replace (or append) the section that ``name`` generates in ``path`` (a .md file,
    :func:`benchmarks_file`); keep everything else."""
    from worldsim.errors import replace_atomically

    benchmarks_file(path)
    begin, end = f"<!-- BEGIN {name} (generated; edits here are overwritten) -->", f"<!-- END {name} -->"
    old = (
        path.read_text()
        if path.is_file()
        else "# Benchmarks\n\nGenerated sections are rewritten by the command named in them.\n"
    )
    block = f"{begin}\n{section.rstrip()}\n{end}"
    pat = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    new = (
        pat.sub(lambda _m: block, old, count=1)
        if pat.search(old)
        else old.rstrip() + "\n\n" + block + "\n"
    )
    text = new if new.endswith("\n") else new + "\n"
    replace_atomically(path, lambda f: f.write(text.encode()))
    if name != "swarm bench paper":  # which names its --benchmarks file in its plan; a script's --out elsewhere does
        # not move this section, so a scratch run's rewrite of the checkout's BENCHMARKS.md is said, not silent
        print(f"section '{name}' of {path} rewritten (--benchmarks FILE puts it in another file)", file=sys.stderr)


def publish(md: list[str], out: Path, benchmarks: Path, name: str) -> None:
    """Write the report ``md`` (its first line a ``# `` title) to ``out``.md and the same,
    one heading level down and naming the file, as ``name``'s section of ``benchmarks``."""
    out = out.with_name(out.name + ".md")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(md) + "\n")
    section = ["#" + md[0], *md[1:], "", f"File `{out}`."]
    rewrite_section(benchmarks, "\n".join(section), name=name)


def _rel(p: Path, base: Path) -> str:
    try:
        return os.path.relpath(p, base)
    except ValueError:
        return str(p)


def run_paper(
    cfg: PaperConfig,
    out: Path,
    manifest_path: Path | None,
    benchmarks: Path | None,
    command: str,
    root: Path = REPO,
    log: Callable[[str], None] | None = None,
) -> PaperResult:
    """Run the plan, write the raw JSON, tables, plots and the BENCHMARKS.md section."""
    say = log or (lambda _s: None)
    t0 = time.perf_counter()
    manifest = load_manifest(manifest_path, root)
    manifest = replace(manifest, methods=check_loadable(manifest.methods))
    plan = make_plan(cfg, manifest)
    jobs = plan.jobs()
    say(f"{len(jobs)} episodes (de-duplicated), {cfg.workers} worker(s)")
    commit = git_commit(root)  # the code that runs: taken before, checked after
    records = run_jobs(jobs, cfg.workers, say)
    prov = Provenance(
        command,
        datetime.now().astimezone().strftime("%Y-%m-%d %H:%M %Z"),
        commit_after(commit, root),
        machine(cfg.workers),
    )
    targets = evaluate_targets(plan, records)
    notes = list(plan.notes)
    missing = [m for m in plan.methods if m.learned and not m.spec]
    notes += [f"`{m.name}`: {m.missing}" for m in missing]

    out.mkdir(parents=True, exist_ok=True)
    files = {"raw": out / "paper_raw.json.gz", "coverage": out / "paper_coverage.png"}
    coverage_plot(plan, records, files["coverage"])
    train_png, train_notes = training_plot(manifest.training, out / "paper_training.png", root)
    notes += train_notes
    if train_png is not None:
        files["training"] = train_png
    elif not manifest.training:
        notes.append("no training logs listed in the manifest ([training]); no training-curve plot")

    ms1, ms2 = cfg.table1, cfg.table2
    pacings = list(plan.table1)
    t1_intro = (
        f"Table I — {cfg.n_robots} robots on {ms1.n_maps} `{ms1.envs}` maps ({ms1.size}x{ms1.size}) "
        f"× {ms1.seeds} seed(s), tick cap {ms1.max_ticks}, motion guard pacing=`{{pacing}}`{{what}}. "
        "Makespan = ticks until 99 % explored (or the cap) and the largest distance one robot "
        "travelled. Baselines apply their own rule (greedy-conn carries a built-in shield)."
    )
    tables = {}
    for i, pacing in enumerate(pacings):
        tables[f"table1_{pacing}"] = table1_md(plan.table1[pacing], records)
        name = "paper_table1.md" if i == 0 else f"paper_table1_{pacing}.md"
        files[f"table1_{pacing}"] = out / name
    tables["table2"] = table2_md(plan.table2, records)
    tables["generalisation"] = generalisation_md(plan.generalisation, records)
    tables["targets"] = targets_md(targets)
    files["table2"] = out / "paper_table2.md"
    files["generalisation"] = out / "paper_generalisation.md"
    files["targets"] = out / "paper_targets.md"
    prov.wall_s = time.perf_counter() - t0

    intros = {}
    for i, pacing in enumerate(pacings):
        what = (
            " (the default `EpisodeConfig()`)"
            if i == 0
            else " (the paper's setting is closer to this)"
        )
        intros[f"table1_{pacing}"] = t1_intro.format(pacing=pacing, what=what)
    intros["table2"] = (
        f"Table II — {', '.join(map(str, cfg.table2_robots))} robots on {ms2.n_maps} `{ms2.envs}` maps "
        f"× {ms2.seeds} seed(s), pacing=`{pacings[0]}` (default), tick cap {ms2.max_ticks}."
    )
    intros["generalisation"] = (
        f"Generalisation — {cfg.n_robots} robots, pacing=`{pacings[0]}`, one seed per map; "
        "random maps larger than the 100x100 training maps, and maze/office maps never seen in "
        "training. The tick cap scales with the map's area."
    )
    intros["targets"] = (
        "The paper's claims checked on Table I (mean ticks as makespan); a row that is not "
        "trained yet makes its target 'not measured'."
    )
    titles = {f"table1_{p}": f"Paper Table I (pacing={p})" for p in pacings}
    titles |= {
        "table2": "Paper Table II (team size)",
        "generalisation": "Paper generalisation",
        "targets": "Paper targets",
    }
    for key, text in tables.items():
        files[key].write_text(_doc(titles[key], prov, intros[key], text, notes))
    write_raw(files["raw"], prov, plan, records)

    if benchmarks is not None:
        base = benchmarks.parent
        sec = [f"## Paper evaluation (`{command}`)", "", prov.header(), ""]
        if cfg.quick:
            sec += [
                "Quick run: fewer maps and seeds than the full protocol (`swarm bench paper`).",
                "",
            ]
        sec += ["### Targets", "", tables["targets"], ""]
        for key in [*(f"table1_{p}" for p in pacings), "table2", "generalisation"]:
            sec += [f"### {titles[key]}", "", intros[key], "", tables[key], ""]
        sec += ["### Plots", "", f"![mean coverage over time]({_rel(files['coverage'], base)})", ""]
        if "training" in files:
            sec += [f"![training curves]({_rel(files['training'], base)})", ""]
        if notes:
            sec += ["### Notes", "", *[f"- {n}" for n in notes], ""]
        sec += [f"Raw per-episode results: `{_rel(files['raw'], base)}`."]
        rewrite_section(benchmarks, "\n".join(sec))
        files["benchmarks"] = benchmarks
    return PaperResult(plan, records, targets, prov, files, tables, notes)


def plan_summary(
    cfg: PaperConfig, manifest_path: Path | None, root: Path = REPO
) -> tuple[Plan, int, float, Manifest]:
    """(plan, episodes, estimated wall seconds, manifest) without running anything; each
    learned policy is opened once (:func:`check_loadable`), so the plan names one that cannot be."""
    manifest = load_manifest(manifest_path, root)
    manifest = replace(manifest, methods=check_loadable(manifest.methods))
    plan = make_plan(cfg, manifest)
    jobs = plan.jobs()
    return plan, len(jobs), estimate_wall(jobs, cfg.workers), manifest


def estimate_wall(jobs: Sequence[Job], workers: int) -> float:
    """Estimated wall seconds: CPU estimate over the share of cores the workers get, given
    the current 1-minute load average (other jobs)."""
    cores = os.cpu_count() or 1
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = 0.0
    w = max(1, min(workers, len(jobs) or 1))
    share = min(1.0, cores / (load + w))
    return sum(estimate_cost(j) for j in jobs) / (w * share)


if __name__ == "__main__":  # the library behind `swarm bench paper` (and the scripts' helpers), not a script
    print("bench/paper.py: error: it is the code behind `swarm bench paper`; run that (`swarm bench paper --help`)",
          file=sys.stderr)
    sys.exit(2)
