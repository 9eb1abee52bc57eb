"""The same in-process ``swarm bench paper`` episodes in two (or more) checkouts, side by side:
which episodes a code change moves, and by how much.

    python bench/ab_trees.py --trees ../base,. [--pacing all] [--first-map 0] [--maps 10]
                             [--seeds 3] [--methods nearest,hungarian,proposed] [--shield on,off]
                             [--envs test] [--size 100] [--robots 5]
                             [--committed reports/paper_raw.json.gz]
                             [--out reports/ab_trees_<name>]

Each tree is a checkout with its compiled kernels (``worldsim/*.so``) in place; the first is the
baseline. Each tree's episodes run in one process of its own (two trees take two cores), with
that tree first on ``sys.path``, through that tree's own ``bench/paper.py`` (``run_job``: the
episode exactly as ``swarm bench paper`` runs it, its manifest's policies included; the guard's
forced moves are counted around it), so a tree need not hold this script. Episode ``(map k,
seed s)`` is the paper's: map ``k`` of the map set (Tables I and II: ``test``, 100x100;
``--envs maze`` etc.: a generalisation row's), seed ``k * 1000 + s``, the set's tick cap. An
episode has changed if its ticks, decisions, comm ratio or disconnections differ.
``--committed`` also compares the first tree with the per-episode records a ``swarm bench
paper`` run wrote (``reports/paper_raw.json.gz``), to tell a change of the diff from drift
since that run.
"""

from __future__ import annotations

import gzip
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

FIELDS = ("ticks", "decisions", "comm_ratio", "disconnections")
"""The per-episode values compared; an episode 'changed' if any of them differs."""
KEY = ("method", "shield", "envs", "size", "n_robots", "map_index", "seed_index", "pacing", "max_ticks")


def worker(spec_path: str, out_path: str) -> None:
    """Run in a tree (cwd; its bench/ first on sys.path): the jobs ``spec_path`` names."""
    here = Path.cwd()
    sys.path[:1] = [str(here / "bench"), str(here)]
    import paper  # this tree's bench/paper.py

    import worldsim.runner as runner

    # the guard's forced moves, which run_job's records leave out: counted around run_episode
    forced: list[tuple[int, int]] = []
    run_episode = runner.run_episode

    def counted(*args, **kw):
        res = run_episode(*args, **kw)
        forced.append((int(getattr(res.state, "n_forced", -1)), int(getattr(res.state, "n_stall_forced", -1))))
        return res

    runner.run_episode = counted

    spec = json.loads(Path(spec_path).read_text())
    full = paper.full_config()
    sets = [full.table1, *full.generalisation]
    ms = next(m for m in sets if m.envs == spec["envs"] and m.size == spec["size"])
    base = paper._baseline_methods(full.baselines)
    learned = list(paper.check_loadable(paper.load_manifest(here / paper.DEFAULT_MANIFEST).methods))
    rows = []
    for m in (*base, *learned):
        if m.name not in spec["methods"]:
            continue
        shields = [None] if not m.learned else [s == "on" for s in spec["shield"]]
        rows += [paper.Row(m, sh, ms, spec["robots"], spec["pacing"]) for sh in shields]
    jobs = sorted(
        {j for r in rows for j in r.jobs() if spec["first_map"] <= j.map_index < spec["maps"] and j.seed_index < spec["seeds"]}
    )
    missing = [m.name for m in learned if m.name in spec["methods"] and not m.spec]
    paper._init_worker()
    recs = []
    for job in jobs:  # one process per tree, so that the counts above are this process's
        forced.clear()
        recs.append(paper.run_job(job))
        recs[-1]["forced_moves"], recs[-1]["stall_moves"] = forced[-1]
        recs[-1].pop("coverage_curve", None)
    Path(out_path).write_text(json.dumps({"records": recs, "missing": missing,
                                          "commit": paper.git_commit(here)}))


def _key(r: dict) -> tuple:
    return tuple(r[k] for k in KEY)


def _changed(a: dict, b: dict) -> bool:
    return any(a[f] != b[f] for f in FIELDS)


def _forced(rs: list[dict]) -> str:
    if any("forced_moves" not in r for r in rs):
        return "?"
    return f"{sum(r['forced_moves'] for r in rs)} ({sum(r['stall_moves'] for r in rs)})"


