"""MCTS training runs of different budgets, side by side, from their own logs.

Each run is a ``swarm train mcts`` output's ``train_log.csv`` plus its ``state.json`` (the
configuration). The table gives each run's budget (searches in all), its validation
evaluation per iteration (the same 10 `val` episodes when the runs share seed and
``--eval-episodes``), the best iteration by eval return (what training ships) and the mean
of its last three iterations (less noisy than a best-of).

    python bench/mcts_budget.py NAME=LOG.csv:STATE.json [NAME=...] [--evals NAME=EVAL.json ...]
        [--baseline greedy-conn] [--out reports/mcts_budget]

``--evals``: ``swarm eval --json`` outputs over the same maps and seeds (for example the 50
`val` maps), compared map by map with the ``--baseline`` one (a name among the evals).
"""

from __future__ import annotations

import csv
import json
import shlex
import statistics
import sys
import time
from pathlib import Path

from worldsim.errors import InputError

CONFIG_KEYS = ("iterations", "episodes", "searches_per_episode", "search_every", "max_ticks")
"""What the table reads of a run's ``state.json`` configuration."""


def load(spec: str) -> dict:
    name, _, files = spec.partition("=")
    log, _, state = files.partition(":")
    if not (name and log and state):
        raise InputError(f"bad run {spec!r}; write NAME=LOG.csv:STATE.json")
    for f in (log, state):
        if not Path(f).is_file():
            raise InputError(f"run {name!r}: {f!r} not found; pass a training run's train_log.csv and state.json")
    try:
        cfg = json.loads(Path(state).read_text())["config"]
        if not isinstance(cfg, dict):
            raise TypeError
        for k in CONFIG_KEYS:
            cfg[k]
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        raise InputError(f"run {name!r}: {state!r} is not a training run's state.json (no \"config\" with "
                         f"{', '.join(CONFIG_KEYS)} in it); pass the state.json that swarm train mcts wrote beside "
                         "its train_log.csv") from None
    try:
        with Path(log).open() as f:
            rows = list(csv.DictReader(f))
        for r in rows:  # what the tables read, as they read it
            int(r["iteration"]), float(r["eval_makespan"]), float(r["eval_return"])
        its = [r for r in rows if int(r["iteration"]) > 0]
        for r in its:
            int(float(r["searches"]))
        if not its:
            raise ValueError
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):  # a KeyError, or a max() of nothing, after it
        raise InputError(f"run {name!r}: {log!r} is not a swarm train mcts train_log.csv with an iteration after 0 "
                         "(iteration, eval_makespan, eval_return and searches in each row); pass the log of a run "
                         "that trained") from None
    return {"name": name, "log": log, "cfg": cfg, "rows": rows, "its": its}


def load_eval(spec: str) -> tuple[str, str, dict]:
    """``NAME=EVAL.json`` as (name, path, its ``swarm eval --json`` content); InputError for a
    file that is not there, cannot be read or is not such an output."""
    from worldsim.errors import check_readable

    name, _, path = spec.partition("=")
    if not (name and path):
        raise InputError(f"--evals {spec!r}: write NAME=EVAL.json")
    check_readable(path, f"--evals {name}")  # a folder, a file it may not read
    if not Path(path).is_file():
        raise InputError(f"--evals {name}: {path!r} not found; pass a file that swarm eval --json wrote")
    try:
        d = json.loads(Path(path).read_text())
        eps = d["episodes"]
        if not (isinstance(eps, list) and eps and all(isinstance(e, dict) for e in eps)):
            raise TypeError
        for e in eps:
            hash((e["map"], e["seed"], e["ticks"], e["comm_ratio"]))  # what the table reads, as dict keys
    except (ValueError, KeyError, TypeError, UnicodeDecodeError):
        raise InputError(f"--evals {name}: {path!r} is not a swarm eval --json output (JSON with its \"episodes\"); "
                         "pass the file that swarm eval --json wrote") from None
    return name, path, d


def load_evals(specs: list[str], baseline: str) -> dict[str, tuple[str, dict]]:
    """Every ``--evals`` file read and checked (:func:`load_eval`), and ``baseline`` among them,
    each covering the baseline's maps and seeds: said before any report is written."""
    evs: dict[str, tuple[str, dict]] = {}
    for spec in specs:
        name, path, d = load_eval(spec)
        if name in evs:
            raise InputError(f"--evals: two evals are named {name!r}; give each its own name")
        evs[name] = (path, d)
    if evs and baseline not in evs:
        raise InputError(f"--baseline {baseline!r} is not among the --evals names {sorted(evs)}; pass one of them")
    if evs:
        keys = {(e["map"], e["seed"]) for e in evs[baseline][1]["episodes"]}
        for name, (_, d) in evs.items():
            if {(e["map"], e["seed"]) for e in d["episodes"]} != keys:
                raise InputError(f"--evals {name}: it covers other maps or seeds than {baseline!r}; pass evals of the "
                                 "same maps and seeds")
    return evs


