"""``swarm policy set --robot K PATH``: swap one robot's policy while the run goes on.

Sends a :class:`swarm.messages.PolicySwap` query to ``swarm/<run>/robot/<K>/policy`` and
prints the robot's :class:`swarm.messages.Ack`. Exit 0 if the robot accepted it, 1 if it
refused or did not answer, 2 for bad input — checked before anything is sent: a policy file
that does not exist or does not load here, an unknown baseline name, a robot that is not in
the run's team (``world/info``), or the leader, which runs no policy. A policy file is sent as
an absolute path; the robot loads it from the same file system.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from swarm.commands.status import (
    ClientFailure,
    add_target_arguments,
    client_session,
    fail,
    login_of,
    not_operator_hint,
    target,
    timeout_of,
    tls_of,
    world_info,
)
from swarm.runargs import integer, path_text
from worldsim.errors import InputError

NAME = "policy"
HELP = "live policy operations (swap a robot's policy)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    s = sub.add_parser("set", help="load a policy file (or a baseline) on one robot",
                       description="load a policy file (or a baseline) on one robot")
    s.add_argument("--robot", type=integer, required=True, metavar="K", help="robot id")
    s.add_argument("path", metavar="PATH", type=path_text, help="a policy .onnx/.pt file, a baseline name, or default (the shipped policy, "
                   "as the robot's host has it)")
    add_target_arguments(s)


def policy_spec(path: str) -> str:
    """What to send for ``path``: a policy file's absolute path (it must exist here), or a
    baseline name / ``shield:`` spec that :func:`swarm.deciders.resolve_decider` knows."""
    from swarm.deciders import is_policy_path, resolve_decider, split_spec

    if not path.strip():  # spaces too: the robot took them for the shipped policy
        raise InputError("PATH is empty: give a policy .onnx/.pt file or a baseline name")
    shielded, bare = split_spec(path)  # InputError for 'shield:' twice or around nothing
    prefix = "shield:" if shielded else ""
    looks_like_file = is_policy_path(bare) or "/" in bare or Path(bare).suffix != ""
    if looks_like_file:
        p = Path(bare)
        if p.is_dir():
            raise InputError(f"policy file '{bare}' is a folder; pass the .onnx or .pt file in it")
        if p.exists() and not p.is_file():
            raise InputError(f"policy file '{bare}' is not a regular file (a device or a pipe); pass a .onnx or .pt file")
        if not p.is_file():
            from policy.inference import shipped_hint

            raise InputError(f"policy file '{bare}' not found{shipped_hint(bare)}")
        if not is_policy_path(bare):
            raise InputError(f"policy file '{bare}' is not a .onnx, .pt or .pth file")
        spec = prefix + str(p.resolve())
        resolve_decider(spec)  # InputError for a file that does not load: the robot would refuse it
        return spec
    resolve_decider(path)  # InputError for an unknown baseline name
    return path


def run(args: argparse.Namespace) -> int:
    from swarm.keys import Keys, validate_robot_id
    from swarm.messages import Ack, MessageError, PolicySwap, decode, encode
    from swarm.transport import query

    validate_robot_id(args.robot)
    spec = policy_spec(args.path)
    timeout_s = timeout_of(args, 10.0)
    try:
        run_id, connect = target(args)
        key = Keys(run_id).policy(args.robot)
        with client_session(connect, login_of(args, run_id), tls_of(args), timeout_s) as session:
            n = json.loads(world_info(session, run_id, min(timeout_s, 5.0)).episode)["n_robots"]
            if not 0 <= args.robot < n:
                raise InputError(f"robot {args.robot} is not in run {run_id}'s team (robots 0..{n - 1})")
            if args.robot == 0:
                raise InputError("robot 0 is the leader: it explores greedily and runs no policy; pick a follower 1.."
                                 f"{n - 1}")
            t0 = time.monotonic()
            replies = query(session, key, encode(PolicySwap(path=spec)), timeout_s=timeout_s)
            waited = time.monotonic() - t0
        timed_out = bool(replies) and all(r.error and r.payload == b"Timeout" for r in replies)  # zenoh's own
        if timed_out or not replies:
            hint = not_operator_hint(args, run_id, "swap policies")
            if hint:  # the ACL drops its query: the robot looks dead, but need not be
                raise ClientFailure(f"robot {args.robot} of run {run_id} did not answer on {key}{hint}")
            # a query no robot serves ends at once; one that a robot took but did not answer, at the timeout
            raise ClientFailure(
                f"robot {args.robot} of run {run_id} is not running (nothing serves {key}: it died or has not "
                "joined; see `swarm status`)" if not timed_out and waited < 0.5 * timeout_s else
                f"robot {args.robot} of run {run_id} did not answer on {key} within {timeout_s:g} s "
                "(is it stuck? see `swarm status`)")
        reply = replies[0]
        if reply.error:
            raise ClientFailure(f"robot {args.robot} refused: {reply.payload.decode('utf-8', 'replace')[:300]}")
        try:
            ack = decode(reply.payload, Ack)
        except MessageError as exc:
            raise ClientFailure(f"robot {args.robot} sent a malformed reply: {exc}") from None
    except ClientFailure as exc:
        return fail(f"{NAME} {args.action}", exc)
    if ack.ok:
        print(ack.detail or f"robot {args.robot}: policy loaded")
        from swarm.deciders import is_policy_path

        if is_policy_path(spec.strip()) and not spec.strip().startswith("shield:"):
            sys.stderr.write(f"swarm policy set: note: robot {args.robot} now runs {spec} without the connectivity shield; "
                             f"give shield:{spec} to keep it\n")
        return 0
    sys.stderr.write(f"swarm policy set: robot {args.robot} refused: {ack.detail or 'no detail'}\n")
    return 1
