"""Frontier goals at the centroid or in view: the same in-process episodes under both rules
of ``GoalConfig.frontier_goal``, side by side.

    python bench/bench_frontier_goals.py [--maps 50] [--deciders greedy-conn,nearest] [--workers 2]
                                          [--out reports/bench_frontier_goals]

The centroid rule (the default, which every table and checkpoint here used) puts a cluster's
goal at the reachable cell nearest its centroid. For a ring of frontier around a disk the
lidar has seen, that is the disk's centre, farther than the lidar reaches from every
frontier cell: a robot sent there sees nothing new, and a team can go back and forth
between two such goals for ever. ``in_view`` moves such a goal to the ring.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper import git_commit, header_line

RULES = ("centroid", "in_view")


def one(job: tuple[str, str, int]) -> dict:
    """One test-map episode (map ``k``, seed ``k * 1000``, as `swarm eval` runs them) under ``rule``."""
    from swarm.deciders import resolve_decider
    from worldsim import maps
    from worldsim.config import EpisodeConfig, GoalConfig
    from worldsim.runner import run_episode

    spec, rule, k = job
    grid = maps.set_map("test", k, 100)
    cfg = EpisodeConfig(goals=GoalConfig(frontier_goal=rule))
    t0 = time.perf_counter()
    r = run_episode(grid, cfg, resolve_decider(spec), seed=k * 1000)
    m = r.metrics
    return {"decider": spec, "rule": rule, "map": k, "ticks": m.ticks, "done_reason": m.done_reason,
            "comm_ratio": m.comm_ratio, "coverage": m.coverage, "max_distance": m.max_distance,
            "wall_s": time.perf_counter() - t0}


def render(rows: list[dict], header: str, n_maps: int) -> list[str]:
    md = [f"# Frontier goals: centroid or in view ({time.strftime('%Y-%m-%d %H:%M:%S')})", "", header, "",
          f"In-process episodes, 5 robots on the first {n_maps} `test` maps (seed 1000 x map, as `swarm eval` runs "
          "them), the default `EpisodeConfig()` but for `goals.frontier_goal`.", "",
          "| decider | rule | makespan ticks (mean) | median | hit tick cap | comm ratio % (mean) | coverage % (mean) "
          "| episodes that differ from centroid |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    by = {(r["decider"], r["rule"], r["map"]): r for r in rows}
    for spec in dict.fromkeys(r["decider"] for r in rows):
        for rule in RULES:
            mine = [r for r in rows if r["decider"] == spec and r["rule"] == rule]
            if not mine:
                continue
            ticks = [r["ticks"] for r in mine]
            differ = sum(1 for r in mine if (base := by.get((spec, "centroid", r["map"]))) is not None
                         and (base["ticks"], base["done_reason"], base["comm_ratio"]) != (r["ticks"], r["done_reason"],
                                                                                          r["comm_ratio"]))
            md.append(f"| `{spec}` | `{rule}` | {statistics.mean(ticks):.1f} | {statistics.median(ticks):.0f} | "
                      f"{sum(r['done_reason'] == 'tick cap' for r in mine)}/{len(mine)} | "
                      f"{100 * statistics.mean(r['comm_ratio'] for r in mine):.2f} | "
                      f"{100 * statistics.mean(r['coverage'] for r in mine):.1f} | "
                      f"{'-' if rule == 'centroid' else f'{differ}/{len(mine)}'} |")
    md += ["", "Makespan: ticks until 99 % explored, or the cap (3000). The learned policies were trained on "
           "centroid candidates; `--deciders` can add one (`shield:policy/checkpoints/default.onnx`) to see how it "
           "fares on the other rule as it is."]
    return md


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", type=int, default=50)
    ap.add_argument("--deciders", default="greedy-conn,nearest")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default="reports/bench_frontier_goals")
    a = ap.parse_args()
    from swarm.deciders import resolve_decider

    specs = [s for s in a.deciders.split(",") if s]
    for s in specs:
        resolve_decider(s)  # a bad spec fails here, before any episode
    commit = git_commit()
    jobs = [(s, rule, k) for s in specs for rule in RULES for k in range(a.maps)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=a.workers) as pool:
        rows = list(pool.map(one, jobs))
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps({"date": time.strftime("%Y-%m-%d %H:%M:%S"), "args": vars(a),
                                                   "wall_s": time.perf_counter() - t0, "rows": rows}, indent=1) + "\n")
    md = render(rows, header_line(commit), a.maps)
    out.with_suffix(".md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
