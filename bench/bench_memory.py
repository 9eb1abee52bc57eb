"""Memory benchmark: what each part costs a process, measured side by side in one run.

    python bench/bench_memory.py [--seeds 3] [--out reports/bench_memory]

1. Real robot processes (a lockstep `std` run, 5 robots, the default ONNX followers) without
   recording, writing a tape (what `swarm launch` does without a live viewer) and writing
   Rerun themselves (`--save`, what a node does with a live viewer): peak RSS (VmHWM) of the
   leader and of the followers.
2. One process each: the interpreter with numpy; that plus `import rerun`; plus
   `import numba`; and an in-process `std` episode (greedy-conn) on the C kernels and on the
   numba kernels (their compile cache warm). Peak RSS at exit.

Medians over seeds (part 1) and repeats (part 2), written to ``<out>.json`` and ``<out>.md``
and to BENCHMARKS.md's generated section.

    python bench/bench_memory.py --slow-recorder [--ticks 1000 2000] [--out reports/bench_memory_slow_recorder]

3. (instead of 1 and 2) A world recorder that falls behind: a 300x300 `random` map, 5 robots
   (greedy-conn, in process), each tick handed to the world's tape behind a slow disk (every
   record takes ``--delay-ms``) through :class:`deploy.background.BackgroundRecorder`,
   bounded by items alone (4096, as before the byte bound) and by its default byte bound.
   Peak RSS of each process, the most the queue held, and how long the episode waited.
   Written to ``<out>.json`` and ``<out>.md`` only.
"""

from __future__ import annotations

import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_runtime as rt
from paper import (
    OUT_HELP,
    ArgumentParser,
    at_least,
    benchmarks_file,
    checkout,
    commit_after,
    git_commit,
    host,
    out_stem,
    rewrite_section,
    shown,
)

from swarm.deciders import default_decider_spec

REPO = Path(__file__).resolve().parents[1]
PEAK = "import re; print('PEAK', re.search(r'VmHWM:\\s+(\\d+)', open('/proc/self/status').read()).group(1))"
EPISODE = ("from worldsim.maps import make_map; from worldsim.config import EpisodeConfig; "
           "from worldsim.runner import run_episode; from swarm.deciders import resolve_decider; "
           "run_episode(make_map('std', seed=0), EpisodeConfig(n_robots=5), resolve_decider('greedy-conn'), seed=0)")
SNIPPETS = {
    "python + numpy": ("import numpy", {}),
    "+ import rerun": ("import numpy, rerun", {}),
    "+ import numba": ("import numpy, numba", {}),
    "std episode, C kernels": (EPISODE, {"SWARM_KERNELS": "c"}),
    "std episode, numba kernels": (EPISODE, {"SWARM_KERNELS": "numba"}),
}


def peak_mb(code: str, env: dict[str, str]) -> float:
    """Peak RSS in MB of a fresh interpreter that runs ``code``."""
    e = {**os.environ, "OMP_NUM_THREADS": "1", **env}
    out = subprocess.run([sys.executable, "-c", f"{code}\n{PEAK}"], capture_output=True, text=True, env=e, cwd=REPO,
                         timeout=300, check=True).stdout
    return int(out.rsplit("PEAK", 1)[1]) / 1024


SLOW = """
import json, time
from deploy.background import BackgroundRecorder
from deploy.tape import WorldTape
from worldsim import engine
from worldsim.config import EpisodeConfig
from worldsim.maps import make_map
from worldsim.runner import run_episode
from swarm.deciders import resolve_decider

ticks, delay, bound, tape = {ticks}, {delay_ms} / 1000, {bound!r}, {tape!r}

class SlowDisk(WorldTape):  # every record of the tape takes `delay` to write
    def tick(self, *a):
        time.sleep(delay)
        super().tick(*a)

grid = make_map("random", seed=0, size=300)
cfg = EpisodeConfig(n_robots=5, max_ticks=ticks)
world = engine.make_world(grid, cfg)
rec = BackgroundRecorder(SlowDisk(tape, "bench"), **({{}} if bound == "default" else {{"max_bytes": None}}))
t0 = time.perf_counter()
res = run_episode(grid, cfg, resolve_decider("greedy-conn"), seed=0, on_tick=lambda st: rec.tick(st, world))
episode_s = time.perf_counter() - t0
rec.close()
print("RESULT", json.dumps({{"ticks": res.metrics.ticks, "episode_s": episode_s, "total_s": time.perf_counter() - t0,
                            "queue_peak_mb": getattr(rec, "peak_bytes", 0) / 2**20, "waits": getattr(rec, "waits", None),
                            "waited_s": getattr(rec, "waited_s", None)}}))
"""


