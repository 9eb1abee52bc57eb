"""Rerun recording overhead on the in-process ``std`` episode (greedy-conn baseline).

    python bench/bench_recording.py [--repeats 3] [--out reports/bench_recording]

Runs the same episode with recording off and on (a world recorder and one robot recorder
per robot, each writing its own .rrd as the processes of a distributed run do; maps every
``every`` ticks), interleaved, and reports the median wall time of each, the ratio, the
file sizes and the merge time. Written to ``<out>.json`` and ``<out>.md``.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

from deploy.recording import (
    RecordingOptions,
    RobotRecorder,
    WorldRecorder,
    merge_recordings,
    verify_recording,
)
from worldsim import engine
from worldsim.baselines import make_decider
from worldsim.comm import adjacency, hops
from worldsim.config import EpisodeConfig
from worldsim.maps import make_map
from worldsim.runner import run_episode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper import OUT_HELP, ArgumentParser, at_least, checkout, git_commit, header_line, out_stem


def episode(record_dir: Path | None, every: int) -> dict:
    grid = make_map("std", seed=0)
    cfg = EpisodeConfig()
    n = cfg.n_robots
    hooks: dict = {}
    recs: list = []
    t0 = time.perf_counter()
    if record_dir is not None:
        world = engine.make_world(grid, cfg)
        wrec = WorldRecorder(RecordingOptions(run="bench", save=record_dir / "world.rrd", every=every))
        robots = [RobotRecorder(RecordingOptions(run="bench", save=record_dir / f"robot{i}.rrd", every=every), i)
                  for i in range(n)]
        recs = [wrec, *robots]

        def on_tick(st):
            wrec.tick(st, world, hops(adjacency(st.pos, cfg.comm, world.occupied, st.alive)))
            for i in range(n):
                robots[i].observe(st.tick, st.beliefs[i], st.paths[i][st.path_idx[i]:], tuple(st.pos[i]))

        def on_decision(st, d):
            robots[d.robot].decision(st.tick, d, None)

        hooks = {"on_tick": on_tick, "on_decision": on_decision}
    res = run_episode(grid, cfg, make_decider("greedy-conn"), seed=0, **hooks)
    for r in recs:
        r.close()
    wall = time.perf_counter() - t0
    out = {"wall_s": wall, "ticks": res.metrics.ticks, "decisions": res.metrics.decisions}
    if record_dir is not None:
        parts = sorted(record_dir.glob("*.rrd"))
        out["files_bytes"] = sum(p.stat().st_size for p in parts)
        t = time.perf_counter()
        merged = merge_recordings(parts, record_dir / "merged" / "run.rrd")
        out["merge_s"] = time.perf_counter() - t
        out["merged_bytes"] = merged.stat().st_size
        out["verified"] = verify_recording(merged)
    return out


def hook_costs(every: int, record_dir: Path) -> dict:
    """Microseconds per call of each hook, replaying one episode's states and decisions:
    what the world process pays per tick and a robot process per tick and per decision."""
    grid = make_map("std", seed=0)
    cfg = EpisodeConfig()
    world = engine.make_world(grid, cfg)
    states, decisions = [], []
    run_episode(grid, cfg, make_decider("greedy-conn"), seed=0, on_tick=states.append,
                on_decision=lambda st, d: decisions.append((st.tick, d)))
    hm = [hops(adjacency(s.pos, cfg.comm, world.occupied, s.alive)) for s in states]
    w = WorldRecorder(RecordingOptions(run="hooks", save=record_dir / "w.rrd", every=every))
    r = RobotRecorder(RecordingOptions(run="hooks", save=record_dir / "r.rrd", every=every), 1)
    t = time.perf_counter()
    for s, h in zip(states, hm, strict=True):
        w.tick(s, world, h)
    tick_us = (time.perf_counter() - t) / len(states) * 1e6
    t = time.perf_counter()
    for s in states:
        r.observe(s.tick, s.beliefs[1], s.paths[1][s.path_idx[1]:], tuple(s.pos[1]))
    observe_us = (time.perf_counter() - t) / len(states) * 1e6
    t = time.perf_counter()
    for tick, d in decisions:
        r.decision(tick, d, None)
    decision_us = (time.perf_counter() - t) / len(decisions) * 1e6
    t = time.perf_counter()
    w.close()
    r.close()
    close_ms = (time.perf_counter() - t) / 2 * 1e3
    return {"world_tick_us": tick_us, "robot_observe_us": observe_us, "robot_decision_us": decision_us,
            "close_ms": close_ms}


def main() -> None:
    ap = ArgumentParser(description=__doc__.split("\n\n")[0])  # the first paragraph: a whole sentence
    ap.add_argument("--repeats", type=at_least(1), default=3)
    ap.add_argument("--every", type=int, default=5, help="log maps every k ticks (default 5)")
    ap.add_argument("--out", default=checkout("reports/bench_recording"), help=OUT_HELP)
    args = ap.parse_args()
    out = out_stem(args.out, "bench_recording")
    commit = git_commit()
    episode(None, args.every)  # warm up the compiled kernels
    runs: dict[str, list[dict]] = {"off": [], "on": []}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.repeats):
            runs["off"].append(episode(None, args.every))
            d = Path(tmp) / f"on{k}"
            d.mkdir()
            runs["on"].append(episode(d, args.every))
        hooks = hook_costs(args.every, Path(tmp))
    played = {(r["ticks"], r["decisions"]) for rs in runs.values() for r in rs}
    if len(played) != 1:  # recording must not change the episode; its times would compare two episodes
        print(f"bench_recording: error: the runs played different episodes (ticks, decisions): {sorted(played)}",
              file=sys.stderr)
        sys.exit(1)
    med = {m: statistics.median(r["wall_s"] for r in rs) for m, rs in runs.items()}
    on = runs["on"]
    result = {
        "episode": {"map": "std", "seed": 0, "decider": "greedy-conn", "n_robots": EpisodeConfig().n_robots,
                    "ticks": on[0]["ticks"], "decisions": on[0]["decisions"]},
        "every": args.every,
        "repeats": args.repeats,
        "off_s": med["off"],
        "on_s": med["on"],
        "ratio": med["on"] / med["off"],
        "per_tick_overhead_ms": (med["on"] - med["off"]) / on[0]["ticks"] * 1e3,
        "files_bytes": statistics.median(r["files_bytes"] for r in on),
        "merged_bytes": statistics.median(r["merged_bytes"] for r in on),
        "merge_s": statistics.median(r["merge_s"] for r in on),
        "all_verified": all(r["verified"] for r in on),
        "hooks": hooks,
        "raw": runs,
        "machine": {"python": platform.python_version(), "cpu": platform.processor() or platform.machine(),
                    "cores": os.cpu_count(), "loadavg_1m": os.getloadavg()[0]},
    }
    out.with_name(out.name + ".json").write_text(json.dumps(result, indent=2) + "\n")
    md = [
        f"# Rerun recording overhead (in-process `std` episode, greedy-conn; {time.strftime('%Y-%m-%d %H:%M:%S')})",
        "",
        header_line(commit),
        "",
        f"{result['episode']['n_robots']} robots, {result['episode']['ticks']} ticks, "
        f"{result['episode']['decisions']} decisions; recording on = 1 world recorder + "
        f"{result['episode']['n_robots']} robot recorders, each its own .rrd (FileSink), "
        f"maps every {args.every} ticks. Median of {args.repeats}, interleaved; every run played the same episode.",
        "",
        "| recording | wall (s) |",
        "|---|---|",
        f"| off | {med['off']:.3f} |",
        f"| on | {med['on']:.3f} |",
        f"| **ratio on/off** | **{result['ratio']:.2f}** |",
        "",
        f"Overhead per tick: {result['per_tick_overhead_ms']:.2f} ms. Files: "
        f"{result['files_bytes'] / 1e6:.1f} MB in {result['episode']['n_robots'] + 1} parts, merged "
        f"{result['merged_bytes'] / 1e6:.1f} MB in {result['merge_s']:.2f} s; merged file verifies: "
        f"{result['all_verified']}.",
        "",
        "Per hook (one episode's states replayed; what each process pays):",
        "",
        "| hook | cost |",
        "|---|---|",
        f"| world `tick()` | {hooks['world_tick_us']:.0f} µs per tick |",
        f"| robot `observe()` | {hooks['robot_observe_us']:.0f} µs per tick |",
        f"| robot `decision()` | {hooks['robot_decision_us']:.0f} µs per decision |",
        f"| `close()` | {hooks['close_ms']:.1f} ms |",
        "",
        f"Machine: {result['machine']['cores']} cores, 1-min load {result['machine']['loadavg_1m']:.1f} at the end "
        "(a shared machine: the off time, and so the ratio, moves with the load; the per-hook "
        "costs are steadier).",
        "",
    ]
    out.with_name(out.name + ".md").write_text("\n".join(md))
    print("\n".join(md))


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paper import script_main

    script_main(main, "bench_recording")
