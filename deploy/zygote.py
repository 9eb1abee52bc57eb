"""A preloaded process that forks robot nodes, so that N robots on one host start in a blink.

A robot started as a command spends 0.45-0.6 s of CPU (on a 2-core host) before it can join,
most of it importing numpy, OpenCV, Zenoh and the decision code; N robots started together
there take N x that / 2 before the last is ready. ``swarm launch`` instead starts one *zygote*
(as Android does for its apps) while the world node starts: it imports all of that once, then
forks each robot, which only has to open its session and join (0.06-0.07 s of CPU with a
baseline decider; 0.15-0.19 s with an ONNX policy, which imports onnxruntime;
``bench/bench_runtime.py``).

A forked robot is a process like any other: its own PID, session, log, environment and
policy, and it runs ``swarm robot`` as the command line would (``swarm.cli.main``); only what
the interpreter read from its environment as it started (``PYTHONPATH``, ``PYTHONHASHSEED``)
and what the preloaded modules read when imported are the zygote's.
It is the launcher's own child: the launcher makes itself a *child subreaper* while it
spawns (Linux ``PR_SET_CHILD_SUBREAPER``), and the zygote double-forks, so each robot is
adopted by the launcher, which waits for it by PID (:class:`ForkedProcess`) and whose death
still ends it (``swarm.cli.die_with_parent``). Elsewhere than Linux, or if the zygote fails,
the launcher starts robots as separate commands.

Fork safety: the zygote forks only while it is the one thread of its process (checked before
every fork), and it preloads nothing that starts a thread on import (onnxruntime does: a
robot with an ONNX policy imports it after the fork), nor opens any session.

Protocol on the zygote's stdin/stdout, one JSON object per line: it says
``{"ready": pid}`` once preloaded; each request ``{"argv": [...], "log": path, "env": {...},
"cwd": dir}`` gets ``{"pid": robot_pid}`` or ``{"error": text}``. The launcher checks that
each robot is its child before it counts it started; a request the zygote did not answer
leaves no process behind (:meth:`Zygote.spawn`).
"""

from __future__ import annotations

import atexit
import contextlib
import json
import logging
import os
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from typing import IO, Any

from swarm.cli import ONE_THREAD_ENV

log = logging.getLogger(__name__)

PRELOAD = (
    "numpy", "cv2", "msgpack", "zenoh", "swarm.cli", "swarm.commands.robot", "swarm.robot_node",
    "swarm.deciders", "worldsim.baselines", "worldsim.decision", "policy.inference", "deploy.security",
)
"""What a robot imports before it is ready, minus what starts threads when imported."""

PR_SET_NAME = 15
PR_SET_CHILD_SUBREAPER = 36
PR_GET_CHILD_SUBREAPER = 37
ADOPT_TIMEOUT_S = 5.0
SPAWN_TIMEOUT_S = 15.0
"""How long a fork may take to be answered (milliseconds, normally)."""


class ZygoteError(RuntimeError):
    """The zygote could not start or fork (the caller starts the process the usual way)."""


# ---------------------------------------------------------------------------------------
# The launcher's side
# ---------------------------------------------------------------------------------------


def _libc():
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


def _subreaper() -> int | None:
    """This process's PR_CHILD_SUBREAPER flag (0 or 1); None where it cannot be read."""
    libc = _libc()
    if libc is None:
        return None
    import ctypes

    flag = ctypes.c_int(0)
    try:
        ok = libc.prctl(PR_GET_CHILD_SUBREAPER, ctypes.byref(flag), 0, 0, 0) == 0
    except AttributeError:
        return None
    return int(flag.value) if ok else None


def _set_subreaper(flag: int) -> bool:
    libc = _libc()
    try:
        return libc is not None and libc.prctl(PR_SET_CHILD_SUBREAPER, flag, 0, 0, 0) == 0
    except AttributeError:
        return False


