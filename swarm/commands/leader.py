"""``swarm leader goto X Y``: send the leader to cell (row Y, column X).

Sends a :class:`swarm.messages.LeaderGoto` to ``swarm/<run>/world/control`` as a query, and
prints the world's answer (an :class:`~swarm.messages.Ack`): when the goal is taken, whether
the leader can reach it (an obstacle cell or one no free path leads to: it stops as near as it
can), and the goal it replaces, one the leader had not reached. The world logs when the leader is
done with it. The world's ``world/info`` gives the map's size first, so a cell outside the map is refused
here. Exit 0 when the world took it, 1 when no world answers, 2 for bad coordinates.
"""

from __future__ import annotations

import argparse
import sys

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
from worldsim.errors import InputError

NAME = "leader"
HELP = "send a human goal to the leader"


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    g = sub.add_parser("goto", help="send the leader to cell (x=column, y=row)",
                       description="send the leader to cell (x=column, y=row)")
    g.add_argument("x", metavar="X", help="column, an int >= 0")
    g.add_argument("y", metavar="Y", help="row, an int >= 0")
    add_target_arguments(g)


def parse_coord(name: str, text: str) -> int:
    from swarm.messages import INT31
    from worldsim.errors import plain_int

    v = plain_int(text)  # int(text, 10) took '1_2' as 12
    if v is None:
        raise InputError(f"{name}={text!r} is not a plain decimal integer; give cell indices in digits 0-9, "
                         "e.g. `leader goto 12 30`")
    if not 0 <= v <= INT31:
        raise InputError(f"{name}={v} is not a cell index: give an int in [0, {INT31}] inside the map")
    return v


def run(args: argparse.Namespace) -> int:
    from swarm.keys import Keys
    from swarm.messages import Ack, LeaderGoto, MessageError, decode, encode
    from swarm.transport import query

    x, y = parse_coord("X", args.x), parse_coord("Y", args.y)
    timeout_s = timeout_of(args, 2.0)
    payload = encode(LeaderGoto(x=x, y=y))
    try:
        run_id, connect = target(args)
        key = Keys(run_id).control
        with client_session(connect, login_of(args, run_id), tls_of(args), timeout_s) as session:
            info = world_info(session, run_id, timeout_s)
            if not (x < info.width and y < info.height):
                raise InputError(f"cell x={x} y={y} is outside run {run_id}'s map of {info.width} columns x "
                                 f"{info.height} rows; give x < {info.width} and y < {info.height}")
            replies = query(session, key, payload, timeout_s=timeout_s)
        if not replies:
            raise ClientFailure(f"no world node of run {run_id} answered on {key} at {connect} within {timeout_s:g} s"
                                + not_operator_hint(args, run_id, "command the leader"))
        if replies[0].error:
            raise ClientFailure(f"the world refused: {replies[0].payload.decode('utf-8', 'replace')[:300]}")
        try:
            ack = decode(replies[0].payload, Ack)
        except MessageError as exc:
            raise ClientFailure(f"the world sent a malformed reply: {exc}") from None
    except ClientFailure as exc:
        return fail(f"{NAME} {args.action}", exc)
    if not ack.ok:
        sys.stderr.write(f"swarm leader goto: the world refused the goto: {ack.detail or 'no detail'}\n")
        return 1
    print(f"leader of run {run_id}: {ack.detail}")
    return 0
