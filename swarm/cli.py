"""The ``swarm`` command line: a thin dispatcher over ``swarm.commands.*``.

Bad input anywhere below raises :class:`worldsim.errors.InputError`; it becomes one line on
stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import importlib.util
import os
import sys

# (command, module, one-line help). Modules are imported lazily.
COMMANDS: list[tuple[str, str, str]] = [
    ("sim", "swarm.commands.sim", "run one in-process episode and print its metrics"),
    ("maps", "swarm.commands.maps", "list map generators and write PNG previews"),
    ("bench", "swarm.commands.bench", "run benchmarks and write results to a file"),
    ("launch", "swarm.commands.launch", "start a world node and N robot processes"),
    ("world", "swarm.commands.world", "run the world node (simulator + radio medium)"),
    ("robot", "swarm.commands.robot", "run one robot node"),
    ("router", "swarm.commands.router", "run a standalone Zenoh router (multi-host)"),
    ("status", "swarm.commands.status", "list every robot of a running run"),
    ("policy", "swarm.commands.policy", "live policy operations (swap a robot's policy)"),
    ("leader", "swarm.commands.leader", "send a human goal to the leader"),
    ("train", "swarm.commands.train", "train a follower policy"),
    ("eval", "swarm.commands.eval", "evaluate a policy on a map set"),
    ("export", "swarm.commands.export", "export a torch checkpoint to ONNX"),
    ("view", "swarm.commands.view", "open a saved .rrd recording"),
]


NODE_COMMANDS = frozenset({"robot", "world", "launch"})
"""Commands that run runtime nodes (``launch``: its children inherit the environment)."""
ONE_THREAD_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
"""Thread pools a node's numerical libraries would otherwise size to the host's cores."""


def one_thread_per_node(command: str | None) -> None:
    """Run a node's numerical libraries on one thread, unless the environment says otherwise.

    A run puts a world and N robots on one host, and their work is one chain of messages:
    OpenBLAS starts a thread per core at numpy's import (0.05 s of CPU per process here) and
    OpenMP's idle threads spin, so N pools only take cores from the process whose turn it
    is. Must run before numpy (or torch) is imported; a value already set is kept."""
    if command in NODE_COMMANDS:
        for name in ONE_THREAD_ENV:
            os.environ.setdefault(name, "1")


OWN_SIGTERM = NODE_COMMANDS | {"router", "view", "status", "policy", "leader"}
"""Commands that act on SIGTERM in their own way (a node's exit 143, the router's "stopped"),
or that it ends at once as before (the clients of a live run wait in a blocking Zenoh call,
which a handler would wait out, up to their --timeout); every other one takes it as Ctrl-C:
"interrupted", what it had done kept, 130."""


PARENT_ENV = "SWARM_PARENT_PID"
"""Set by ``swarm launch`` for its children: the pid whose death must end them."""


def die_with_parent() -> None:
    """A node started by ``swarm launch`` gets SIGTERM when the launcher dies, even by SIGKILL
    (Linux ``PR_SET_PDEATHSIG``), so no world or robot outlives it. Nothing elsewhere."""
    want = os.environ.pop(PARENT_ENV, "")
    if not (want.isascii() and want.isdigit()) or not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM))  # 1 = PR_SET_PDEATHSIG
    if os.getppid() != int(want):  # the launcher died before the prctl took
        os.kill(os.getpid(), signal.SIGTERM)


class _Parser(argparse.ArgumentParser):
    """argparse that exits 2 with one line (argparse already uses 2; keep it one line)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"{self.prog}: error: {message} (see --help)\n")
        raise SystemExit(2)


