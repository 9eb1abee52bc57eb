"""World-simulator benchmark: microseconds per scan, frontier extraction and distance field,
the ``std`` episode's wall time and ticks/s for the connectivity-filtered greedy baseline,
and how an episode's time grows with the team (``--teams``).

    python bench/bench_sim.py [--episodes 5] [--teams 5,8,16,32,64] [--out reports/bench_sim]

Medians over repeats, written to ``<out>.json`` and ``<out>.md``. Run on one core:
``taskset -c 0 python bench/bench_sim.py``.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from worldsim.baselines import make_decider
from worldsim.config import EpisodeConfig
from worldsim.errors import InputError
from worldsim.goals import frontiers
from worldsim.grid import FREE, distance_field
from worldsim.maps import make_map
from worldsim.runner import run_episode
from worldsim.sensing import ray_table, scan_into

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper import OUT_HELP, ArgumentParser, at_least, checkout, git_commit, header_line, out_stem


def _time_us(fn, repeat: int) -> float:
    fn()
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1e6)
    return statistics.median(ts)


def micro(repeat: int) -> dict:
    grid = make_map("std", seed=0)
    cfg = EpisodeConfig()
    table = ray_table(cfg.sensor)
    n = cfg.n_robots
    starts = grid.start_cells(n)
    # a mid-episode belief: run an episode partway and take robot 1's belief
    res = run_episode(grid, EpisodeConfig(max_ticks=150), make_decider("greedy-conn"), seed=0)
    belief = res.state.beliefs[1].copy()
    pos = res.state.pos[1]
    passable = belief == FREE
    dist = distance_field(passable, pos[None])
    out = {}
    beliefs = np.zeros((n, *grid.shape), np.uint8)
    team = np.zeros(grid.shape, np.uint8)

    def one_scan():
        beliefs[0] = 0
        scan_into(grid.occupied, beliefs, team, starts, table, np.array([0]))

    out["scan_us"] = _time_us(one_scan, repeat)
    out["frontiers_us"] = _time_us(lambda: frontiers(belief, dist, cfg.goals), repeat)
    out["distance_field_us"] = _time_us(lambda: distance_field(passable, pos[None]), repeat)
    big = make_map("floorplan")
    bp = big.reachable()
    out["distance_field_floorplan_us"] = _time_us(lambda: distance_field(bp, np.array([big.start])), repeat)
    out["floorplan_shape"] = list(big.shape)
    return out


def episodes(k: int) -> dict:
    cfg = EpisodeConfig()
    walls, tps, ticks = [], [], []
    grid0 = make_map("std", seed=0)
    run_episode(grid0, cfg, make_decider("greedy-conn"), seed=0)  # warm up the compiled kernels
    for seed in range(k):
        grid = make_map("std", seed=seed)
        t = time.perf_counter()
        r = run_episode(grid, cfg, make_decider("greedy-conn"), seed=seed)
        w = time.perf_counter() - t
        walls.append(w)
        ticks.append(r.metrics.ticks)
        tps.append(r.metrics.ticks / w)
    return {
        "episodes": k,
        "wall_s_median": statistics.median(walls),
        "wall_s_max": max(walls),
        "ticks_per_s_median": statistics.median(tps),
        "ticks_median": statistics.median(ticks),
    }


def teams(sizes: list[int], ticks: int, seeds: int) -> list[dict]:
    """The ``std`` map's first ``ticks`` ticks (or fewer, where it is explored sooner) for each
    team size, greedy-conn followers: seconds per tick and per decision, medians over seeds."""
    out = []
    for n in sizes:
        cfg = EpisodeConfig(n_robots=n, max_ticks=ticks)
        per_tick, per_decision, ran = [], [], []
        for seed in range(seeds):
            r = run_episode(make_map("std", seed=seed), cfg, make_decider("greedy-conn"), seed=seed)
            per_tick.append(r.metrics.wall_s / max(r.metrics.ticks, 1))
            per_decision.append(r.metrics.wall_s / max(r.metrics.decisions, 1))
            ran.append(r.metrics.ticks)
        out.append({"robots": n, "ticks": ran, "ms_per_tick": 1e3 * statistics.median(per_tick),
                    "ms_per_decision": 1e3 * statistics.median(per_decision)})
    return out


def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        sizes = []
    if not sizes or min(sizes) < 1:
        raise ValueError(f"--teams takes team sizes separated by commas, such as 5,8,16; got {text!r}")
    return sizes


def main() -> None:
    ap = ArgumentParser(description=__doc__.split("\n\n")[0])  # the first paragraph: a whole sentence
    ap.add_argument("--episodes", type=at_least(1), default=5)
    ap.add_argument("--repeat", type=at_least(1), default=300)
    ap.add_argument("--teams", default="5,8,16,32,64", help="team sizes for the scaling table ('' for none)")
    ap.add_argument("--team-ticks", type=at_least(1), default=150, help="ticks an episode of the scaling table runs")
    ap.add_argument("--team-seeds", type=at_least(1), default=2)
    ap.add_argument("--out", default=checkout("reports/bench_sim"), help=OUT_HELP)
    a = ap.parse_args()
    try:
        sizes = _sizes(a.teams) if a.teams.strip() else []
        for n in sizes:  # what an episode would refuse, refused before anything is measured
            EpisodeConfig(n_robots=n, max_ticks=a.team_ticks).validate()
    except (ValueError, InputError) as exc:
        ap.error(f"--teams/--team-ticks: {exc}" if isinstance(exc, InputError) else str(exc))
    out = out_stem(a.out, "bench_sim")
    commit = git_commit()
    res = {
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": f"{platform.machine()} {platform.processor() or ''} cores={os.cpu_count()}",
        "affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "micro": micro(a.repeat),
        "std_episode_greedy_conn": episodes(a.episodes),
        "teams": teams(sizes, a.team_ticks, a.team_seeds),
    }
    out.with_name(out.name + ".json").write_text(json.dumps(res, indent=2) + "\n")
    m, e = res["micro"], res["std_episode_greedy_conn"]
    md = [
        f"# World-simulator benchmark ({res['date']}, {res['machine']}, cpus {res['affinity']})",
        "",
        header_line(commit),
        "",
        "| measure | median |",
        "|---|---:|",
        f"| one lidar scan (360 rays, range 10) | {m['scan_us']:.1f} us |",
        f"| frontier extraction (100x100 belief) | {m['frontiers_us']:.1f} us |",
        f"| distance field (100x100 belief) | {m['distance_field_us']:.1f} us |",
        f"| distance field (floor plan {m['floorplan_shape'][0]}x{m['floorplan_shape'][1]}) | {m['distance_field_floorplan_us']:.1f} us |",
        f"| `std` episode, greedy-conn, wall time ({e['episodes']} seeds) | {e['wall_s_median']:.3f} s (max {e['wall_s_max']:.3f}) |",
        f"| `std` episode ticks/s | {e['ticks_per_s_median']:.0f} |",
        f"| `std` episode ticks | {e['ticks_median']:.0f} |",
        "",
        "Target: a `std` episode in <= 2 s on one core: "
        + (f"{'met' if e['wall_s_max'] <= 2.0 else 'NOT MET'} (the slowest of {e['episodes']} seeds took "
           f"{e['wall_s_max']:.3f} s)." if res["affinity"] is not None and len(res["affinity"]) == 1 else
           "not judged: this run was not pinned to one core (run it with `taskset -c 0`)."),
    ]
    if res["teams"]:
        md += ["", f"Team size: the `std` map's first {a.team_ticks} ticks with greedy-conn followers (medians of "
               f"{a.team_seeds} seeds; a run ends sooner where the map is explored). *Per tick* and *per decision*: the "
               "episode's whole wall time over its ticks or over its decisions (not the cost of one decision alone).", "",
               "| robots | ticks run | episode ms per tick | episode ms per decision |", "|---:|---|---:|---:|"]
        md += [f"| {t['robots']} | {', '.join(map(str, t['ticks']))} | {t['ms_per_tick']:.1f} | {t['ms_per_decision']:.2f} |"
               for t in res["teams"]]
    out.with_name(out.name + ".md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paper import script_main

    script_main(main, "bench_sim")
