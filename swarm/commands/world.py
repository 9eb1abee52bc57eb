"""``swarm world``: the world node (simulator engine + clock + radio medium + router)."""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging
import signal
import sys

from swarm.runargs import (
    add_recording_arguments,
    add_run_arguments,
    add_runtime_arguments,
    add_tls_arguments,
    close_recorder,
    load_grid,
    nonempty_text,
    path_text,
    read_files,
    recorder_from_args,
    run_config_from_args,
    runtime_from_args,
    settings_record,
    tls_from_args,
)
from worldsim.errors import InputError

NAME = "world"
HELP = "run the world node (simulator + radio medium)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_run_arguments(p, with_policy_overrides=True)
    p.add_argument("--run", default="demo", help="run id: every key lives under swarm/<run>/ (default demo)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", help="router listen endpoint (default tcp/127.0.0.1:7447)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="join an external router (swarm router) instead of running one")
    p.add_argument("--auth-dictionary", metavar="FILE", type=path_text, help="as the router: usrpwd dictionary (user:password lines); sessions must log in")
    p.add_argument("--acl", metavar="FILE", type=path_text, help="as the router: JSON of zenoh's access_control section (deploy.security)")
    p.add_argument("--credentials", metavar="FILE", type=nonempty_text, help='with --connect: the world\'s login, JSON {"user": ..., "password": ...}')
    add_tls_arguments(p, "world")
    add_runtime_arguments(p)
    p.add_argument("--json", metavar="OUT", type=path_text, help="write the final metrics as JSON")
    p.add_argument("--trajectory", metavar="OUT.npz", type=path_text, help="write positions per tick and decisions (.npz is added to a name without it)")
    add_recording_arguments(p, "the world's part of the run (truth, team map, robots, comm graph, metrics)")
    p.add_argument("--log-level", default="WARNING", help="logging level (default WARNING)")


def check_log_level(level: str) -> int:
    """A ``--log-level`` as logging's number; InputError for a name logging does not know."""
    lvl = getattr(logging, str(level).upper(), None)
    if not isinstance(lvl, int):
        raise InputError(f"--log-level {level!r}: use DEBUG, INFO, WARNING or ERROR")
    return lvl


def setup_logging(level: str) -> None:
    logging.basicConfig(level=check_log_level(level), format="%(asctime)s %(name)s %(levelname)s %(message)s",
                        stream=sys.stderr)


def _auth_options(args: argparse.Namespace, n_robots: int) -> dict:
    """WorldOptions fields for --auth-dictionary / --acl (as the router: checked against
    --run and the team) or --credentials (a client of an external router, which holds the
    dictionary and the ACL)."""

    from deploy.security import (
        WORLD_USER,
        check_acl_usable,
        check_fits_run,
        load_acl,
        load_credentials,
    )

    if args.connect:
        if args.auth_dictionary or args.acl:
            raise InputError("--auth-dictionary and --acl are for the router; with --connect give them to "
                             "`swarm router` and pass the world's --credentials here")
        if not args.credentials:
            return {}
        user, password = load_credentials(args.credentials)
        if user != WORLD_USER:
            raise InputError(f"--credentials {args.credentials} are the login {user!r}, not the world's ({WORLD_USER!r}): "
                             f"give the world's file ({WORLD_USER}.json in the run's secrets)")
        return {"user": user, "password": password}
    if args.credentials:
        raise InputError("--credentials is for --connect (an external router); as the router use "
                         "--auth-dictionary and --acl")
    out: dict = {}
    if args.auth_dictionary:
        from deploy.security import check_dictionary

        out["auth_dictionary"] = check_dictionary(args.auth_dictionary)
    if args.acl:
        out["access_control"] = load_acl(args.acl)
        check_acl_usable(out["access_control"], args.auth_dictionary, getattr(args, "tls_ca", None))
    check_fits_run(args.run, n_robots, out.get("access_control"), args.acl or "", out.get("auth_dictionary"))
    return out


def node_config_check(opts) -> None:
    """Build the world's Zenoh config once before anything starts, so that what it refuses
    (a tls/ endpoint without its certificate, an endpoint that is not one) is said at once."""
    from swarm.transport import router_config

    if opts.connect:
        from swarm.transport import check_tls_client

        check_tls_client(opts.connect, opts.tls)  # a handshake the router refuses is named
    else:
        router_config(list(opts.listen), tls=opts.tls)


_STOPPED_BY: list[int] = []
"""The signal that cancelled :func:`_run_cancellable`'s task, if one did."""


async def _run_cancellable(coro):
    loop = asyncio.get_running_loop()
    task = asyncio.ensure_future(coro)

    def stop(sig: int) -> None:
        _STOPPED_BY[:] = [sig]
        task.cancel()

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop, sig)
    return await task


def stopped_code() -> int:
    """The exit code of a node a signal stopped: 128 + the signal, as a shell reports it
    (130 after SIGINT, 143 after SIGTERM)."""
    return 128 + (_STOPPED_BY[0] if _STOPPED_BY else signal.SIGINT)


