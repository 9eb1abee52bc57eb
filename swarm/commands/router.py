"""``swarm router``: a standalone Zenoh router (for runs that span several hosts).

Runs until SIGTERM (says "stopped", exits 0: a service manager's stop) or Ctrl-C ("interrupted",
130), then closes the router. Prints one
``listening on <endpoint>`` line per endpoint on stdout once it accepts connections.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from types import FrameType

from swarm.runargs import integer, nonempty_path

NAME = "router"
HELP = "run a standalone Zenoh router (multi-host)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable (default tcp/0.0.0.0:7447)",
    )
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another router to connect to, repeatable",
    )
    parser.add_argument(
        "--lease-ms",
        type=integer,
        default=2000,
        help="link lease: a hung client is declared dead after this long (default 2000)",
    )
    parser.add_argument(
        "--auth-dictionary",
        type=nonempty_path,
        metavar="FILE",
        help="usrpwd dictionary file (lines user:password); clients must authenticate",
    )
    parser.add_argument(
        "--acl",
        type=nonempty_path,
        metavar="FILE",
        help="JSON file with zenoh's access_control section",
    )
    from swarm.runargs import add_tls_arguments

    add_tls_arguments(parser, "router")


MESH_QUIET_S = 5.0
"""How long a router's --connect may go unanswered before it says so."""


def _say_mesh(router, connect: list[str], meshed: bool | None, waited_s: float) -> bool | None:
    """Say on stderr when the routers of ``--connect`` are first out of reach (after
    MESH_QUIET_S: zenoh keeps retrying without a word), reached, or lost again."""
    try:
        now = bool(list(router.session.info.routers_zid()))
    except Exception:  # a session closing under us: nothing to say
        return meshed
    if now and meshed is not True:
        sys.stderr.write(f"swarm router: meshed with the router at {', '.join(connect)}\n")
        return True
    if not now and (meshed is True or (meshed is None and waited_s > MESH_QUIET_S)):
        sys.stderr.write(f"swarm router: no router answers at {', '.join(connect)} (--connect); still trying. A router "
                         "with --auth-dictionary takes no other router (swarm router has no login of its own)\n")
        return False
    return meshed


def check_endpoint_flags(endpoints, flag: str) -> None:
    """Refuse an endpoint given twice (the second listen would say the address is in use) and
    port 0: to listen there picks a port that no robot is told (the router cannot say which),
    and nothing listens there to connect to."""
    from swarm.transport import endpoint_port
    from worldsim.errors import InputError

    seen = set()
    for e in endpoints:
        if e in seen:
            raise InputError(f"{flag} {e} is given twice; give each endpoint once")
        if (port := endpoint_port(e)) is not None and port[0] == 0:
            what = ("would listen on a port the system picks and no robot is told" if flag == "--listen"
                    else "names no port anything listens on")
            raise InputError(f"{flag} {e}: port 0 {what}; give the port, e.g. {e[:port[1]]}7447{e[port[2]:]}")
        seen.add(e)


def run(args: argparse.Namespace) -> int:
    from swarm.runargs import tls_from_args
    from swarm.transport import Router

    listen = args.listen or ["tcp/0.0.0.0:7447"]
    from deploy.security import check_acl_usable, load_acl
    from worldsim.errors import InputError

    if args.lease_ms < 100:
        raise InputError(f"--lease-ms {args.lease_ms}: use 100 or more (milliseconds)")
    check_endpoint_flags(listen, "--listen")
    check_endpoint_flags(args.connect, "--connect")
    acl = load_acl(args.acl) if args.acl is not None else None
    check_acl_usable(acl, args.auth_dictionary, args.tls_ca)
    if args.auth_dictionary is not None:
        from deploy.security import check_dictionary

        check_dictionary(args.auth_dictionary)
    stop = threading.Event()
    got: list[int] = []

    def _on_signal(signum: int, frame: FrameType | None) -> None:
        got.append(signum)
        stop.set()

    previous = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        with Router(
            listen,
            connect=args.connect,
            lease_ms=args.lease_ms,
            dictionary_file=args.auth_dictionary,
            access_control=acl,
            tls=tls_from_args(args),
        ) as router:
            for endpoint in listen:
                print(f"listening on {endpoint}", flush=True)
            meshed, since = None, time.monotonic()
            while not stop.wait(0.2):
                if args.connect:
                    meshed = _say_mesh(router, args.connect, meshed, time.monotonic() - since)
        # SIGTERM is how a service manager stops it: a clean end. Ctrl-C, as every command's
        if got and got[0] == signal.SIGINT:
            sys.stderr.write("swarm router: interrupted\n")
            return 130
        sys.stderr.write("swarm router: stopped\n")
        return 0
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