def _mean(rs: list[dict], f: str) -> float:
    return statistics.fmean(float(r[f]) for r in rs) if rs else float("nan")


def compare(a: list[dict], b: list[dict], name_a: str, name_b: str) -> tuple[str, int]:
    """Markdown: per method row, how many episodes changed and the row means in each; and the
    number of changed episodes."""
    by_b = {_key(r): r for r in b}
    pairs = [(r, by_b[_key(r)]) for r in a if _key(r) in by_b]
    rows: dict[tuple, list] = {}
    for ra, rb in pairs:
        rows.setdefault((ra["method"], ra["shield"], ra["learned"]), []).append((ra, rb))
    out = [
        f"| method | shield | episodes | changed | mean Δticks (changed) | max abs Δticks | "
        f"ticks {name_a} → {name_b} | comm ratio % {name_a} → {name_b} | "
        f"disconnections {name_a} → {name_b} | decisions {name_a} → {name_b} | capped {name_a} → {name_b} | "
        f"forced moves (stall rule's), all episodes {name_a} → {name_b} |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    total = 0
    for (method, shield, learned), ps in rows.items():
        ch = [(x, y) for x, y in ps if _changed(x, y)]
        total += len(ch)
        dt = [y["ticks"] - x["ticks"] for x, y in ch]
        xa, yb = [x for x, _ in ps], [y for _, y in ps]
        out.append(
            f"| {method} | {('on' if shield else 'off') if learned else '—'} | {len(ps)} | {len(ch)} | "
            f"{statistics.fmean(dt) if dt else 0:+.1f} | {max(map(abs, dt), default=0)} | "
            f"{_mean(xa, 'ticks'):.1f} → {_mean(yb, 'ticks'):.1f} | "
            f"{100 * _mean(xa, 'comm_ratio'):.2f} → {100 * _mean(yb, 'comm_ratio'):.2f} | "
            f"{_mean(xa, 'disconnections'):.2f} → {_mean(yb, 'disconnections'):.2f} | "
            f"{_mean(xa, 'decisions'):.1f} → {_mean(yb, 'decisions'):.1f} | "
            f"{sum(x['capped'] for x in xa)} → {sum(y['capped'] for y in yb)} | "
            f"{_forced(xa)} → {_forced(yb)} |"
        )
    lines = ["\n".join(out)]
    detail = [
        f"- {x['method']}{'' if not x['learned'] else (' shield on' if x['shield'] else ' shield off')} "
        f"test:{x['map_index']} seed {x['map_index'] * 1000 + x['seed_index']}: "
        + ", ".join(f"{f} {x[f]:.4g} → {y[f]:.4g}" for f in FIELDS if x[f] != y[f])
        for (x, y) in ((x, y) for ps in rows.values() for x, y in ps if _changed(x, y))
    ]
    if detail:
        lines.append("Changed episodes:\n\n" + "\n".join(detail))
    return "\n\n".join(lines), total


def main() -> int:
    # paper is this checkout's bench/paper.py here (a worker imports its own tree's)
    from paper import OUT_HELP, ArgumentParser, at_least, out_stem

    from worldsim.errors import InputError

    ap = ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--trees", required=True, help="two or more checkouts, comma-separated; the first is the baseline")
    ap.add_argument("--pacing", default="all", choices=("all", "leader"))
    ap.add_argument("--envs", default="test", help="test (Table I/II) or a generalisation row's maps: random, maze, office")
    ap.add_argument("--size", type=at_least(1), default=100, help="the map side (random: 150 or 200)")
    ap.add_argument("--robots", type=at_least(1), default=5, help="team size (Table II: 3..8)")
    ap.add_argument("--maps", type=at_least(1), default=10, help="maps up to MAPS-1 (Table I has 50, the generalisation rows 10)")
    ap.add_argument("--first-map", type=at_least(0), default=0, help="the first map (FIRST..MAPS-1)")
    ap.add_argument("--seeds", type=at_least(1), default=3, help="seeds 0..SEEDS-1 per map (Table I has 3, the generalisation rows 1)")
    ap.add_argument("--methods", default="nearest,greedy-conn,expert,hungarian,proposed,no_transformer,"
                    "no_future_poses,imitation_only")
    ap.add_argument("--shield", default="on,off", help="learned rows: on, off or on,off")
    ap.add_argument("--committed", help="a swarm bench paper raw file (reports/paper_raw.json.gz)")
    ap.add_argument("--out", help=OUT_HELP + " (default: none, the report is printed only)")
    a = ap.parse_args()
    trees = [Path(t).resolve() for t in a.trees.split(",") if t]
    bad = [str(t) for t in trees if not (t / "bench" / "paper.py").is_file()]
    shields = [s for s in a.shield.split(",") if s]
    known = {("test", 100), ("random", 150), ("random", 200), ("maze", 100), ("office", 100)}
    if len(trees) < 2 or bad:
        raise InputError(f"--trees: give two or more checkouts holding bench/paper.py (not one: {', '.join(bad) or a.trees})")
    if not shields or not set(shields) <= {"on", "off"}:
        raise InputError(f"--shield {a.shield!r}: write on, off or on,off")
    if a.first_map >= a.maps:
        raise InputError(f"--first-map {a.first_map} must be below --maps {a.maps}")
    if (a.envs, a.size) not in known:
        raise InputError(f"--envs {a.envs} --size {a.size} is no map set of swarm bench paper's; "
                         "use test 100, random 150 or 200, maze 100 or office 100")
    if a.committed and not Path(a.committed).is_file():
        raise InputError(f"--committed {a.committed!r}: no such file; pass reports/paper_raw.json.gz")
    out = out_stem(a.out, "ab_trees") if a.out else None
    spec = {"pacing": a.pacing, "envs": a.envs, "size": a.size, "robots": a.robots, "first_map": a.first_map, "maps": a.maps, "seeds": a.seeds, "methods": a.methods.split(","),
            "shield": shields}
    with tempfile.TemporaryDirectory() as tmp:
        sp = Path(tmp, "spec.json")
        sp.write_text(json.dumps(spec))
        procs = []
        for i, t in enumerate(trees):
            env = dict(os.environ, PYTHONPATH=str(t))
            cmd = [sys.executable, str(Path(__file__).resolve()), "--_worker", str(sp), str(Path(tmp, f"{i}.json"))]
            procs.append(subprocess.Popen(cmd, cwd=t, env=env))
        rcs = [p.wait() for p in procs]
        if any(rcs):
            print(f"ab_trees: a tree's episodes failed (exit codes {rcs})", file=sys.stderr)
            return 1
        got = [json.loads(Path(tmp, f"{i}.json").read_text()) for i in range(len(trees))]
    names = [f"{t.name}@{g['commit']}" for t, g in zip(trees, got, strict=True)]
    parts = [f"# Same episodes in {', '.join(names)}\n",
             f"swarm bench paper's episodes: pacing={a.pacing}, {a.envs} maps {a.first_map}..{a.maps - 1} ({a.size}x{a.size}) "
             f"x seeds 0..{a.seeds - 1}, {a.robots} robots, its tick cap; methods {a.methods}, learned rows with shield {a.shield}.\n",
             f"Command: `{shlex.join(['python', 'bench/ab_trees.py', *sys.argv[1:]])}`\n"]
    for g in got:
        if g["missing"]:
            parts.append(f"Not run (no policy file): {', '.join(g['missing'])}\n")
    for i in range(1, len(trees)):
        md, n = compare(got[0]["records"], got[i]["records"], "A", "B")
        parts.append(f"## A = {names[0]}, B = {names[i]}: {n} episode(s) changed\n\n{md}\n")
    if a.committed:
        with gzip.open(a.committed, "rt") as fh:
            raw = json.load(fh)
        old = raw["episodes"]
        md, n = compare(old, got[0]["records"], "run", "A")
        parts.append(f"## run = {a.committed} (commit {raw['meta']['commit']}), A = {names[0]}: "
                     f"{n} episode(s) differ\n\n{md}\n")
    text = "\n".join(parts)
    print(text)
    if out is not None:
        out.with_name(out.name + ".md").write_text(text)
        out.with_name(out.name + ".json").write_text(json.dumps({"trees": names, "spec": spec,
                                                     "records": [g["records"] for g in got]}))
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "--_worker":
        worker(sys.argv[2], sys.argv[3])
    else:
        from paper import script_main

        script_main(main, "ab_trees")
