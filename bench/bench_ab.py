"""One setting of ``EpisodeConfig`` at two or more values: the same in-process episodes under
each, side by side.

    python bench/bench_ab.py --option held_parked --values 0,6
                             [--envs test] [--maps 50] [--deciders greedy-conn,nearest]
                             [--workers 2] [--set pacing=leader] [--out reports/bench_ab_held_parked]

``--option`` is a field of ``EpisodeConfig``, dotted for a nested one
(``goals.frontier_goal``); each value is read as that field's type. Episode ``k`` is map
``k`` of ``--envs`` as ``swarm eval --envs`` picks it at ``--seed 0`` (a ``test``/``val``/``train``
map, or a generator such as ``maze`` with seed ``k``), 100x100, with episode seed ``k * 1000`` (as
``swarm bench paper`` seeds them), 5 robots and the default ``EpisodeConfig()`` but for the
option (and the ``--set KEY=VALUE`` settings, the same for every value), so the first value's
rows are a baseline measured in the same run as the others.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import fields, is_dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper import OUT_HELP, ArgumentParser, at_least, checkout, git_commit, header_line, out_stem


def _put(table: dict, option: str, value) -> None:
    *parents, leaf = option.split(".")
    for p in parents:
        table = table.setdefault(p, {})
    table[leaf] = value


def option_config(option: str, value, fixed: tuple[tuple[str, object], ...] = ()):
    """``EpisodeConfig()`` with the dotted ``option`` set to ``value`` and each ``--set`` of
    ``fixed`` (checked like a TOML's)."""
    from worldsim.config import EpisodeConfig, config_from_dict

    table: dict = {}
    for k, v in fixed:
        _put(table, k, v)
    _put(table, option, value)
    cfg = config_from_dict(EpisodeConfig, table, "--option")
    cfg.validate()
    return cfg


def parse_set(raw: list[str]) -> tuple[tuple[str, object], ...]:
    """``--set KEY=VALUE`` settings (each VALUE as the type of KEY's default), kept the same
    for every value of ``--option``."""
    from worldsim.errors import InputError

    out = []
    for item in raw:
        key, eq, value = item.partition("=")
        if not eq or not key.strip():
            raise InputError(f"--set {item!r}: write KEY=VALUE, e.g. --set pacing=leader")
        out.append((key.strip(), _typed(key.strip(), value.strip(), "--set")))
    return tuple(out)


def _typed(option: str, v: str, flag: str):
    kind = type(_default(option, flag))
    try:
        return (v.lower() in ("1", "true", "yes")) if kind is bool else kind(v)
    except ValueError:
        from worldsim.errors import InputError

        raise InputError(f"{flag}: {v!r} is not of type {kind.__name__}, the type of {option}") from None


def _default(option: str, flag: str = "--option"):
    """The default of the dotted ``option``; InputError if it names no setting."""
    from worldsim.config import EpisodeConfig
    from worldsim.errors import InputError

    node = EpisodeConfig()
    for part in option.split("."):
        names = [f.name for f in fields(node)] if is_dataclass(node) else []
        if part not in names:
            raise InputError(f"{flag} {option}: {part!r} is not a setting of the episode config; "
                             f"pick one of {', '.join(names) or '(none: it is not a table)'}")
        node = getattr(node, part)
    if is_dataclass(node):
        raise InputError(f"{flag} {option} is a table; name one of its settings (e.g. {option}.{fields(node)[0].name})")
    return node


def parse_values(option: str, raw: str) -> list:
    """The comma-separated ``raw`` values as the type of ``option``'s default."""
    from worldsim.errors import InputError

    _default(option)
    out = [_typed(option, v, "--values") for v in (s.strip() for s in raw.split(",") if s.strip())]
    if len(out) < 2:
        raise InputError("--values needs two or more values, e.g. --values 0,6")
    return out


def _mean(rows: list[dict], key: str) -> str:
    """The mean of ``key`` over ``rows``, or '?' where a row has none (a report from before it was kept)."""
    vals = [r[key] for r in rows if key in r]
    return f"{statistics.mean(vals):.1f}" if len(vals) == len(rows) else "?"


def one(job: tuple[str, str, object, str, int, tuple]) -> dict:
    """Episode ``k`` of ``envs`` with ``option`` set to ``value``."""
    from swarm.deciders import resolve_decider
    from worldsim import maps
    from worldsim.runner import run_episode

    spec, option, value, envs, k, fixed = job
    grid = maps.episode_map(envs, k)
    t0 = time.perf_counter()
    r = run_episode(grid, option_config(option, value, fixed), resolve_decider(spec), seed=k * 1000)
    m = r.metrics
    return {"decider": spec, "value": value, "map": k, "ticks": m.ticks, "done_reason": m.done_reason,
            "comm_ratio": m.comm_ratio, "coverage": m.coverage, "max_distance": m.max_distance,
            "disconnections": m.disconnections, "deadlock_moves": r.state.n_forced,
            "stall_moves": r.state.n_stall_forced, "decisions": m.decisions,
            "wall_s": time.perf_counter() - t0}


def _by_value(values: list, got: list) -> str:
    """``got`` (one setting of each value's config) as the report says it: the one number they
    share, or each value's (an ``--option`` or ``--set`` of ``n_robots`` or ``max_ticks``)."""
    if len(set(got)) == 1:
        return str(got[0])
    return ", ".join(f"{g} (`{v}`)" for v, g in zip(values, got, strict=True))


def _half(x: float) -> str:
    """A median of whole ticks: whole, or halfway between two (486.5 was shown as 486)."""
    return f"{x:.1f}".removesuffix(".0")

def render(rows: list[dict], header: str, n_maps: int, option: str, values: list, title: str, note: str = "",
           envs: str = "test", fixed: tuple = ()) -> list[str]:
    base = values[0]
    which = f"`{envs}` maps" if envs in ("test", "val", "train") else f"`{envs}` maps (generator seed = map)"
    cfgs = [option_config(option, v, fixed) for v in values]  # what the episodes ran with, not the defaults
    robots, cap = _by_value(values, [c.n_robots for c in cfgs]), _by_value(values, [c.max_ticks for c in cfgs])
    done = _by_value(values, [f"{100 * c.coverage_done:g} %" for c in cfgs])
    md = [f"# {title} ({time.strftime('%Y-%m-%d %H:%M:%S')})", "", header, "",
          f"In-process episodes, {robots} robots on the first {n_maps} {which}, episode seed 1000 x map, "
          f"the default `EpisodeConfig()` but for `{option}`"
          + "".join(f" and `{k} = {v!r}`" for k, v in fixed) + ".", "",
          f"| decider | `{option}` | makespan ticks (mean) | median | hit tick cap | comm ratio % (mean) "
          "| teams split | splits, moves of the deadlock rule (of them the stall rule's) | coverage % (mean) "
          f"| decisions (mean) | wall s per episode (median) | episodes that differ from `{base}` |",
          "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    by = {(r["decider"], r["value"], r["map"]): r for r in rows}
    for spec in dict.fromkeys(r["decider"] for r in rows):
        for value in values:
            mine = [r for r in rows if r["decider"] == spec and r["value"] == value]
            if not mine:
                continue
            ticks = [r["ticks"] for r in mine]
            differ = sum(1 for r in mine if (b := by.get((spec, base, r["map"]))) is not None
                         and (b["ticks"], b["done_reason"], b["comm_ratio"]) != (r["ticks"], r["done_reason"],
                                                                                 r["comm_ratio"]))
            md.append(f"| `{spec}` | `{value}` | {statistics.mean(ticks):.1f} | {_half(statistics.median(ticks))} | "
                      f"{sum(r['done_reason'] == 'tick cap' for r in mine)}/{len(mine)} | "
                      f"{100 * statistics.mean(r['comm_ratio'] for r in mine):.2f} | "
                      f"{sum(r['comm_ratio'] < 1 for r in mine)}/{len(mine)} | "
                      f"{sum(r['disconnections'] for r in mine)}, {sum(r['deadlock_moves'] for r in mine)} "
                      f"({sum(r.get('stall_moves', 0) for r in mine)}) | "
                      f"{100 * statistics.mean(r['coverage'] for r in mine):.1f} | "
                      f"{_mean(mine, 'decisions')} | {statistics.median(r['wall_s'] for r in mine):.2f} | "
                      f"{'-' if value == base else f'{differ}/{len(mine)}'} |")
    md += ["", f"Makespan: ticks until {done} explored, or the cap ({cap}). *Teams split*: episodes whose comm graph was "
           "ever split. *Splits*: how many times it split; *moves*: how many moves the motion guard's deadlock rule "
           "let through (a move may split the team or not), of them the stall rule's. *Decisions*: the followers' "
           "and the leader's decisions of an episode. *Wall s*: one episode's time on one worker, with the other "
           "workers' episodes beside it (a rough cost: noisy on a shared host)."]
    if note:
        md += ["", note]
    return md


def run(option: str, values: list, specs: list[str], n_maps: int, workers: int, out: Path, title: str,
        note: str = "", args: dict | None = None, envs: str = "test", fixed: tuple = ()) -> list[str]:
    """Run every (decider, value, map) episode and write ``out``.json and .md."""
    from swarm.deciders import resolve_decider
    from worldsim import maps
    from worldsim.errors import InputError

    if not specs:  # an empty report, exit code 0, had looked like a run
        raise InputError("--deciders names no decider; pass one or more, comma-separated, e.g. greedy-conn,nearest")
    for s in specs:
        resolve_decider(s)  # a bad spec fails here, before any episode
    for v in values:
        option_config(option, v, fixed)  # and a bad value
    maps.episode_map(envs, n_maps - 1)  # and a bad --envs or --maps
    commit = git_commit()
    jobs = [(s, option, v, envs, k, fixed) for s in specs for v in values for k in range(n_maps)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers) as pool:
        rows = list(pool.map(one, jobs))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_name(out.name + ".json").write_text(json.dumps({"date": time.strftime("%Y-%m-%d %H:%M:%S"), "args": args or {},
                                                   "option": option, "values": values, "envs": envs,
                                                   "wall_s": time.perf_counter() - t0, "rows": rows}, indent=1) + "\n")
    md = render(rows, header_line(commit), n_maps, option, values, title, note, envs, fixed)
    out.with_name(out.name + ".md").write_text("\n".join(md) + "\n")
    return md


def joined_values(argv: list[str]) -> list[str]:
    """``argv`` with ``--values -1,60`` as ``--values=-1,60``: argparse takes a word after a flag
    that starts with "-" (and is not a plain negative number) for another flag."""
    out: list[str] = []
    for x in argv:
        if out and out[-1] == "--values" and x.startswith("-") and not x.startswith("--"):
            out[-1] = f"--values={x}"
        else:
            out.append(x)
    return out


def main() -> None:
    from worldsim.errors import InputError

    ap = ArgumentParser(description=__doc__.split("\n\n")[0])  # the first paragraph: a whole sentence
    ap.add_argument("--option", required=True, help="an EpisodeConfig field, dotted for a nested one")
    ap.add_argument("--values", required=True, help="two or more, comma-separated; the first is the baseline")
    ap.add_argument("--envs", default="test", help="test/val/train, or a map generator (maze, office, random)")
    ap.add_argument("--maps", type=at_least(1), default=50, help="how many maps: 0..MAPS-1")
    ap.add_argument("--deciders", default="greedy-conn,nearest")
    ap.add_argument("--workers", type=at_least(1, 64), default=2)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="another setting, the same for every value (repeatable), e.g. --set pacing=leader")
    ap.add_argument("--out", help=OUT_HELP + " (default: reports/bench_ab_<option>)")
    a = ap.parse_args(joined_values(sys.argv[1:]))
    try:
        values = parse_values(a.option, a.values)
        fixed = parse_set(a.set)
        if a.maps < 1:
            raise InputError(f"--maps must be >= 1, got {a.maps}")
        suffix = "" if a.envs == "test" else f"_{a.envs}"
        name = f"bench_ab_{a.option.replace('.', '_')}{suffix}"
        out = out_stem(a.out or checkout(f"reports/{name}"), name)
        md = run(a.option, values, [s for s in a.deciders.split(",") if s], a.maps, a.workers, out,
                 f"`{a.option}` side by side", args=vars(a), envs=a.envs, fixed=fixed)
    except InputError as exc:
        print(f"bench_ab: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    print("\n".join(md))


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paper import script_main

    script_main(main, "bench_ab")
