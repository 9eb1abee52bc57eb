"""``swarm sim``: one in-process episode, a metrics table, optional JSON."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from swarm.runargs import (
    add_run_arguments,
    check_latency_in_reach,
    load_grid,
    path_text,
    read_files,
    run_config_from_args,
    settings_record,
)

NAME = "sim"
HELP = "run one in-process episode and print its metrics"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_run_arguments(p, with_policy_overrides=True)
    p.add_argument("--json", metavar="OUT", type=path_text, help="write the metrics (with the coverage curve) as JSON")
    p.add_argument("--trajectory", metavar="OUT.npz", type=path_text, help="write positions per tick and decisions (.npz is added to a name without it)")


def metrics_table(rows: list[dict], title: str = "episode metrics"):
    from rich.table import Table

    t = Table(title=title)
    cols = [("map", "map"), ("decider", "decider"), ("robots", "n_robots"), ("ticks", "ticks"),
            ("comm ratio", "comm_ratio"), ("coverage", "coverage"), ("max dist", "max_distance"),
            ("decisions", "decisions"), ("disconn.", "disconnections"), ("sweep LB", "sweep_bound"),
            ("reach LB", "reach_bound"), ("end", "done_reason"), ("wall s", "wall_s")]
    for head, _ in cols:
        if head in ("map", "decider", "end"):  # folded, not cut, where the table is narrow
            t.add_column(head, justify="left", overflow="fold")
        else:
            t.add_column(head, justify="right")
    for r in rows:
        cells = []
        for _, key in cols:
            v = r.get(key, "")
            cells.append(f"{v:.3f}" if isinstance(v, float) else str(v))
        t.add_row(*cells)
    return t


def metrics_card(m: dict, title: str = "episode metrics"):
    """One episode as a two-column table (metric, value)."""
    from rich.table import Table

    t = Table(title=title)
    t.add_column("metric")
    t.add_column("value", justify="right")
    for key, v in m.items():
        if key == "coverage_curve":
            continue
        t.add_row(key, f"{v:.4g}" if isinstance(v, float) else str(v))
    return t


def trajectory_path(arg: str | None) -> Path | None:
    """Where ``--trajectory ARG`` writes (numpy adds .npz to a name without it; not to what
    exists and is no regular file, such as /dev/null or a pipe), checked writable before any
    work (:func:`worldsim.errors.check_writable`); None without one."""
    from worldsim.errors import check_writable, is_special_path

    if arg is None:
        return None
    if str(arg) == "" or Path(arg).is_dir():  # refused as given, not with .npz added
        check_writable(arg, "--trajectory")
    # --trajectory /dev/null wrote /dev/null.npz, and /dev/stdout redirected to a file /dev/stdout.npz
    special = Path(arg).exists() and is_special_path(arg)
    npz = Path(arg if str(arg).endswith(".npz") or special else f"{arg}.npz")
    check_writable(npz, "--trajectory")
    return npz


def _say_runtime_unused(cfg) -> None:
    """One line on stderr when the config's [runtime] sets what an in-process episode has no
    use for (it has an ideal radio and no clock): those settings are the world node's."""
    from dataclasses import fields

    from deploy.config import RuntimeConfig

    base = RuntimeConfig()
    set_ = [f"{f.name} = {getattr(cfg.runtime, f.name)!r}" for f in fields(RuntimeConfig)
            if f.name not in ("ready_timeout", "lost_timeout") and getattr(cfg.runtime, f.name) != getattr(base, f.name)]
    if set_:
        sys.stderr.write(f"swarm sim: note: the config's [runtime] ({', '.join(set_)}) is for swarm launch and swarm "
                         "world; an in-process episode has an ideal radio and runs as fast as it can\n")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from swarm.commands import console
    from swarm.deciders import DEFAULT_NAME, resolve_decider
    from worldsim.errors import check_writable, distinct_paths, write_atomically
    from worldsim.metrics import check_json_output, write_json
    from worldsim.runner import run_episode

    if args.json is not None:
        check_writable(args.json, "--json")
    npz = trajectory_path(args.trajectory)
    cfg = run_config_from_args(args)
    distinct_paths({"--json": args.json, "--trajectory": npz}, read_files(args, cfg))
    if args.json is not None:
        check_json_output(args.json)
    # a [runtime] that swarm launch would refuse under any flags is a broken config here too
    check_latency_in_reach(cfg.runtime, cfg.episode.max_ticks)
    _say_runtime_unused(cfg)
    grid = load_grid(cfg)
    n = cfg.episode.n_robots
    made = {}  # one decider per spec, shared as run_episode shares one (a policy loads once)
    for spec in dict.fromkeys(cfg.decider_for(i) for i in range(1, n)):  # robot 1's first: a bad one is named so
        made[spec] = resolve_decider(spec)
    deciders = {i: made[cfg.decider_for(i)] for i in range(1, n)}
    res = run_episode(grid, cfg.episode, deciders, seed=cfg.seed, record=bool(args.trajectory))
    m = res.metrics
    console = console()
    console.print(metrics_card(m.summary()))
    forced = int(res.state.n_forced)
    stalls = int(res.state.n_stall_forced)
    from worldsim.engine import DEADLOCK_RULE, stall_rule

    for count, rule in ((forced - stalls, DEADLOCK_RULE), (stalls, stall_rule(cfg.episode.stall_wait, cfg.episode.pacing, "any"))):
        if count:
            console.print(f"note: {count} of the {m.disconnections} disconnection(s) were a robot going on after {rule}")
    if args.json is not None:
        # as the world's metrics.json names them: 'default' is the shipped policy of whichever checkout reruns
        # it (its absolute path here named a file of this checkout); metrics.decider says what it was
        config = settings_record(cfg, {i: cfg.decider_for(i).strip() or DEFAULT_NAME for i in range(1, n)})
        write_json(args.json, {"config": config, "metrics": m.to_dict(),
                               "deadlock_moves": forced, "stall_moves": stalls})
    if npz is not None and res.trajectory is not None:
        arrays = res.trajectory.as_arrays()
        write_atomically(npz, "--trajectory", lambda f: np.savez_compressed(f, **arrays))
    return 0