def _available() -> list[tuple[str, str, str]]:
    out = []
    for name, mod, help_ in COMMANDS:
        spec = importlib.util.find_spec(mod)
        if spec is not None:
            out.append((name, mod, help_))
    return out


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = _Parser(prog="swarm", description="Connectivity-keeping multi-robot exploration.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    parser.commands = {}  # type: ignore[attr-defined]  # name -> its parser, for its own errors
    for name, mod, help_ in _available():
        p = sub.add_parser(name, help=help_, description=help_)
        parser.commands[name] = p  # type: ignore[attr-defined]
        if only is None or only == name:
            module = importlib.import_module(mod)
            module.add_arguments(p)
            p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    first = next((a for a in argv if not a.startswith("-")), None)
    names = {n for n, _, _ in COMMANDS}
    one_thread_per_node(first)
    if first in ("robot", "world"):
        die_with_parent()
    try:  # importing the command's module takes a while (numpy, zenoh): a Ctrl-C may come meanwhile
        parser = build_parser(only=first if first in names else None)
        args, extra = parser.parse_known_args(argv)
    except BaseException as exc:
        if not isinstance(exc, KeyboardInterrupt) and not (isinstance(exc, Exception) and _interrupt_inside(exc)):
            raise
        sys.stderr.write(f"swarm{' ' + first if first in names else ''}: interrupted\n")
        return 130
    if extra:  # named by the command they were given to: "swarm launch: error: ...", "swarm leader goto: ..."
        _owner_of(parser, argv, args, extra[0]).error(f"unrecognized arguments: {' '.join(extra)}")
    if getattr(args, "_module", None) is None:
        parser.print_help()
        return 2
    # named as argparse names it: "swarm leader goto: error: ...", "swarm train mcts: interrupted"
    sub = next((getattr(args, k) for k in ("action", "train_command", "bench") if getattr(args, k, None)), None)
    name = f"{args.command} {sub}" if sub else args.command
    if args.command in OWN_SIGTERM:
        return _run_command(args, name)
    import signal
    import threading

    from worldsim.pools import noting_ctrl_c, restore_sigterm, sigterm_as_ctrl_c

    previous = sigterm_as_ctrl_c()  # a scheduler's or timeout's stop keeps what Ctrl-C keeps (eval's rows, a round)
    # Ctrl-C counted, so that an error a library raised in place of it is taken for it too (on
    # the main thread only, as sigterm_as_ctrl_c: elsewhere a handler cannot be set)
    own_int = (threading.current_thread() is threading.main_thread()
               and signal.getsignal(signal.SIGINT) is signal.default_int_handler)
    if own_int:
        signal.signal(signal.SIGINT, noting_ctrl_c)
    try:
        return _run_command(args, name)
    finally:
        if own_int:
            signal.signal(signal.SIGINT, signal.default_int_handler)
        restore_sigterm(previous)


def _owner_of(parser: argparse.ArgumentParser, argv: list[str], args: argparse.Namespace,
              first: str) -> argparse.ArgumentParser:
    """The innermost (sub)command parser whose name comes before ``first`` (an argument no
    parser took) in ``argv``: ``swarm leader goto 1 2 3`` is leader goto's error, not leader's."""
    owner, rest = parser, argv
    while True:
        sub = next((a for a in owner._actions if isinstance(a, argparse._SubParsersAction)), None)
        name = getattr(args, sub.dest, None) if sub is not None else None
        if name not in rest or first not in rest[rest.index(name) + 1:]:
            return owner
        owner, rest = sub.choices[name], rest[rest.index(name) + 1:]


def _run_command(args, name: str) -> int:
    """The command's ``run``, its errors and interrupts turned into one line and an exit code."""
    from worldsim.errors import InputError
    from worldsim.pools import interrupt_count

    since = interrupt_count()
    try:
        return int(args._module.run(args) or 0)
    except InputError as exc:
        sys.stderr.write(f"swarm {name}: error: {exc}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write(f"swarm {name}: interrupted\n")
        return 130
    except BrokenPipeError:
        if not _stdout_gone():
            raise
        return 141  # as a shell reports a command ended by SIGPIPE (`swarm maps | true`)
    except OSError as exc:  # a path argument the file system refuses as a name (too long), a full disk
        from worldsim.errors import disk_full, name_refused

        why = name_refused(exc) or disk_full(exc, _resume_hint(args))
        if why is not None and not _interrupt_inside(exc, since):
            sys.stderr.write(f"swarm {name}: error: {why}\n")
            return 2
        if not _interrupt_inside(exc, since):  # as the clause below: an OSError raised while Ctrl-C was handled
            raise
        sys.stderr.write(f"swarm {name}: interrupted\n")
        return 130
    except Exception as exc:
        from worldsim.errors import disk_full

        why = disk_full(exc, _resume_hint(args))  # raised from a full disk's OSError
        if why is not None and not _interrupt_inside(exc, since):
            sys.stderr.write(f"swarm {name}: error: {why}\n")
            return 2
        if not _interrupt_inside(exc, since):
            raise
        sys.stderr.write(f"swarm {name}: interrupted\n")
        return 130


def _resume_hint(args) -> str:
    """What 'run it again' means for a training run: its rounds written so far are kept."""
    return " with --resume (the rounds written so far are kept)" if getattr(args, "command", None) == "train" else ""


def _stdout_gone() -> bool:
    """Whether the reader of our stdout has gone (a ``BrokenPipeError`` may also come from a
    child's pipe or a socket, which is not ours to hide): a pipe without a reader polls as
    an error. If so, stdout is pointed at /dev/null, so that the interpreter's last flush
    does not fail again on the way out."""
    import os
    import select

    try:
        fd = sys.stdout.fileno()
        poller = select.poll()
        poller.register(fd, select.POLLOUT)
        gone = any(ev & select.POLLERR for _, ev in poller.poll(0))
    except (AttributeError, OSError, ValueError):  # no poll here, or stdout is no file
        return False
    if gone:
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, fd)
        os.close(null)
    return gone


def _interrupt_inside(exc: BaseException, since: int | None = None) -> bool:
    """Whether a Ctrl-C is what ``exc`` was raised from (:func:`worldsim.pools.raised_by_interrupt`):
    a library that was importing or loading when it came may turn it into its own error
    (onnxruntime: an ImportError), or raise its own with no trace of it (numpy), which a
    Ctrl-C counted since the mark ``since`` tells."""
    from worldsim.pools import raised_by_interrupt

    return raised_by_interrupt(exc, since)


if __name__ == "__main__":
    raise SystemExit(main())
