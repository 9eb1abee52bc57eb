"""How good is the MCTS teacher? The search itself as the followers' decider, on `val` maps.

MCTS training distils the search (by default the prior reweighted by its child values) into the network, so the trained policy can
at best approach what the search achieves when it decides. This runs, side by side on the
same `val` maps and seeds (never the `test` maps of the paper tables), with 5 robots and
the default episode settings:

* ``search (rollout R, M sims)``: every follower decision with two or more admissible
  candidates is taken by :func:`policy.mcts.search` (the training configuration of the
  checkpoint, with ``rollout_limit`` R and ``mcts_iteration_num`` M), the network inside as
  prior and rollout policy;
* ``policy``: the checkpoint's network alone (greedy, unshielded, as the search uses it);
* ``greedy-conn``: the connectivity-filtered greedy baseline.

    python bench/mcts_teacher.py [--checkpoint policy/checkpoints/default.pt] [--maps 6]
        [--configs 30x30 90x30 30x100] [--workers 2] [--out reports/mcts_teacher]

Writes ``<out>.json`` and ``<out>.md``. Unshielded, like the training episodes.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import statistics
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from policy.mcts import EpisodeJob, MCTSConfig, Runner, _state_arrays, search_episode  # noqa: E402
from worldsim.config import EpisodeConfig  # noqa: E402
from worldsim.errors import InputError  # noqa: E402

SEED_BASE = 31_000


def _seed(k: int) -> int:
    return SEED_BASE + k


def run_job(job: tuple) -> dict:
    """One episode: ("search", EpisodeJob) or (method, decider spec, val map index, robots, seed)."""
    kind = job[0]
    t = time.perf_counter()
    if kind == "search":
        ej: EpisodeJob = job[1]
        o = search_episode(ej, follow_search=True)
        return {"method": f"search (rollout {ej.cfg.rollout_limit}, {ej.cfg.mcts_iteration_num} sims)", "map": ej.map_index, "makespan": o.ticks,
                "comm_ratio": o.comm_ratio, "return": o.ret, "searches": o.searches,
                "s_per_search": o.search_s / max(1, o.searches), "wall_s": time.perf_counter() - t}
    method, spec, k, n, seed = job
    from policy.imitation import evaluate_decider
    from swarm.deciders import resolve_decider
    from worldsim.maps import set_map

    r = evaluate_decider(resolve_decider(spec), [set_map("val", k, 100)], EpisodeConfig(n_robots=n), [seed])
    return {"method": method, "map": k, "makespan": r["makespan"],
            "comm_ratio": r["comm_ratio"], "return": r["return"], "wall_s": time.perf_counter() - t}


def main() -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paper import (
        OUT_HELP,
        ArgumentParser,
        at_least,
        benchmarks_file,
        checkout,
        out_stem,
        publish,
        shown,
    )

    ap = ArgumentParser(description=__doc__.split("\n\n")[0])  # the first paragraph: a whole sentence
    ap.add_argument("--checkpoint", default=checkout("policy/checkpoints/default.pt"))
    ap.add_argument("--state", default=None, help="MCTS state.json with the search configuration "
                    "(default: <checkpoint stem>_mcts_state.json next to it)")
    ap.add_argument("--maps", type=at_least(1), default=6, help="val maps 0..N-1")
    ap.add_argument("--robots", type=at_least(2, 64), default=5)
    ap.add_argument("--configs", nargs="+", default=["30x30"], metavar="RxM",
                    help="search settings to try: rollout_limit x mcts_iteration_num (simulations per search)")
    ap.add_argument("--workers", type=at_least(1, 64), default=2)
    ap.add_argument("--out", default=checkout("reports/mcts_teacher"), help=OUT_HELP)
    ap.add_argument("--benchmarks", default=checkout("BENCHMARKS.md"), help="file whose generated section is rewritten")
    a = ap.parse_args()
    out = out_stem(a.out, "mcts_teacher")
    benchmarks_file(a.benchmarks, report=out.with_name(out.name + ".md"))  # not the state it reads

    from policy.checkpoint import load_checkpoint

    ckpt = Path(a.checkpoint)
    state_path = Path(a.state) if a.state else ckpt.with_name(f"{ckpt.stem}_mcts_state.json")
    if a.state and not state_path.is_file():  # it was taken as "no state": the defaults, said to be the run's
        raise InputError(f"--state {a.state!r} not found; pass the state.json that swarm train mcts wrote, "
                         "or leave --state out")
    try:
        train = json.loads(state_path.read_text())["config"] if state_path.is_file() else {}
        if not isinstance(train, dict):
            raise TypeError
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        raise InputError(f"--state {str(state_path)!r} is not an MCTS training state.json (no \"config\" in it); pass "
                         "the state.json that swarm train mcts wrote, or leave --state out") from None
    keys = ("expand_max_depth", "rollout_limit", "mcts_iteration_num", "c_puct", "gamma", "temperature", "target")
    base = MCTSConfig(**{k: train[k] for k in keys if k in train})
    net, net_cfg, spec, _ = load_checkpoint(ckpt)
    state = _state_arrays(net)
    ep = EpisodeConfig(n_robots=a.robots)
    jobs: list[tuple] = []
    for c in a.configs:
        try:
            r, sims = (int(v) for v in c.lower().split("x"))
        except ValueError:
            ap.error(f"--configs {c!r}: write ROLLOUTxSIMS, for example 30x30")
        cfg = replace(base, rollout_limit=r, mcts_iteration_num=sims)
        cfg.validate_search()
        for k in range(a.maps):
            jobs.append(("search", EpisodeJob(k, 0, "val", k, 100, ep, _seed(k), cfg, asdict(net_cfg), state, dict(spec))))
    for k in range(a.maps):
        jobs.append(("policy", str(ckpt), k, a.robots, _seed(k)))  # named so whatever the file's suffix
        jobs.append(("greedy-conn", "greedy-conn", k, a.robots, _seed(k)))
    t0 = time.perf_counter()
    rows = []
    with Runner(a.workers) as runner:
        for row in runner.imap(run_job, jobs):
            rows.append(row)
            print(json.dumps(row), flush=True)
    wall = time.perf_counter() - t0
    methods = list(dict.fromkeys(r["method"] for r in rows))
    by = {m: {r["map"]: r for r in rows if r["method"] == m} for m in methods}
    summary = {}
    for m in methods:
        ms = [by[m][k]["makespan"] for k in sorted(by[m])]
        summary[m] = {
            "makespan_mean": statistics.mean(ms), "makespan_std": statistics.pstdev(ms),
            "comm_ratio_mean": statistics.mean(by[m][k]["comm_ratio"] for k in by[m]),
            "return_mean": statistics.mean(by[m][k]["return"] for k in by[m]),
            "vs_greedy": statistics.median(by[m][k]["makespan"] / by["greedy-conn"][k]["makespan"] for k in by[m]),
            "vs_policy": statistics.median(by[m][k]["makespan"] / by["policy"][k]["makespan"] for k in by[m]),
            "s_per_search": statistics.mean(by[m][k]["s_per_search"] for k in by[m]) if m.startswith("search") else None,
        }
    res = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "checkpoint": shown(ckpt),
           "search_config": {k: getattr(base, k) for k in keys},
           "state": shown(state_path) if state_path.is_file() else None, "maps": a.maps, "robots": a.robots,
           "wall_s": wall, "cpus": os.cpu_count(), "rows": rows, "summary": summary}
    out.with_name(out.name + ".json").write_text(json.dumps(res, indent=2) + "\n")
    cmd = shlex.join(["python", "bench/mcts_teacher.py", *sys.argv[1:]])
    source = (f"from `{shown(state_path)}`" if state_path.is_file() else
              f"`MCTSConfig`'s defaults: no `{state_path.name}` next to the checkpoint, and `--state` names none")
    md = [f"# The MCTS teacher against the policy it trains (`{cmd.strip()}`)", "",
          f"> {res['date']} · {platform.machine()}, {res['cpus']} cores, {a.workers} workers · wall time {wall:.0f} s · "
          f"checkpoint `{shown(ckpt)}` · {a.robots} robots on `val` maps 0-{a.maps - 1}, one seed each, unshielded, pacing "
          f"`{ep.pacing}`, tick cap {ep.max_ticks}", "",
          f"Search configuration ({source}; rollout limit and simulations as the rows say): "
          + ", ".join(f"`{k}`={getattr(base, k)}" for k in keys if k not in ("rollout_limit", "mcts_iteration_num")), "",
          "| decider | makespan ticks (mean ± std) | median ratio to greedy-conn (same map) | median ratio to policy | comm ratio % | return | s per search |",
          "|---|---:|---:|---:|---:|---:|---:|"]
    for m in methods:
        s = summary[m]
        sps = f"{s['s_per_search']:.2f}" if s["s_per_search"] is not None else "—"
        md.append(f"| {m} | {s['makespan_mean']:.1f} ± {s['makespan_std']:.1f} | {s['vs_greedy']:.3f} | {s['vs_policy']:.3f} | "
                  f"{100 * s['comm_ratio_mean']:.1f} | {s['return_mean']:.2f} | {sps} |")
    md += ["", "Makespan = ticks until 99 % explored (or the cap). Ratios are medians over maps of the per-map ratio.",
           "The search's return is the paper's reward summed over the episode (the quantity MCTS maximises);",
           "training pulls the network toward what the search does (its targets, by default, are the network's prior reweighted by the search's child values)."]
    publish(md, out, Path(a.benchmarks), "bench mcts_teacher")
    print("\n".join(md))


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paper import script_main

    script_main(main, "mcts_teacher")
