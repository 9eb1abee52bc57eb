"""Two policies' ``swarm eval --json`` outputs, episode by episode: paired differences.

    python bench/compare_evals.py --names old,new \\
        --row "test, 5 robots, shield" 'ev/test_old_r5_sh_*.json' 'ev/test_new_r5_sh_*.json' \\
        [--row LABEL A_FILES B_FILES ...] --out reports/compare_evals

Each ``--row`` names a label and two glob patterns (or files): the episodes of A's files and of
B's (``.json``, or ``.json.gz``), which must be the same episodes (map, seed and team size, in any order): run ``swarm eval``
with the same ``--envs``, ``--episodes``, ``--robots``, ``--seed``, ``--size`` and episode rules for both
(where the files record a map's size and the episode settings, as ``swarm eval`` writes them, two that differ
are refused). Per row: the
episodes, mean makespan (ticks) of each, the mean paired difference B - A with its standard
error, how many episodes B finished sooner / later, the mean comm ratio, the episodes in which
the team split at least once, the mean return and the episodes that did not finish
(``done_reason`` other than ``explored``). Written to ``<out>.md`` and ``<out>.json``.
"""

from __future__ import annotations

import glob
import gzip
import json
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paper import OUT_HELP, ArgumentParser, checkout, git_commit, header_line, out_stem

KEYS = ("ticks", "comm_ratio", "disconnections", "return", "done_reason")


def episodes(pattern: str) -> list[dict]:
    """The episodes of every ``swarm eval --json`` file ``pattern`` matches."""
    from worldsim.errors import InputError

    files = sorted(glob.glob(pattern)) or ([pattern] if Path(pattern).is_file() else [])
    if not files:
        raise InputError(f"{pattern!r} matches no file; give `swarm eval --json` outputs (a path or a glob pattern)")
    out: list[dict] = []
    for f in files:
        try:
            raw = Path(f).read_bytes()
            d = json.loads(gzip.decompress(raw) if f.endswith(".gz") else raw)
            eps = d["episodes"]
            for e in eps:
                _ = (e["map"], e["seed"], e["n_robots"], *(e[k] for k in KEYS))
            rules = d.get("episode")  # the file's episode settings, where it records them
            flat = _flat(rules) if isinstance(rules, dict) else None
            if flat is not None:  # a file from before a setting existed ran what every run then ran
                from worldsim.config import EPISODE_ADDED

                flat = {**_flat(EPISODE_ADDED), **flat}
            eps = [{**e, "_rules": flat, "_file": f} for e in eps]
        except (OSError, EOFError, ValueError, KeyError, TypeError) as exc:
            raise InputError(f"{f}: not a `swarm eval --json` output ({type(exc).__name__}: {exc}); "
                             "write one with `swarm eval ... --json FILE`") from None
        out += eps
    return out


def _flat(d: dict, prefix: str = "") -> dict:
    """``{"comm": {"rho": 25}}`` as ``{"comm.rho": 25}``: a nested setting named as a config file names it."""
    out: dict = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def _same_episode(x: dict, y: dict, label: str) -> None:
    """InputError unless ``x`` and ``y``, paired by name, are the same episode: a map set's K-th
    map has the same name at every ``--size``, and the tick cap, pacing or comm range change
    every episode, so what the files record of each must agree (files without it are taken on trust)."""
    from worldsim.errors import InputError

    sa, sb = x.get("map_shape"), y.get("map_shape")
    if sa is not None and sb is not None and list(sa) != list(sb):
        raise InputError(f"row {label!r}: {x['map']} (seed {x['seed']}) is {'x'.join(map(str, sa))} cells in "
                         f"{x.get('_file', 'A')} and {'x'.join(map(str, sb))} in {y.get('_file', 'B')}; run `swarm eval` with the "
                         "same --size for both")
    ra, rb = x.get("_rules"), y.get("_rules")
    if ra is not None and rb is not None and ra != rb:
        diff = ", ".join(f"{k} {ra.get(k)!r} / {rb.get(k)!r}" for k in sorted(ra.keys() | rb.keys())
                         if ra.get(k) != rb.get(k))
        raise InputError(f"row {label!r}: {x.get('_file', 'A')} and {y.get('_file', 'B')} ran under other episode settings ({diff}); "
                         "run `swarm eval` with the same --max-ticks, --pacing, --reconnect and --lidar for both (bench/bench_ab.py "
                         "--option NAME compares one setting's values)")


def _key(e: dict) -> tuple:
    return (e["map"], e["seed"], e["n_robots"])