def _parent_of(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            stat = f.read()
    except OSError:
        return None
    return int(stat[stat.rindex(")") + 2:].split()[1])


def _children() -> set[int]:
    """This process's children (every thread's), from /proc."""
    out: set[int] = set()
    with contextlib.suppress(OSError):
        for task in os.listdir("/proc/self/task"):
            with contextlib.suppress(OSError), open(f"/proc/self/task/{task}/children") as f:
                out.update(int(p) for p in f.read().split())
    return out


def _cmdline(pid: int) -> bytes:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read()
    except OSError:
        return b""


def _is_zygote_command(cmdline: bytes) -> bool:
    """Whether a /proc cmdline is ``<python> -m deploy.zygote`` (the zygote, or a fork of it)."""
    return cmdline.split(b"\0")[1:3] == [b"-m", b"deploy.zygote"]


def available() -> bool:
    """Whether robots can be forked here (Linux, where this process may become a subreaper)."""
    return _subreaper() is not None and hasattr(os, "fork") and hasattr(os, "waitstatus_to_exitcode")


class ForkedProcess:
    """A robot forked by the zygote and adopted by this process: the part of
    :class:`subprocess.Popen` the launcher uses (``pid``, ``returncode``, ``poll``, ``wait``)."""

    def __init__(self, pid: int, argv: list[str]):
        self.pid = pid
        self.args = argv
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            try:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
            except ChildProcessError:  # reaped by someone else: its end is not known
                log.warning("process %d is no longer a child of this process: counted as failed", self.pid)
                self.returncode = 1
                return self.returncode
            if pid == self.pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if deadline is not None and time.monotonic() >= deadline:
                raise subprocess.TimeoutExpired(self.args, timeout or 0.0)
            time.sleep(0.01)
        assert self.returncode is not None
        return self.returncode


class Zygote:
    """Start the zygote (its imports run while the caller does other work); :meth:`spawn`
    forks a ``swarm`` command from it; :meth:`close` ends it. A context manager.

    ``should_stop`` is polled while waiting for the zygote (a launcher that got Ctrl-C);
    when it says so, the wait ends with :class:`ZygoteError`. What the interpreter reads from
    its environment when it starts (``PYTHONPATH``, ``PYTHONHASHSEED``, the thread-pool sizes)
    comes from ``env`` here, for every robot; the rest of a robot's environment is its own."""

    def __init__(self, env: dict[str, str] | None = None, log_path: str | os.PathLike[str] | None = None,
                 ready_timeout_s: float = 60.0, should_stop: Callable[[], bool] | None = None):
        if not available():
            raise ZygoteError("forking robots needs Linux (PR_SET_CHILD_SUBREAPER)")
        env = dict(os.environ if env is None else env)
        for name in ONE_THREAD_ENV:
            env.setdefault(name, "1")
        self.ready_timeout_s = ready_timeout_s
        self.should_stop = should_stop or (lambda: False)
        self._ready = False
        self._buf = b""
        self.spawned: set[int] = set()
        self._log: Any = open(log_path, "ab") if log_path is not None else subprocess.DEVNULL  # noqa: SIM115
        try:
            self.proc = subprocess.Popen([sys.executable, "-m", "deploy.zygote"], stdin=subprocess.PIPE,
                                         stdout=subprocess.PIPE, stderr=self._log, env=env, start_new_session=True)
        except OSError as exc:
            self._close_log()
            raise ZygoteError(f"could not start the zygote: {exc}") from None

    def __enter__(self) -> Zygote:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _read(self, timeout_s: float, what: str) -> dict[str, Any]:
        """One reply line, within ``timeout_s`` (the zygote is killed after that)."""
        assert self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        deadline = time.monotonic() + timeout_s
        while b"\n" not in self._buf:
            if self.should_stop():
                raise ZygoteError(f"stopped while waiting for {what}")
            left = deadline - time.monotonic()
            if left <= 0:
                self.proc.kill()
                raise ZygoteError(f"no {what} from the zygote within {timeout_s:g} s")
            ready, _, _ = select.select([fd], [], [], min(left, 0.1))
            if ready:
                chunk = os.read(fd, 65536)
                if not chunk:
                    raise ZygoteError(f"the zygote ended (exit code {self.proc.poll()}) before {what}")
                self._buf += chunk
        line, self._buf = self._buf.split(b"\n", 1)
        try:
            msg = json.loads(line)
        except ValueError:
            msg = None
        if not isinstance(msg, dict):
            raise ZygoteError(f"the zygote said {line[:80]!r}")
        return msg

    def wait_ready(self) -> None:
        if self._ready:
            return
        msg = self._read(self.ready_timeout_s, "its preload")
        if "ready" not in msg:
            raise ZygoteError(f"the zygote did not get ready: {msg.get('error', msg)}")
        self._ready = True

    def spawn(self, argv: list[str], log_path: str | os.PathLike[str], env: dict[str, str],
              cwd: str | os.PathLike[str] | None = None, timeout_s: float = SPAWN_TIMEOUT_S) -> ForkedProcess:
        """Fork ``swarm <argv>`` with stdout and stderr appended to ``log_path``, stdin on
        /dev/null, its own session, and exactly ``env`` as its environment.

        On :class:`ZygoteError` no process of this request is left: one forked before the
        zygote failed to answer is found among this process's children and ended."""
        self.wait_ready()
        assert self.proc.stdin is not None
        req = {"argv": [str(a) for a in argv], "log": str(log_path), "env": dict(env),
               "cwd": str(cwd if cwd is not None else os.getcwd())}
        before = _subreaper()
        if not _set_subreaper(1):
            raise ZygoteError("could not become a child subreaper")
        try:
            try:
                self.proc.stdin.write((json.dumps(req) + "\n").encode())
                self.proc.stdin.flush()
                msg = self._read(timeout_s, "a PID")
            except (ZygoteError, OSError) as exc:
                self._end_strays()
                raise ZygoteError(f"the zygote failed: {exc}") from None
        finally:
            # the robot is adopted before the zygote answers (its parent has exited): from
            # here on no orphan below this process is ours to reap
            _set_subreaper(before or 0)
        pid = msg.get("pid")
        if type(pid) is not int or pid <= 0:
            raise ZygoteError(f"the zygote could not fork: {msg.get('error', msg)}")
        if _parent_of(pid) != os.getpid():  # not adopted (a kernel or sandbox without it)
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
            raise ZygoteError(f"process {pid} was not adopted by this one")
        self.spawned.add(pid)
        return ForkedProcess(pid, ["swarm", *req["argv"]])

    def _end_strays(self) -> None:
        """End and reap this process's children that the zygote forked but never reported
        (they run the zygote's command line); the zygote itself is killed too."""
        with contextlib.suppress(OSError):
            self.proc.kill()
        quiet = 0
        deadline = time.monotonic() + 2.0
        while quiet < 3 and time.monotonic() < deadline:  # a middle fork that dies hands us its child
            strays = [p for p in _children() - self.spawned - {self.proc.pid} if _is_zygote_command(_cmdline(p))]
            quiet = 0 if strays else quiet + 1
            for pid in strays:
                with contextlib.suppress(OSError):
                    os.kill(pid, signal.SIGKILL)
                with contextlib.suppress(ChildProcessError):
                    os.waitpid(pid, 0)
                log.info("ended process %d, forked by the zygote before it failed", pid)
            time.sleep(0.05)

    def _close_log(self) -> None:
        if self._log is not subprocess.DEVNULL:
            self._log.close()

    def close(self) -> None:
        if self.proc.stdin is not None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
        try:
            self.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        self._close_log()


# ---------------------------------------------------------------------------------------
# The zygote's side
# ---------------------------------------------------------------------------------------


def _threads() -> int:
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return threading.active_count()


def _name(argv: list[str]) -> None:
    """The process's name in ``top`` and ``ps -o comm`` (15 bytes): ``swarm-robot-3``, not the
    zygote's. ``ps``'s full command line still reads ``python -m deploy.zygote``."""
    words = ["swarm", *argv[:1]]
    if "--id" in argv[:-1]:
        words.append(argv[argv.index("--id") + 1])
    libc = _libc()
    if libc is not None:
        with contextlib.suppress(AttributeError):
            libc.prctl(PR_SET_NAME, "-".join(words).encode()[:15], 0, 0, 0)


def _become(req: dict[str, Any]) -> None:
    """In the forked robot: its session, stdio, environment and directory; wait until this
    process's parent is the launcher (adopted); run the command. Never returns."""
    code = 1
    try:
        _name(req["argv"])
        os.setsid()
        null = os.open(os.devnull, os.O_RDWR)
        os.dup2(null, 0)  # let go of the zygote's pipes first: its reader sees its end alone
        os.dup2(null, 1)
        os.close(null)
        fd = os.open(req["log"], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)  # fails into zygote.log
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        sys.stdin = sys.__stdin__ = open(0, closefd=False)  # noqa: SIM115
        sys.stdout = sys.__stdout__ = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
        sys.stderr = sys.__stderr__ = open(2, "w", buffering=1, errors="backslashreplace", closefd=False)  # noqa: SIM115
        os.environ.clear()
        os.environ.update(req["env"])
        os.chdir(req["cwd"])
        want = os.environ.get("SWARM_PARENT_PID", "")
        deadline = time.monotonic() + ADOPT_TIMEOUT_S
        while want.isdigit() and os.getppid() != int(want) and time.monotonic() < deadline:
            time.sleep(0.0005)  # our parent (the middle fork) is exiting
        sys.argv = ["swarm", *req["argv"]]
        from swarm.cli import main

        code = main(list(req["argv"]))
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    except BaseException:
        import traceback

        traceback.print_exc()
        code = 1
    finally:
        with contextlib.suppress(BaseException):
            atexit._run_exitfuncs()  # as an interpreter's exit would (a recorder's close, logging)
        with contextlib.suppress(BaseException):
            sys.stdout.flush()
            sys.stderr.flush()
        os._exit(code)


def _fork(req: dict[str, Any]) -> int:
    """Double fork: the robot's parent exits at once, so the robot is adopted by the nearest
    subreaper (the launcher). Returns the robot's PID."""
    if _threads() != 1:
        raise ZygoteError(f"the zygote has {_threads()} threads: it will not fork")
    r, w = os.pipe()
    mid = os.fork()
    if mid == 0:
        os.close(r)
        try:
            pid = os.fork()
            if pid == 0:
                os.close(w)
                _become(req)
            os.write(w, str(pid).encode())
        finally:
            os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        data = f.read()
    os.waitpid(mid, 0)
    if not data.isdigit():
        raise ZygoteError("the middle fork did not report a PID")
    return int(data)


def _check(req: Any) -> dict[str, Any]:
    ok = (isinstance(req, dict) and isinstance(req.get("argv"), list) and all(isinstance(a, str) for a in req["argv"])
          and isinstance(req.get("log"), str) and isinstance(req.get("cwd"), str) and isinstance(req.get("env"), dict)
          and all(isinstance(k, str) and isinstance(v, str) for k, v in req["env"].items()))
    if not ok:
        raise ZygoteError("a request needs argv (strings), log, cwd and env (strings)")
    return req


def serve(inp: IO[bytes], out: IO[bytes]) -> int:
    """Preload, say ready, then fork one robot per request line until stdin closes."""
    from swarm.cli import die_with_parent

    die_with_parent()  # the launcher's death ends the zygote too
    for name in ONE_THREAD_ENV:
        os.environ.setdefault(name, "1")
    import importlib

    for mod in PRELOAD:
        importlib.import_module(mod)
    if _threads() != 1:
        out.write((json.dumps({"error": f"{_threads()} threads after the preload"}) + "\n").encode())
        out.flush()
        return 1
    out.write((json.dumps({"ready": os.getpid()}) + "\n").encode())
    out.flush()
    for line in inp:
        try:
            reply = {"pid": _fork(_check(json.loads(line)))}
        except (ValueError, ZygoteError, OSError) as exc:
            reply = {"error": str(exc)[:500]}
        out.write((json.dumps(reply) + "\n").encode())
        out.flush()
    return 0


if __name__ == "__main__":
    raise SystemExit(serve(sys.stdin.buffer, sys.stdout.buffer))