def evals_table(loaded: dict[str, tuple[str, dict]], baseline: str) -> list[str]:
    evs = {}
    for name, (path, d) in loaded.items():
        evs[name] = {(e["map"], e["seed"]): e for e in d["episodes"]}
        shield = " --shield" if str(d.get("decider", "")).endswith(":shield") else ""
        cmd = (f"swarm eval --policy {shlex.quote(str(d.get('policy')))}{shield} --envs {shlex.quote(str(d.get('envs')))} "
               f"--episodes {len(d['episodes'])} --robots {d.get('robots')}"
               + (f" --size {d['size']}" if d.get("size") is not None else "")  # recorded since 2026-12-25
               + (f" --seed {d['seed']}" if d.get("seed") else "") + f" --json {shlex.quote(str(path))}")
        evs[name]["_meta"] = (d.get("decider"), d.get("envs"), d.get("robots"), path, cmd)
    keys = sorted(k for k in evs[baseline] if k != "_meta")
    md = ["", f"The same maps and seeds for every row ({len(keys)} episodes, {evs[baseline]['_meta'][2]} robots, "
          f"`{evs[baseline]['_meta'][1]}` maps), from `swarm eval --json`:", "",
          f"| eval | decider | makespan ticks (mean ± std) | median ratio to {baseline} (same map) | comm ratio % | return | file |",
          "|---|---|---:|---:|---:|---:|---|"]
    for name, ev in evs.items():
        ms = [ev[k]["ticks"] for k in keys]
        ratio = statistics.median(ev[k]["ticks"] / evs[baseline][k]["ticks"] for k in keys)
        comm = statistics.mean(ev[k]["comm_ratio"] for k in keys)
        ret = statistics.mean(ev[k].get("return", float("nan")) for k in keys)
        md.append(f"| {name} | `{ev['_meta'][0]}` | {statistics.mean(ms):.1f} ± {statistics.pstdev(ms):.1f} | {ratio:.3f} | "
                  f"{100 * comm:.2f} | {ret:.2f} | `{ev['_meta'][3]}` |")
    md += ["", "Commands (as the files record them; pacing and tick cap are `swarm eval`'s defaults):", ""]
    md += [f"* {name}: `{ev['_meta'][4]}`" for name, ev in evs.items()]
    return md


def main() -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paper import ArgumentParser, benchmarks_file, checkout, out_stem, publish

    ap = ArgumentParser(description=__doc__.split("\n\n")[0])  # the first paragraph: a whole sentence
    ap.add_argument("runs", nargs="+", metavar="NAME=LOG.csv:STATE.json")
    ap.add_argument("--evals", nargs="*", default=[], metavar="NAME=EVAL.json")
    ap.add_argument("--baseline", default="greedy-conn", help="the --evals name the others are compared with")
    ap.add_argument("--out", default=checkout("reports/mcts_budget"), help="where the report goes: a file stem (STEM.md is written) or a folder")
    ap.add_argument("--benchmarks", default=checkout("BENCHMARKS.md"), help="file whose generated section is rewritten")
    a = ap.parse_args()
    out = out_stem(a.out, "mcts_budget", exts=(".md",))
    benchmarks_file(a.benchmarks, report=out.with_name(out.name + ".md"))  # not one of the logs it reads
    runs = [load(s) for s in a.runs]
    evals = load_evals(a.evals, a.baseline)  # every input read and checked before the report
    cmd = shlex.join(["python", "bench/mcts_budget.py", *sys.argv[1:]])
    md = [f"# MCTS training budget (`{cmd.strip()}`)", "",
          f"> {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} · from the runs' own logs", "",
          "| run | iterations × episodes × searches (search every K, tick cap) | searches in all | start: val makespan / return | "
          "best iteration by return: makespan / return | last 3 iterations, mean: makespan / return |",
          "|---|---|---:|---:|---:|---:|"]
    for r in runs:
        c, its = r["cfg"], r["its"]
        start = r["rows"][0]
        best = max(its, key=lambda x: float(x["eval_return"]))
        last = its[-3:]
        total = sum(int(float(x["searches"])) for x in its)
        mk = statistics.mean(float(x["eval_makespan"]) for x in last)
        rt = statistics.mean(float(x["eval_return"]) for x in last)
        md.append(f"| {r['name']} | {c['iterations']} × {c['episodes']} × {c['searches_per_episode']} (K={c['search_every']}, "
                  f"cap {c['max_ticks']}) | {total} | {float(start['eval_makespan']):.1f} / {float(start['eval_return']):.2f} | "
                  f"it {best['iteration']}: {float(best['eval_makespan']):.1f} / {float(best['eval_return']):.2f} | "
                  f"{mk:.1f} / {rt:.2f} |")
    md += ["", "Validation: the eval episodes of each iteration (`--eval-episodes`, 5 robots, `val` maps). Per iteration:", "",
           "| iteration | " + " | ".join(f"{r['name']}: makespan / return" for r in runs) + " |",
           "|---:|" + "---:|" * len(runs)]
    n = max(len(r["rows"]) for r in runs)
    for i in range(n):
        cells = []
        for r in runs:
            row = r["rows"][i] if i < len(r["rows"]) else None
            cells.append(f"{float(row['eval_makespan']):.1f} / {float(row['eval_return']):.2f}" if row else "")
        md.append(f"| {i} | " + " | ".join(cells) + " |")
    if evals:
        md += evals_table(evals, a.baseline)
    publish(md, out, Path(a.benchmarks), "bench mcts_budget")
    print("\n".join(md))


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paper import script_main

    script_main(main, "mcts_budget")
