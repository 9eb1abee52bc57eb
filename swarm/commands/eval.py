"""``swarm eval``: run a policy (or a baseline) over a map set and print a metrics table.

swarm eval --policy runs/imitate/policy.pt [--envs test] [--robots 5] [--episodes 10]
           [--shield] [--json out.json]

``--policy`` is a .pt/.pth/.onnx policy or a baseline name (greedy-conn, greedy, expert, nearest,
hungarian, shield:NAME). ``--envs`` is a map set (test / val / train: map K of the set) or
any map spec (std, random, maze, office, a file). Episode K runs with seed ``--seed`` + K, and a
generated map is made with that seed too, so ``swarm sim`` replays any episode. The table has one
row per episode (map, ticks, comm ratio, coverage, max distance, decisions, return) plus mean
and std rows; ``--json`` writes the same numbers.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from worldsim.errors import InputError

NAME = "eval"
HELP = "evaluate a policy on a map set"

COLUMNS = (
    ("map", "map"),
    ("ticks", "ticks"),
    ("comm ratio", "comm_ratio"),
    ("coverage", "coverage"),
    ("max distance", "max_distance"),
    ("decisions", "decisions"),
    ("return", "return"),
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from swarm.runargs import integer, path_text

    parser.add_argument(
        "--policy",
        required=True,
        action="append",  # so that a second one is refused, not silently taken instead of the first
        type=path_text,
        metavar="FILE|NAME",
        help="a .pt/.pth/.onnx policy, default (the shipped policy), or a baseline name (greedy-conn, greedy, expert, "
        "nearest, hungarian, shield:NAME)",
    )
    parser.add_argument(
        "--envs",
        default="test",
        type=path_text,
        metavar="SET|SPEC",
        help="test, val or train (map sets), or a map spec such as std/random/maze/office/a file (default test)",
    )
    parser.add_argument("--robots", type=integer, default=5, metavar="N", help="team size (default 5)")
    parser.add_argument(
        "--episodes",
        type=integer,
        default=10,
        metavar="N",
        help="episodes = maps 0..N-1 of the set (default 10)",
    )
    parser.add_argument(
        "--size",
        type=integer,
        default=None,
        metavar="CELLS",
        help="side of generated maps (default 100)",
    )
    parser.add_argument(
        "--max-ticks", type=integer, default=None, help="tick cap per episode (default 3000)"
    )
    parser.add_argument(
        "--seed", type=integer, default=0, help="episode K runs with seed SEED+K, a generated map's too, as `swarm sim "
        "--map ENVS --seed SEED+K` (--map test:K for a set) replays it (default 0)"
    )
    parser.add_argument(
        "--shield", action="store_true", help="wrap the policy in the connectivity shield"
    )
    from swarm.runargs import add_episode_rule_arguments

    add_episode_rule_arguments(parser)
    parser.add_argument(
        "--json",
        default=None,
        type=path_text,
        metavar="OUT",
        help="write per-episode metrics and the summary as JSON",
    )


def _episodes(envs: str, n: int, size: int | None, seed: int = 0):
    """(map, episode seed) of each episode: episode K runs with seed ``seed + K``; its map is map
    K of a map set, or the generator's map of that same seed, so that ``swarm sim --map ENVS
    --seed SEED+K`` (``--map test:K`` for a set) replays it."""
    from worldsim import maps

    return [(maps.episode_map(envs, k if envs in maps.SPLITS else seed + k, size), seed + k) for k in range(n)]


def summarise(rows: list[dict]) -> dict[str, dict[str, float]]:
    """Mean and (population) std of every numeric column."""
    import numpy as np

    out: dict[str, dict[str, float]] = {"mean": {}, "std": {}}
    for _, key in COLUMNS[1:]:
        v = np.array([float(r[key]) for r in rows])
        out["mean"][key] = float(v.mean()) if len(v) else float("nan")
        out["std"][key] = float(v.std()) if len(v) else float("nan")
    return out


def table(rows: list[dict], summary: dict[str, dict[str, float]], title: str):
    from rich.table import Table

    t = Table(title=title)
    for head, _ in COLUMNS:
        # a narrow terminal (or 80 columns when piped) folds a map's name rather than cutting it
        t.add_column(head, justify="left", overflow="fold") if head == "map" else t.add_column(head, justify="right")

    def cell(key: str, v: object) -> str:
        if key in ("ticks", "decisions") and isinstance(v, int):
            return str(v)
        return f"{float(v):.3f}" if isinstance(v, int | float) else str(v)

    for r in rows:
        t.add_row(*(cell(k, r[k]) if k != "map" else str(r[k]) for _, k in COLUMNS))
    for name in ("mean", "std"):
        t.add_row(name, *(f"{summary[name][k]:.3f}" for _, k in COLUMNS[1:]), style="bold")
    return t


def run(args: argparse.Namespace) -> int:
    from dataclasses import asdict, replace

    from policy.imitation import RewardTracker
    from swarm.commands import console
    from swarm.deciders import is_policy_path, resolve_decider, split_spec
    from worldsim.config import EpisodeConfig
    from worldsim.runner import run_episode

    if args.episodes < 1:
        raise InputError(f"--episodes must be >= 1, got {args.episodes}")
    if args.json is not None:  # before the episodes, not after them
        from worldsim.errors import check_writable

        args.json = check_writable(args.json, "--json")  # '' is refused (a Path type made it '.', "a folder")
    from worldsim.maps import SET_SIZE_MAX

    if args.envs in ("test", "train", "val") and args.episodes > SET_SIZE_MAX:
        raise InputError(f"--episodes {args.episodes}: the {args.envs} set has maps 0..{SET_SIZE_MAX - 1}; "
                         f"pass at most {SET_SIZE_MAX}")
    from deploy.config import check_seed_arg

    check_seed_arg(args.seed, last=max(0, args.episodes - 1))
    if len(args.policy) > 1:
        raise InputError(f"--policy is given {len(args.policy)} times ({', '.join(map(repr, args.policy))}); "
                         "swarm eval evaluates one: run it once per policy")
    spec = args.policy[0]
    if not spec.strip():  # '' would quietly mean the shipped policy
        raise InputError("--policy is empty; pass a .pt/.onnx policy file, default (the shipped policy) or a baseline "
                         "name such as greedy-conn")
    if args.shield and not spec.startswith("shield:"):
        spec = f"shield:{spec}"
    _, bare = split_spec(spec)  # InputError for 'shield:' twice or around nothing
    if args.json is not None:
        from worldsim.errors import distinct_paths, map_inputs

        envs = {k.replace("--map", "--envs"): v for k, v in map_inputs(args.envs).items()}  # a map file, its image
        distinct_paths({"--json": args.json}, {"--policy": bare if is_policy_path(bare) else None, **envs})
        from worldsim.metrics import check_json_output

        check_json_output(args.json)
    if is_policy_path(bare) and not Path(bare).exists():  # a folder of that name: resolve_decider says so
        from policy.inference import shipped_hint

        hint = shipped_hint(bare)
        raise InputError(f"policy '{bare}' not found"
                         f"{hint if hint != '; check the path' else hint + ' (train one with `swarm train imitate`)'}")
    if args.robots < 2:  # the leader alone: no follower ever asks the decider
        raise InputError(f"--robots {args.robots}: a team needs a follower for --policy to decide; pass --robots 2 or more")
    if args.robots > 64:  # the episode config's bound, said with eval's lower one (it said [1, 64])
        raise InputError(f"--robots {args.robots}: must be in [2, 64]; pass e.g. --robots 5")
    decider = resolve_decider(spec)
    cfg = EpisodeConfig(n_robots=args.robots)
    if args.max_ticks is not None:
        cfg = replace(cfg, max_ticks=args.max_ticks)
    from swarm.runargs import episode_rules_from_args

    cfg = episode_rules_from_args(args, cfg)
    cfg.validate()
    from policy.imitation import _progress

    try:
        episodes = _episodes(args.envs, args.episodes, args.size, args.seed)
    except InputError as exc:  # name what --envs takes first: a set, then a map spec
        if not str(exc).startswith(f"unknown map {args.envs!r}"):
            raise
        raise InputError(f"--envs {args.envs!r}: give a map set (test, val or train) or a map spec ("
                         f"{str(exc).split('; use one of ', 1)[-1]})") from None
    for grid, _ in episodes:
        grid.start_cells(cfg.n_robots)  # one-line InputError if the team does not fit, before any episode
    from worldsim.pools import interrupt_count, raised_by_interrupt

    rows = []
    interrupted = False
    since = interrupt_count()
    try:
        with _progress(not getattr(args, "no_progress", False)) as bar:  # shown on a terminal only
            task = bar.add_task(f"{args.envs} episodes", total=len(episodes))
            for grid, seed in episodes:
                tracker = RewardTracker(cfg.n_robots, cfg.sensor.area)
                res = run_episode(
                    grid,
                    cfg,
                    decider,
                    seed=seed,
                    on_tick=tracker.on_tick,
                    on_decision=tracker.on_decision,
                )
                m = res.metrics.summary()
                m["return"] = tracker.episode_return()
                # a map set's K-th map at another --size has the same name: its shape tells them apart
                m["map_shape"] = list(grid.shape)
                rows.append(m)
                bar.advance(task)
    except BaseException as exc:  # a Ctrl-C: the episodes done so far are kept (table and --json), then 130
        if not raised_by_interrupt(exc, since):
            raise
        interrupted = True
        if not rows:
            raise KeyboardInterrupt from exc
    summary = summarise(rows)
    title = (f"{decider.name} on {args.envs} ({len(rows)} episode{'s' if len(rows) != 1 else ''}, "
             f"{cfg.n_robots} robot{'s' if cfg.n_robots != 1 else ''})"
             + (f": interrupted after {len(rows)} of {len(episodes)}" if interrupted else ""))
    console().print(table(rows, summary, title))
    if args.json is not None:
        payload = {
            "policy": args.policy[0],
            "decider": decider.name,
            "envs": args.envs,
            "robots": cfg.n_robots,
            "size": args.size,
            "seed": args.seed,
            "episode": asdict(cfg),
            "episodes": rows,
            "summary": summary,
            "partial": interrupted,
        }
        from worldsim.metrics import write_json

        write_json(args.json, payload)  # atomically: an old file stays whole if this fails
    if interrupted:
        raise KeyboardInterrupt
    return 0