def compare(a: list[dict], b: list[dict], label: str) -> dict:
    """One row: B against A over the same episodes, paired by (map, seed, team size)."""
    from worldsim.errors import InputError

    ka, kb = {_key(e): e for e in a}, {_key(e): e for e in b}
    if len(ka) != len(a) or len(kb) != len(b):
        raise InputError(f"row {label!r}: an episode (map, seed, team) appears twice in one side's files; "
                         "give each episode once")
    if ka.keys() != kb.keys():
        only = sorted(ka.keys() ^ kb.keys())[:3]
        raise InputError(f"row {label!r}: the two sides ran different episodes (e.g. {only}); run `swarm eval` "
                         "with the same --envs, --episodes, --robots, --seed and --size for both")
    keys = sorted(ka)
    pa, pb = [ka[k] for k in keys], [kb[k] for k in keys]
    for x, y in zip(pa, pb, strict=True):
        _same_episode(x, y, label)
    d = [y["ticks"] - x["ticks"] for x, y in zip(pa, pb, strict=True)]
    n = len(d)

    def mean(eps: list[dict], k: str) -> float:
        return statistics.fmean(e[k] for e in eps)

    return {
        "label": label, "episodes": n,
        "ticks": [mean(pa, "ticks"), mean(pb, "ticks")],
        "diff_mean": statistics.fmean(d), "diff_se": statistics.stdev(d) / math.sqrt(n) if n > 1 else math.nan,
        "b_sooner": sum(x < 0 for x in d), "b_later": sum(x > 0 for x in d),
        "comm_ratio": [mean(pa, "comm_ratio"), mean(pb, "comm_ratio")],
        "split_episodes": [sum(e["disconnections"] > 0 for e in pa), sum(e["disconnections"] > 0 for e in pb)],
        "return": [mean(pa, "return"), mean(pb, "return")],
        "unfinished": [sum(e["done_reason"] != "explored" for e in pa), sum(e["done_reason"] != "explored" for e in pb)],
    }


def table(rows: list[dict], names: tuple[str, str]) -> list[str]:
    a, b = names
    md = [f"| episodes | n | makespan ticks, {a} / {b} | {b} - {a}, paired (mean ± s.e.) | {b} sooner / later | "
          f"comm ratio %, {a} / {b} | episodes split, {a} / {b} | return, {a} / {b} | not finished, {a} / {b} |",
          "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        md.append(f"| {r['label']} | {r['episodes']} | {r['ticks'][0]:.1f} / {r['ticks'][1]:.1f} | "
                  f"{r['diff_mean']:+.1f} ± {r['diff_se']:.1f} | {r['b_sooner']} / {r['b_later']} | "
                  f"{100 * r['comm_ratio'][0]:.2f} / {100 * r['comm_ratio'][1]:.2f} | "
                  f"{r['split_episodes'][0]} / {r['split_episodes'][1]} | {r['return'][0]:.2f} / {r['return'][1]:.2f} | "
                  f"{r['unfinished'][0]} / {r['unfinished'][1]} |")
    return md


def main(argv: list[str] | None = None) -> int:
    from worldsim.errors import InputError

    ap = ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--names", default="A,B", help="the two sides' names, comma-separated (default A,B)")
    ap.add_argument("--row", nargs=3, action="append", metavar=("LABEL", "A_FILES", "B_FILES"), required=True,
                    help="a label and the two sides' `swarm eval --json` files (globs); repeatable")
    ap.add_argument("--out", default=checkout("reports/compare_evals"), help=OUT_HELP)
    a = ap.parse_args(argv)
    start = git_commit()
    names = tuple(s.strip() for s in a.names.split(","))
    try:
        if len(names) != 2 or not all(names):
            raise InputError(f"--names {a.names!r}: give two names, comma-separated, e.g. --names old,new")
        rows = [compare(episodes(pa), episodes(pb), label) for label, pa, pb in a.row]
        out = out_stem(a.out, "compare_evals")
    except InputError as exc:
        print(f"compare_evals: {exc}", file=sys.stderr)
        return 2
    md = [f"# {names[1]} against {names[0]}, episode by episode ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())})",
          "", header_line(start), "", *table(rows, names), "",
          "Paired by (map, seed, team size): the difference is each episode's makespan under "
          f"{names[1]} less its makespan under {names[0]}; s.e. = its standard deviation / sqrt(n). "
          "Episodes split: those in which the comm graph came apart at least once.", "",
          "Files:", *[f"- {r[0]}: `{r[1]}` against `{r[2]}`" for r in a.row]]
    out.with_name(out.name + ".md").write_text("\n".join(md) + "\n")
    out.with_name(out.name + ".json").write_text(json.dumps(
        {"commit": start, "names": names, "rows": rows, "files": a.row}, indent=2) + "\n")
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
