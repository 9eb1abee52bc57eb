"""The lockstep / in-process ratio of several trees or settings, side by side in one run.

    python bench/ab_runtime.py --variant base=/tmp/base --variant 'handover=.|ZENOH_RUNTIME=(rx: (handover: app))'
                               [--rounds 5] [--decider greedy-conn] [--seed 0] [--out reports/ab_runtime]

A variant is ``NAME=TREE``, optionally followed by ``|VAR=VALUE`` environment settings: a
checkout of this project (its compiled kernels built) and what to set for it. Every round
runs each variant once, in turn, each in a fresh process with ``PYTHONPATH=TREE``: the
``std`` episode in process (twice; the second is timed) and then lockstep with a world and
5 robots forked from a zygote, as ``swarm launch`` starts them (``bench_runtime.distributed``
of that tree). Alternating the variants round by round spreads the host's drift over all of
them. Each distributed run must give the in-process run's ticks and decisions and no digest
mismatch. The report gives per variant the median of the per-round ratios and the medians
of each figure.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper import OUT_HELP, ArgumentParser, at_least, checkout, git_commit, header_line, out_stem

# run inside the variant's tree (its own bench_runtime and code)
ONE_RUN = r'''
import json, sys, tempfile
from pathlib import Path
tree, spec, seed, robots = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
sys.path.insert(0, tree); sys.path.insert(0, tree + "/bench")
import bench_runtime as br
with tempfile.TemporaryDirectory() as td:
    br.in_process(seed, robots, spec)
    ip = br.in_process(seed, robots, spec)
    d = br.distributed(seed, robots, spec, Path(td), zygote=True)
same = (d["ticks"] == ip["ticks"] and d["decisions"] == ip["decisions"] and d["digest_mismatch"] == 0
        and not any(d["exit_codes"]))  # a run with a failed process is not the same episode run
print(json.dumps({"same": same, "in_process_s": ip["wall_s"], "lockstep_s": d["episode_s"],
                  "world_cpu_s": d["world_cpu_s"], "robots_cpu_s": d["robots_cpu_s"],
                  "robots_decide_s": d["robots_decide_s"], "wait_states_s": d["waited_states_s"],
                  "wait_decisions_s": d["waited_decisions_s"], "exit_codes": d["exit_codes"]}))
'''

FIGURES = ("in_process_s", "lockstep_s", "world_cpu_s", "robots_cpu_s", "robots_decide_s", "wait_states_s",
           "wait_decisions_s")


def parse_variant(text: str) -> tuple[str, Path, dict[str, str]]:
    """``NAME=TREE[|VAR=VALUE...]`` as (name, the tree's absolute path, its environment)."""
    from worldsim.errors import InputError

    name, eq, rest = text.partition("=")
    if not eq or not name or not rest:
        raise InputError(f"--variant {text!r}: write NAME=TREE[|VAR=VALUE...]")
    tree, *envs = rest.split("|")
    path = Path(tree).resolve()
    if not (path / "bench" / "bench_runtime.py").is_file():
        raise InputError(f"--variant {name}: {path} is not a checkout of this project (no bench/bench_runtime.py)")
    env = {}
    for e in envs:
        k, eq, v = e.partition("=")
        if not eq or not k:
            raise InputError(f"--variant {name}: {e!r} is not VAR=VALUE")
        env[k] = v
    return name, path, env


def check_decider(spec: str) -> str:
    """``spec`` resolved here, once, before any run (an unknown name, a missing or broken
    policy file: a one-line InputError), a policy file's path made absolute: each run starts
    in its variant's tree, where a relative path would name another file or none. (``default``
    stays as it is: each tree's own shipped policy.)"""
    from swarm.deciders import is_policy_path, resolve_decider, split_spec

    resolve_decider(spec)
    spec = spec.strip()
    shield, bare = split_spec(spec)
    if not is_policy_path(bare):
        return spec
    return ("shield:" if shield else "") + str(Path(bare).resolve())


def run_once(tree: Path, env: dict[str, str], spec: str, seed: int, robots: int) -> dict:
    """One round of one variant; a run that fails is a :class:`~deploy.launcher.LaunchError`
    naming its exit code and the last lines of its output."""
    from deploy.launcher import LaunchError

    full = dict(os.environ, PYTHONPATH=str(tree), **env)
    out = subprocess.run([sys.executable, "-c", ONE_RUN, str(tree), spec, str(seed), str(robots)], capture_output=True,
                         text=True, env=full, cwd=tree, timeout=600)
    if out.returncode:
        lines = [ln.strip() for ln in (out.stderr + out.stdout).splitlines() if ln.strip()][-3:]
        raise LaunchError(f"a run in {tree} exited with code {out.returncode}: "
                          + (" | ".join(lines) if lines else "(no output)"))
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = ArgumentParser(description=__doc__.split("\n\n")[0])  # the first paragraph: a whole sentence
    ap.add_argument("--variant", action="append", required=True, help="NAME=TREE[|VAR=VALUE...] (two or more)")
    ap.add_argument("--rounds", type=at_least(1), default=5)
    ap.add_argument("--decider", default="greedy-conn")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--robots", type=at_least(2, 64), default=5)
    ap.add_argument("--out", default=checkout("reports/ab_runtime"), help=OUT_HELP)
    a = ap.parse_args()
    from deploy.config import check_seed_arg
    from deploy.launcher import LaunchError
    from worldsim.errors import InputError

    try:
        variants = [parse_variant(v) for v in a.variant]
        if len(variants) < 2:
            raise InputError("--variant given once: give two or more (NAME=TREE each) to compare side by side")
        if len({name for name, _, _ in variants}) != len(variants):
            raise InputError("two variants have the same name: give each its own")
        if a.rounds < 1:
            raise InputError(f"--rounds must be >= 1, got {a.rounds}")
        check_seed_arg(a.seed)
        spec = check_decider(a.decider)
        out = out_stem(a.out, "ab_runtime")
    except InputError as exc:
        print(f"ab_runtime: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    commit = git_commit()
    trees = {name: git_commit(tree) for name, tree, _ in variants}  # what each variant ran, said in the report
    start = time.strftime("%Y-%m-%d %H:%M:%S")
    rows: dict[str, list[dict]] = {name: [] for name, _, _ in variants}
    for r in range(a.rounds):
        for name, tree, env in variants:
            try:
                res = run_once(tree, env, spec, a.seed, a.robots)
            except LaunchError as exc:  # a run that failed: one line and exit code 1, as swarm launch
                print(f"ab_runtime: error: round {r + 1} {name}: {exc}", file=sys.stderr)
                raise SystemExit(1) from None
            rows[name].append(res)
            print(f"round {r + 1}/{a.rounds} {name}: ratio {res['lockstep_s'] / res['in_process_s']:.2f} "
                  f"({res['lockstep_s']:.3f} / {res['in_process_s']:.3f} s)" + ("" if res["same"] else " DIFFERENT EPISODE"),
                  flush=True)
    lines = [f"# Lockstep / in-process, side by side ({start}, {a.rounds} rounds, {a.robots} robots, "
             f"followers: {a.decider}, std seed {a.seed})", "", header_line(commit), "",
             "| variant | tree (its commit) | environment | ratio | " + " | ".join(f.replace("_", " ") for f in FIGURES) + " | same episode |",
             "|---|---|---|---:|" + "---:|" * len(FIGURES) + "---|"]
    summary = {}
    for name, tree, env in variants:
        rs = rows[name]
        ratio = statistics.median(x["lockstep_s"] / x["in_process_s"] for x in rs)
        med = {f: statistics.median(x[f] for x in rs) for f in FIGURES}
        same = all(x["same"] for x in rs)
        summary[name] = {"ratio": ratio, **med, "same": same, "tree": str(tree), "commit": trees[name], "env": env,
                         "runs": rs}
        envs = ", ".join(f"`{k}={v}`" for k, v in env.items()) or "-"
        lines.append(f"| {name} | `{tree}` ({trees[name]}) | {envs} | {ratio:.2f} | " + " | ".join(f"{med[f]:.3f}" for f in FIGURES)
                     + f" | {'yes' if same else 'NO'} |")
    lines += ["", "Ratio: the median of the per-round ratios. Seconds: medians. CPU: the world's during the episode, "
              "the robots' from ready to the end (all threads); waits: the world's, for the robots' radio states "
              "and for their decisions. *Same episode*: every distributed run had the in-process run's ticks and "
              "decisions and no digest mismatch."]
    out.with_name(out.name + ".md").write_text("\n".join(lines) + "\n")
    out.with_name(out.name + ".json").write_text(json.dumps(summary, indent=1) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paper import script_main

    script_main(main, "ab_runtime")
