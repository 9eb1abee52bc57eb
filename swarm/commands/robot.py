"""``swarm robot``: one robot node (its own process, its own asyncio loop and policy)."""

from __future__ import annotations

import argparse
import asyncio
import os
import sys

from swarm.commands.world import _run_cancellable, setup_logging, stopped_code
from swarm.runargs import (
    add_recording_arguments,
    add_tls_arguments,
    close_recorder,
    decider_text,
    integer,
    nonempty_text,
    read_files,
    recorder_from_args,
    seconds,
    tls_from_args,
)
from worldsim.errors import InputError

NAME = "robot"
HELP = "run one robot node"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--id", type=integer, required=True, help="robot id (0 is the leader)")
    p.add_argument("--policy", type=decider_text("--policy", "the run's decider"), metavar="NAME|FILE", help="decider: a baseline name, a .pt/.onnx policy or default (the shipped policy); left out: the run's")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="the router (default tcp/127.0.0.1:7447)")
    p.add_argument("--run", default="demo", help="run id (default demo)")
    p.add_argument("--credentials", metavar="FILE", default=None, type=nonempty_text,
                   help='login on the router, JSON {"user": "robot-K", "password": ...} (default $SWARM_CREDENTIALS; none = anonymous)')
    add_tls_arguments(p, "client")
    p.add_argument("--join-timeout", type=seconds, default=30.0, metavar="S",
                   help="seconds to wait for the router and the world node (default 30)")
    add_recording_arguments(p, "this robot's belief, path and decisions")
    p.add_argument("--log-level", default="WARNING", metavar="LEVEL",
                   help="DEBUG, INFO, WARNING or ERROR (default WARNING); INFO logs joins, losses and each decision count")


def run(args: argparse.Namespace) -> int:
    from deploy.security import ENV_CREDENTIALS, check_robot_login, load_credentials
    from swarm.deciders import is_policy_path, resolve_decider, split_spec
    from swarm.keys import validate_run
    from swarm.robot_node import RobotNode, RobotOptions
    from swarm.transport import validate_endpoint
    from worldsim.errors import distinct_paths

    setup_logging(args.log_level)
    validate_run(args.run)
    from swarm.messages import MAX_ROBOT_ID

    if not 0 <= args.id <= MAX_ROBOT_ID:
        raise InputError(f"--id must be a robot id in [0, {MAX_ROBOT_ID}], got {args.id}")
    if args.id == 0 and args.policy:  # as swarm launch and swarm policy set refuse it
        raise InputError("--policy for robot 0, but robot 0 is the leader: it explores greedily and runs no policy; "
                         "give it to a follower (--id 1 or more)")
    cred_file = args.credentials or os.environ.get(ENV_CREDENTIALS) or None
    policy = split_spec(args.policy or "")[1]
    distinct_paths({"--save": getattr(args, "save", None), "--tape": getattr(args, "tape", None)},
                   {**read_files(args), f"${ENV_CREDENTIALS}": cred_file,
                    "--policy": policy if is_policy_path(policy) else None})
    decider = resolve_decider(args.policy) if args.policy else None  # fail fast, before joining
    connect = tuple(validate_endpoint(e) for e in (args.connect or ["tcp/127.0.0.1:7447"]))
    from swarm.commands.router import check_endpoint_flags

    check_endpoint_flags(connect, "--connect")
    user = password = None
    if cred_file:
        try:
            user, password = load_credentials(cred_file)
        except InputError as exc:  # say where the name came from when it was not a flag
            raise (exc if args.credentials else InputError(f"${ENV_CREDENTIALS}: {exc}")) from None
        check_robot_login(user, args.id)
    rec = recorder_from_args(args, args.id)
    tls = tls_from_args(args)
    # checked against the endpoints before the policy loads and the recorder starts, flags or
    # none (a tls/ router whose certificate this host's roots do not trust, a router that wants
    # mutual TLS): a refused handshake is said at once, not blamed on the login after --join-timeout
    from swarm.transport import check_tls_client

    check_tls_client(connect, tls)
    node = RobotNode(RobotOptions(robot=args.id, run=args.run, connect=connect, policy=args.policy or "", decider=decider,
                                  join_timeout=args.join_timeout, recorder=rec, user=user, password=password, tls=tls))
    try:
        return asyncio.run(_run_cancellable(node.run()))
    except InputError as exc:
        if user is not None and f"this login {user!r}" in str(exc):
            raise InputError(str(exc).replace(f"this login {user!r}", f"the login {user!r} of {cred_file}", 1)) from None
        raise
    except asyncio.CancelledError:
        sys.stderr.write(f"swarm robot {args.id}: interrupted\n")
        return stopped_code()
    finally:
        if rec is not None:
            close_recorder(rec, args)