def run(args: argparse.Namespace) -> int:
    from deploy.launcher import validate_policy_specs
    from swarm.commands import console
    from swarm.commands.sim import metrics_card, trajectory_path
    from swarm.deciders import DEFAULT_NAME
    from swarm.keys import validate_run
    from swarm.world_node import EVENTS_KEPT, RunFailed, WorldNode, WorldOptions
    from worldsim.errors import check_writable, distinct_paths, write_atomically
    from worldsim.metrics import check_json_output, write_json

    setup_logging(args.log_level)
    if args.json:
        check_writable(args.json, "--json")
    npz = trajectory_path(args.trajectory)  # checked now, not after the whole run
    cfg = runtime_from_args(args, run_config_from_args(args))
    distinct_paths({"--json": args.json or None, "--trajectory": npz, "--save": getattr(args, "save", None),
                    "--tape": getattr(args, "tape", None)},
                   read_files(args, cfg))
    if args.json:
        check_json_output(args.json)
    rt = cfg.runtime
    grid = load_grid(cfg)
    validate_run(args.run)
    n = cfg.episode.n_robots
    deciders = {i: cfg.decider_for(i) for i in range(1, n) if cfg.decider_for(i)}
    # as `swarm launch` does: a policy no robot could load is refused before anyone waits for it
    validate_policy_specs({i: cfg.decider_for(i) for i in range(1, n)}, load=False)
    from swarm.commands.router import check_endpoint_flags

    check_endpoint_flags(args.listen or [], "--listen")
    check_endpoint_flags(args.connect or [], "--connect")
    if args.listen and args.connect:
        raise InputError("--listen and --connect: give one; the world runs the router and listens (--listen), or "
                         "joins an external router as a client (--connect, e.g. a swarm router)")
    auth = _auth_options(args, n)
    opts = WorldOptions(
        run=args.run, mode=rt.mode, rate=rt.rate,
        listen=tuple(args.listen or ([] if args.connect else ["tcp/127.0.0.1:7447"])),
        connect=tuple(args.connect or ()), ready_timeout=rt.ready_timeout, lost_timeout=rt.lost_timeout,
        deciders=deciders,
        tls=tls_from_args(args), trajectory=npz is not None, **auth,
    )
    node_config_check(opts)
    from dataclasses import replace

    from swarm.medium import MediumConfig

    medium = MediumConfig(latency_ticks_per_hop=rt.latency_ticks, latency_s_per_hop=rt.latency_ms / 1000.0,
                          loss=rt.loss, bitrate_bytes_per_tick=rt.bitrate)
    rec = recorder_from_args(args)
    where = f"listening on {', '.join(opts.listen)}" if opts.listen else f"joined the router at {', '.join(opts.connect)}"
    banner = (f"swarm world: run {args.run}, {n} robot{'s' if n != 1 else ''}, {rt.mode}: {where}; "
              "waiting for the robots (Ctrl-C stops)\n")
    # said once it is true: a port in use or a router that is not there ends the run first
    opts = replace(opts, medium=medium, recorder=rec, on_open=lambda: sys.stderr.write(banner))
    node = WorldNode(cfg, grid, opts)
    status, partial = 0, False
    try:
        metrics = asyncio.run(_run_cancellable(node.run()))
    except asyncio.CancelledError:
        partial, status = True, stopped_code()
        sys.stderr.write("swarm world: interrupted\n")
        metrics = node.metrics() if node.st is not None else None
    except RunFailed as exc:
        sys.stderr.write(f"swarm world: failed: {exc}\n")
        partial, status = True, 1
        metrics = node.metrics() if node.st is not None else None
    except BaseException:  # what was recorded up to here is kept (the file gets its footer)
        if rec is not None:
            rec.close()
        raise
    if metrics is not None and partial and not metrics.done_reason:
        # before the recording's summary too: it said "done_reason" blank where the JSON said why
        metrics.done_reason = "interrupted" if status > 128 else "failed"
    rec_error: Exception | None = None
    if rec is not None:
        if metrics is not None:
            rec.summary(metrics.summary())
        try:
            close_recorder(rec, args)
        except Exception as exc:  # a full disk: the metrics are still written and shown, then it is said
            rec_error = exc
    if metrics is not None:
        payload = {
            # every follower's, 'default' where none was given (its host's shipped policy, or its own --policy)
            "config": {**settings_record(cfg, {i: deciders.get(i, DEFAULT_NAME) for i in range(1, n)}),
                       "run": args.run, "mode": rt.mode, "runtime": dataclasses.asdict(rt)},
            "metrics": metrics.to_dict(),
            "partial": partial,
            "lost": [{"tick": t, "robot": r} for t, r in node.lost],
            "deadlock_moves": int(node.st.n_forced) if node.st is not None else 0,
            "stall_moves": int(node.st.n_stall_forced) if node.st is not None else 0,
            "lost_wall": node.lost_wall,
            "counters": node.all_counters(),
            # in_flight: copies that survived and were still queued (a latency) when the episode ended
            "medium": ({**node.medium.counters.as_dict(), "in_flight": node.medium.pending()}
                       if node.medium is not None else None),
            "ready_s": node.ready_s,
            "waited_s": dict(node.waited),
            "behind_s": node.behind_s,
            "episode_cpu_s": node.cpu_s,
            "episode_loop_cpu_s": node.loop_cpu_s,
            "events": node.events[-EVENTS_KEPT:],
        }
        # shown first: a file that cannot be written (a full disk) loses nothing the run computed
        console().print(metrics_card(metrics.summary(), title=f"run {args.run}" + (" (partial)" if partial else "")))
        try:
            if args.json:
                write_json(args.json, payload)
        finally:  # the trajectory is written even where the JSON was not
            if npz is not None and node.traj.pos:
                import numpy as np

                arrays = node.traj.as_arrays()
                write_atomically(npz, "--trajectory", lambda f: np.savez_compressed(f, **arrays))
    if rec_error is not None:
        raise rec_error
    return status
