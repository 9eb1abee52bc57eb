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


def main() -> None:
    ap = ArgumentParser(description=__doc__.split("\n\n")[0])  # the first paragraph: a whole sentence
    ap.add_argument("--seeds", type=at_least(1), default=3)
    ap.add_argument("--out", default=checkout("reports/bench_memory"), help=OUT_HELP)
    ap.add_argument("--benchmarks", default=checkout("BENCHMARKS.md"), help="file whose generated section is rewritten")
    a = ap.parse_args()
    out = out_stem(a.out, "bench_memory")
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