def slow_recorder(a, out: Path) -> None:
    """Part 3 (see the module doc): each length with both bounds, in fresh processes."""
    commit = git_commit()
    rows = []
    with tempfile.TemporaryDirectory() as td:
        for ticks in a.ticks:
            for bound in ("items", "default"):
                code = SLOW.format(ticks=ticks, delay_ms=a.delay_ms, bound=bound, tape=str(Path(td) / f"{bound}.tape"))
                e = {**os.environ, "OMP_NUM_THREADS": "1", "SWARM_KERNELS": "c"}
                r = subprocess.run([sys.executable, "-c", f"{code}\n{PEAK}"], capture_output=True, text=True, env=e,
                                   cwd=REPO, timeout=600, check=True).stdout
                row = {"ticks_asked": ticks, "bound": bound, **json.loads(r.split("RESULT", 1)[1].split("\n", 1)[0]),
                       "peak_mb": int(r.rsplit("PEAK", 1)[1]) / 1024}
                rows.append(row)
                print(row, flush=True)
    res = {"date": time.strftime("%Y-%m-%d %H:%M:%S"), "commit": commit_after(commit), "machine": host(),
           "delay_ms": a.delay_ms, "rows": rows}
    out.with_name(out.name + ".json").write_text(json.dumps(res, indent=2) + "\n")
    md = [f"# A world recorder behind a slow disk ({res['date']})", "", f"> commit {res['commit']} · {res['machine']}", "",
          f"300x300 `random` map, 5 robots (greedy-conn, in process); each tick's tape record takes {a.delay_ms:g} ms to "
          "write, so the queue of the world's BackgroundRecorder grows while the episode runs.", "",
          "| ticks | queue bound | peak RSS MB | queue peak MB | episode s | waits (s) | episode + drain s |",
          "|---:|---|---:|---:|---:|---:|---:|"]
    md += [f"| {r['ticks']} | {'4096 items (before)' if r['bound'] == 'items' else '4096 items, 32 MB (default)'} | "
           f"{r['peak_mb']:.0f} | {r['queue_peak_mb']:.0f} | {r['episode_s']:.1f} | "
           f"{r['waits'] or 0} ({r['waited_s'] or 0:.1f}) | {r['total_s']:.1f} |" for r in rows]
    md += ["", "Peak RSS = VmHWM of each process at its exit; queue peak = the bytes of array data the queued ticks "
           "held at most (each pins its engine state: every robot's belief, the team map, the coverage series)."]
    out.with_name(out.name + ".md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


def main() -> None:
    ap = ArgumentParser(description=__doc__.split("\n\n")[0])  # the first paragraph: a whole sentence
    ap.add_argument("--seeds", type=at_least(1), default=3)
    ap.add_argument("--out", default=None, help=OUT_HELP + " (default reports/bench_memory, "
                    "reports/bench_memory_slow_recorder with --slow-recorder)")
    ap.add_argument("--benchmarks", default=checkout("BENCHMARKS.md"), help="file whose generated section is rewritten")
    ap.add_argument("--slow-recorder", action="store_true", help="part 3 alone: a world recorder behind a slow disk")
    ap.add_argument("--ticks", type=at_least(1), nargs="+", default=[1000, 2000], help="episode lengths for part 3")
    ap.add_argument("--delay-ms", type=float, default=10.0, help="part 3: ms each tape record takes to write")
    a = ap.parse_args()
    if a.slow_recorder:
        return slow_recorder(a, out_stem(a.out or checkout("reports/bench_memory_slow_recorder"),
                                         "bench_memory_slow_recorder"))
    out = out_stem(a.out or checkout("reports/bench_memory"), "bench_memory")
    benchmarks_file(a.benchmarks, report=out.with_name(out.name + ".md"))  # said now, not after the measuring
    commit = git_commit()
    spec = default_decider_spec()
    peak_mb(EPISODE, {"SWARM_KERNELS": "numba"})  # fill numba's compile cache: the warm case is measured
    runs: dict[str, list[dict]] = {"no recording": [], "tape": [], "Rerun (--save)": []}
    procs: dict[str, list[float]] = {k: [] for k in SNIPPETS}
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for seed in range(a.seeds):
            order = list(runs) if seed % 2 == 0 else list(reversed(runs))  # alternate: no arm always runs first
            for arm in order:
                rec = {"no recording": False, "tape": "tape", "Rerun (--save)": "rrd"}[arm]
                where = tmp / f"{rec or 'off'}-{seed}"
                where.mkdir()
                d = rt.distributed(seed, 5, spec, where, record=rec)
                assert d["exit_codes"] == [0] * 6, (arm, d["exit_codes"])
                runs[arm].append({"seed": seed, "leader_mb": d["rss_mb"][0], "followers_mb": max(d["rss_mb"][1:]),
                                  "episode_s": d["episode_s"]})
                print(arm, runs[arm][-1], flush=True)
            for name, (code, env) in SNIPPETS.items():
                procs[name].append(peak_mb(code, env))
    med = {arm: {k: statistics.median(r[k] for r in rs) for k in ("leader_mb", "followers_mb", "episode_s")}
           for arm, rs in runs.items()}
    pmed = {k: statistics.median(v) for k, v in procs.items()}
    res = {"date": time.strftime("%Y-%m-%d %H:%M:%S"), "commit": commit_after(commit), "machine": host(),
           "followers": spec, "seeds": a.seeds, "robots": runs, "robots_median": med, "processes": procs,
           "processes_median": pmed}
    out.with_name(out.name + ".json").write_text(json.dumps(res, indent=2) + "\n")
    base = pmed["python + numpy"]
    md = [f"# Memory benchmark ({res['date']}, {a.seeds} seeds)", "", f"> commit {res['commit']} · {res['machine']}", "",
          f"Robot processes, lockstep `std` run, 5 robots, followers `{Path(spec).name}` (medians, peak RSS MB):", "",
          "| recording | leader | followers (max) | episode s |", "|---|---:|---:|---:|"]
    md += [f"| {arm} | {m['leader_mb']:.0f} | {m['followers_mb']:.0f} | {m['episode_s']:.2f} |" for arm, m in med.items()]
    md += ["", "One process each (medians, peak RSS MB; the difference from the first row):", "",
           "| process | peak MB | more than python + numpy |", "|---|---:|---:|"]
    md += [f"| {k} | {v:.0f} | {v - base:+.0f} |" for k, v in pmed.items()]
    md += ["", "Target: a robot process with an ONNX policy <= 150 MB: "
           f"{'met' if med['no recording']['followers_mb'] <= 150 else 'NOT MET'} without recording "
           f"({med['no recording']['followers_mb']:.0f} MB), "
           f"{'met' if med['tape']['followers_mb'] <= 150 else 'NOT MET'} with a tape ({med['tape']['followers_mb']:.0f} MB), "
           f"{'met' if med['Rerun (--save)']['followers_mb'] <= 150 else 'NOT MET'} writing Rerun itself "
           f"({med['Rerun (--save)']['followers_mb']:.0f} MB).",
           "Peak RSS = VmHWM (polled every 50 ms for the robots; read at exit for the single processes). The numba",
           "episode runs with numba's compile cache filled first, as every run after the first does."]
    out.with_name(out.name + ".md").write_text("\n".join(md) + "\n")
    cmd = shlex.join(["python", "bench/bench_memory.py", *sys.argv[1:]])
    rewrite_section(Path(a.benchmarks), "\n".join([f"## Memory (`{cmd.strip()}`)", "",
                    f"> {res['date']} · commit {res['commit']} · {res['machine']} · file `{shown(out.with_name(out.name + '.md'))}`",
                    "", *md[4:]]), name="bench_memory")
    print("\n".join(md))


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paper import script_main

    script_main(main, "bench_memory")
