"""``swarm status``: every robot of a live run — policy, tick, cell, goal, peers, counters.

Queries ``swarm/<run>/robot/*/status`` (each robot answers with a
:class:`swarm.messages.RobotStatus`) and prints a table sorted by robot id, or JSON.
The run and its endpoint come from ``runs/latest.json`` unless ``--run`` / ``--connect``
are given. This module also holds the helpers the other client commands share.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Iterator
from typing import Any

from swarm.runargs import nonempty_text, real

NAME = "status"
HELP = "list every robot of a running run"

#: counters shown in their own columns, with their headers (the rest: one name=value a line)
MAIN_COUNTERS = {"received": "recv", "sent": "sent", "dropped_malformed": "malformed"}


class ClientFailure(Exception):
    """A run-time failure of a client command: one line for the user, exit 1."""


# ---------------------------------------------------------------------------------------
# Shared by the client commands (status, policy, leader)
# ---------------------------------------------------------------------------------------


def add_target_arguments(p: argparse.ArgumentParser) -> None:
    """``--run``, ``--connect``, ``--runs-dir`` and ``--timeout``."""
    p.add_argument("--run", metavar="ID", help="run id (default: the live run in runs/latest.json)")
    p.add_argument("--connect", metavar="ENDPOINT",
                   help="the run's router, e.g. tcp/127.0.0.1:7447 (default: from runs/latest.json)")
    p.add_argument("--runs-dir", metavar="DIR", type=nonempty_text, help="runs root (default $SWARM_RUNS_DIR or ./runs)")
    p.add_argument("--timeout", type=real, default=None, metavar="S",
                   help="how long to wait for answers (seconds)")
    p.add_argument("--credentials", metavar="FILE", type=nonempty_text,
                   help='operator login, JSON {"user": ..., "password": ...} (default: the run folder\'s '
                        "secrets/operator.json when it exists; none = anonymous)")
    from swarm.runargs import add_tls_arguments

    add_tls_arguments(p, "client")


def target(args: argparse.Namespace) -> tuple[str, str]:
    """``(run, connect)`` from the flags and ``latest.json``; ClientFailure if none is live."""
    from deploy.runs import NoLiveRun, resolve_target

    try:
        return resolve_target(args.run, args.connect, args.runs_dir)
    except NoLiveRun as exc:
        raise ClientFailure(str(exc)) from None


def login_of(args: argparse.Namespace, run: str) -> tuple[str, str] | None:
    """``(user, password)`` from ``--credentials``, else from ``<runs root>/<run>/secrets/
    operator.json`` (written by ``swarm launch``), else None (an anonymous session)."""
    from deploy.runs import runs_root
    from deploy.security import load_credentials, operator_credentials_for

    path = getattr(args, "credentials", None) or operator_credentials_for(runs_root(args.runs_dir), run)
    return load_credentials(path) if path else None


def not_operator_hint(args: argparse.Namespace, run: str, what: str = "ask the robots") -> str:
    """`` (logged in as 'robot-1', who may not ...)`` when the login is neither the operator's
    nor the world's (the ACL lets both do all of it; a robot's queries go unanswered, which
    looks like a dead robot or world), else ``""``."""
    from deploy.security import OPERATOR_USER, WORLD_USER

    login = login_of(args, run)
    if not login or login[0] in (OPERATOR_USER, WORLD_USER):
        return ""
    return (f" (logged in as {login[0]!r}, who may not {what}: give the operator's credentials, "
            f"runs/{run}/secrets/operator.json)")


def tls_of(args: argparse.Namespace) -> Any:
    """The :class:`swarm.transport.Tls` of ``--tls-*``, or None."""
    from swarm.runargs import tls_from_args

    return tls_from_args(args)


def timeout_of(args: argparse.Namespace, default: float) -> float:
    from worldsim.errors import InputError

    t = default if args.timeout is None else args.timeout
    if not 0 < t <= 600:
        raise InputError(f"--timeout must be in (0, 600] seconds, got {t:g}")
    return t


@contextlib.contextmanager
def client_session(connect: str, login: tuple[str, str] | None = None, tls: Any = None,
                   timeout_s: float | None = None) -> Iterator[Any]:
    """A Zenoh client session to ``connect`` (logged in as ``login`` if given, with ``tls``
    for a tls/ router); ClientFailure when no router answers or it refuses the login.
    ``timeout_s`` bounds the handshake too (zenoh waits 10 s for a listener that never
    answers it, such as a port that is not a router's)."""
    from swarm.transport import (
        client_config,
        open_session,
        probe_tls,
        set_open_timeout,
        tls_instead_of_tcp,
    )
    from worldsim.errors import InputError

    user, password = login if login is not None else (None, None)
    cfg = client_config([connect], user=user, password=password, tls=tls)
    if timeout_s is not None:
        set_open_timeout(cfg, timeout_s)
    probe_tls(connect, tls, timeout_s or 5.0)  # a handshake that fails is named (InputError)
    with contextlib.ExitStack() as stack:
        try:
            session = stack.enter_context(open_session(cfg))
        except InputError:
            served_tls = tls_instead_of_tcp(connect)
            if served_tls:  # a wrong flag, not a run that is not there
                raise InputError(served_tls) from None
            why = (f"no zenoh router there, or it refused the login {user!r}" if login
                   else "no zenoh router there (nothing listens, or what does is not one), or its router wants a "
                        "login: pass --credentials (swarm launch "
                        "writes the operator's to runs/<run>/secrets/operator.json)")
            if connect.startswith("tls/"):
                why += ("; or the TLS handshake failed: --tls-ca must be the CA that signed its certificate, "
                        "which must name the host dialled, and a router that wants mutual TLS needs "
                        "--tls-cert and --tls-key")
            raise ClientFailure(f"no run answers at {connect}: {why}") from None
        yield session


def world_info(session: Any, run_id: str, timeout_s: float, name_others: bool = True) -> Any:
    """The run's :class:`swarm.protocol.WorldInfo` (team size, map size) from its world node;
    ClientFailure when none answers, naming (``name_others``) the runs whose world nodes do."""
    from swarm.keys import Keys
    from swarm.protocol import read_world_info
    from swarm.transport import query

    key = f"{Keys(run_id).prefix}/world/info"
    bad = ""
    for r in query(session, key, None, timeout_s=timeout_s):
        if not r.error:
            info, bad = read_world_info(r.payload)
            if info is not None:
                return info
    if bad:
        raise ClientFailure(f"the world node of run {run_id} answered on {key} with unusable info ({bad})")
    from swarm.keys import other_runs_hint
    from swarm.transport import world_runs

    others = world_runs(session, timeout_s=min(timeout_s, 1.0)) if name_others else []
    raise ClientFailure(f"no world node of run {run_id} answered on {key} within {timeout_s:g} s "
                        "(is the run still going? see `swarm status`)" + other_runs_hint(run_id, others))


def fail(command: str, exc: ClientFailure) -> int:
    sys.stderr.write(f"swarm {command}: error: {exc}\n")
    return 1


# ---------------------------------------------------------------------------------------
# swarm status
# ---------------------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_target_arguments(p)
    p.add_argument("--json", action="store_true", help="print the statuses as JSON")


def fetch_statuses(session: Any, run: str, timeout_s: float) -> tuple[list[Any], list[str], list[int]]:
    """Every robot's :class:`RobotStatus` (sorted by id), one line per bad reply, and the ids
    of the robots whose reply was bad (from the key it came on)."""
    import re

    from swarm.keys import Keys
    from swarm.messages import MessageError, RobotStatus, decode
    from swarm.transport import query

    statuses: dict[int, Any] = {}
    problems: list[str] = []
    bad: set[int] = set()
    for reply in query(session, Keys(run).robot_wildcard("status"), timeout_s=timeout_s):
        if reply.error:
            if reply.payload == b"Timeout":  # zenoh's own: a robot took the query and did not answer in time
                continue
            problems.append(f"error reply: {reply.payload.decode('utf-8', 'replace')[:200]}")
            continue
        try:
            st = decode(reply.payload, RobotStatus)
        except MessageError as exc:
            problems.append(f"malformed reply on {reply.key}: {exc}")
            m = re.search(r"/robot/(\d+)/status$", reply.key)
            if m:
                bad.add(int(m.group(1)))
            continue
        statuses[st.robot] = st
    return [statuses[k] for k in sorted(statuses)], problems, sorted(bad - set(statuses))


def _cell(row: int, col: int) -> list[int] | None:
    return [row, col] if row >= 0 and col >= 0 else None


def status_dict(st: Any) -> dict[str, Any]:
    """``pose`` and ``goal`` are ``[row, col]``, or None before the first observation or
    decision; ``path_left`` is -1 before the first observation."""
    return {"robot": st.robot, "policy_kind": st.policy_kind, "policy_path": st.policy_path,
            "tick": st.tick, "pose": _cell(st.row, st.col), "goal": _cell(st.goal_row, st.goal_col),
            "path_left": st.path_left, "peers": [list(p) for p in st.peers], "counters": dict(st.counters)}


def _cell_text(row: int, col: int) -> str:
    return f"{row},{col}" if row >= 0 and col >= 0 else "-"


def team_size(session: Any, run_id: str, timeout_s: float) -> int | None:
    """The run's team size from its world node, or None when the world does not answer (its
    error, and the wildcard query that names other runs in it, go unused)."""
    try:
        return int(json.loads(world_info(session, run_id, timeout_s, name_others=False).episode)["n_robots"])
    except (ClientFailure, KeyError, TypeError, ValueError):
        return None


NO_ANSWER = "no answer (dead, hung, or not joined yet)"
BAD_REPLY = "bad reply (see above)"


def status_table(run: str, statuses: list[Any], missing: list[int] = (), bad: list[int] = ()):
    """One row per robot that answered, a "no answer" row for each of ``missing`` and a "bad
    reply" row for each of ``bad``."""
    from rich.table import Table

    total = len(statuses) + len(missing) + len(bad)
    title = (f"run {run}: {total} robot(s)" if total == len(statuses)
             else f"run {run}: {len(statuses) + len(bad)} of {total} robot(s) answered"
             + (f", {len(bad)} with a bad reply" if bad else ""))
    t = Table(title=title)
    t.add_column("id", justify="right")
    t.add_column("policy", overflow="fold")
    t.add_column("tick", justify="right")
    t.add_column("cell", justify="right")
    t.add_column("goal", justify="right")
    t.add_column("moves left", justify="right")
    t.add_column("peers", overflow="fold")  # ids, "(h)" after a peer h > 1 hops away
    for head in MAIN_COUNTERS.values():
        t.add_column(head, justify="right")
    t.add_column("other counters", overflow="fold")
    rows = []
    for st in statuses:
        policy = st.policy_kind + (f" {st.policy_path}" if st.policy_path else "")
        peers = " ".join(str(p) if h <= 1 else f"{p}({h})" for p, h in st.peers) or "-"
        others = "\n".join(f"{k}={v}" for k, v in sorted(st.counters.items()) if k not in MAIN_COUNTERS)
        rows.append((st.robot, [str(st.robot), policy, str(st.tick) if st.tick >= 0 else "-", _cell_text(st.row, st.col),
                                _cell_text(st.goal_row, st.goal_col), str(st.path_left) if st.path_left >= 0 else "-",
                                peers, *(str(st.counters.get(n, 0)) for n in MAIN_COUNTERS), others or "-"]))
    for rid, what in [(r, NO_ANSWER) for r in missing] + [(r, BAD_REPLY) for r in bad]:
        rows.append((rid, [str(rid), what, *("-" for _ in range(5)), *("-" for _ in MAIN_COUNTERS), "-"]))
    for _, cells in sorted(rows, key=lambda r: r[0]):  # in id order, those that did not answer among them
        t.add_row(*cells)
    return t


def run(args: argparse.Namespace) -> int:
    from swarm.commands import console
    from swarm.keys import other_runs_hint
    from swarm.transport import world_runs

    timeout_s = timeout_of(args, 2.0)
    try:
        run_id, connect = target(args)
        with client_session(connect, login_of(args, run_id), tls_of(args), timeout_s) as session:
            statuses, problems, bad = fetch_statuses(session, run_id, timeout_s)
            # the world's team size names the robots that answer nothing; with none answering,
            # a world that answers still makes a table (a run starting up, or all its robots gone)
            n = team_size(session, run_id, min(timeout_s, 2.0))
            # nothing of this run answers: is another run going on here (a mistyped --run)?
            others = world_runs(session, timeout_s=min(timeout_s, 1.0)) if not statuses and not bad and n is None else []
        if not statuses and not bad:
            # a login that may not ask the robots hears from the world only: its robots are not dead
            hint = not_operator_hint(args, run_id)
            if n is None or hint:
                raise ClientFailure(f"no robot of run {run_id} answered at {connect} within {timeout_s:g} s{hint}"
                                    + other_runs_hint(run_id, others))
    except ClientFailure as exc:
        return fail(NAME, exc)
    # a robot that died (or has not joined) answers nothing: the world's team size names it
    missing = sorted(set(range(n)) - {s.robot for s in statuses} - set(bad)) if n is not None else []
    for p in problems:
        sys.stderr.write(f"swarm status: {p}\n")
    if n is None:
        sys.stderr.write(f"swarm status: note: the world node of run {run_id} did not answer, so robots that "
                         "answer nothing are not listed\n")
    if args.json:
        print(json.dumps({"run": run_id, "connect": connect, "team": n,
                          "robots": [status_dict(s) for s in statuses], "missing": missing, "bad_reply": bad},
                         indent=2))
    else:
        console().print(status_table(run_id, statuses, missing, bad))  # piped: as wide as it needs
    return 0
