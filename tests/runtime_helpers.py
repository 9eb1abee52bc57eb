"""Helpers for multi-process runtime tests: start `swarm` processes, end them by PID."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from swarm.transport import free_port


class Procs:
    """Owns the processes a test starts; ends every one of them by PID on exit."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *args: str, env: dict | None = None) -> subprocess.Popen:
        log = open(self.tmp / f"{name}.log", "w")  # noqa: SIM115 - closed with the process
        e = dict(os.environ)
        e.update(env or {})
        p = subprocess.Popen([sys.executable, "-m", "swarm", *args], stdout=log, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, start_new_session=True, env=e)
        p._log = log  # type: ignore[attr-defined]
        self.procs[name] = p
        return p

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text()

    def wait(self, name: str, timeout: float) -> int:
        return self.procs[name].wait(timeout=timeout)

    def wait_for_log(self, name: str, text: str, timeout: float = 60.0) -> None:
        """Until ``name``'s log holds ``text`` (e.g. the world's "the episode starts");
        fails the test with that log after ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        while text not in self.log(name) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert text in self.log(name), self.log(name)

    def kill(self, name: str, sig: int = signal.SIGKILL) -> None:
        p = self.procs[name]
        if p.poll() is None:
            os.kill(p.pid, sig)

    def close(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + 5
        for p in self.procs.values():
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=max(0.1, deadline - time.monotonic()))
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signal.SIGKILL)
                p.wait(timeout=5)
            p._log.close()  # type: ignore[attr-defined]

    def __enter__(self) -> Procs:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def read_json(path: Path) -> dict:
    return json.loads(path.read_text())


def children_of(pid: int) -> list[int]:
    """The pids whose parent is ``pid`` (Linux /proc)."""
    out = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    stat = f.read()
            except OSError:
                continue
            if int(stat[stat.rindex(")") + 2:].split()[1]) == pid:
                out.append(int(entry))
    return out


def running(pid: int) -> bool:
    """Whether ``pid`` is a process that has not ended (a zombie has)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def end_by_pid(launcher: subprocess.Popen, pids) -> None:
    """SIGKILL whatever still runs of ``pids`` and of ``launcher``, by PID, and reap the launcher."""
    for k in pids:
        if running(k):
            os.kill(k, signal.SIGKILL)
    if launcher.poll() is None:
        launcher.kill()
        launcher.wait(timeout=10)


@contextlib.contextmanager
def owned(*procs: subprocess.Popen):
    """End each of ``procs`` and, while it still runs, its children, by PID, however the
    block ends (a failed assertion, a ``communicate`` timeout)."""
    try:
        yield procs[0] if len(procs) == 1 else procs
    finally:
        for p in procs:
            end_by_pid(p, children_of(p.pid) if p.poll() is None else [])


class LineReader:
    """A child's stdout a line at a time, with a deadline: a thread reads it, so a child that
    is alive but silent makes :meth:`next` return None after ``timeout_s`` instead of blocking
    the test until pytest's own timeout."""

    def __init__(self, stream) -> None:
        import queue
        import threading

        self._q: queue.Queue[str | None] = queue.Queue()
        self._stream = stream
        self._t = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._t.start()

    def _read(self, stream) -> None:
        try:
            for line in stream:
                self._q.put(line)
        except (OSError, ValueError):  # the stream was closed under us
            pass
        self._q.put(None)  # end of the stream

    def next(self, timeout_s: float) -> str | None:
        """The next line; None at the end of the stream or after ``timeout_s``."""
        import queue

        try:
            return self._q.get(timeout=max(timeout_s, 0.0))
        except queue.Empty:
            return None

    def rest(self, timeout_s: float) -> str:
        """Every line until the end of the stream (or ``timeout_s`` in all)."""
        import time

        out, deadline = [], time.monotonic() + timeout_s
        while (line := self.next(deadline - time.monotonic())) is not None:
            out.append(line)
        return "".join(out)

    def close(self, timeout_s: float = 10.0) -> None:
        """Once the child has ended: let the reader reach the end of the stream, then close it."""
        self._t.join(timeout_s)
        self._stream.close()


def stop_a_pool_command(args: list[str], tmp: Path, how: str, workers: int = 2, settle_s: float = 2.0) -> str:
    """Start ``swarm ARGS`` (a command that runs a pool of ``workers`` spawned processes),
    wait until the pool's processes exist and ``settle_s`` more (0: while they still start
    up, importing), stop it with SIGTERM to the command, SIGTERM to its whole process group
    (``timeout``), or Ctrl-C (SIGINT to its whole process group, workers too), and check what a user must see: exit
    130, no worker's traceback, and no worker left. Returns the command's output."""
    out = tmp / "out.txt"
    # the command must start as one in a terminal's foreground does, with Ctrl-C not ignored:
    # a test run started in the background of a non-interactive shell ignores SIGINT, every
    # child inherits that (Python then installs no KeyboardInterrupt), and Ctrl-C would do
    # nothing. A handler of ours is not inherited: the child starts with the default
    was = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with open(out, "wb") as f:
            p = subprocess.Popen([sys.executable, "-m", "swarm", *args], stdout=f, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL, start_new_session=True)
    finally:
        signal.signal(signal.SIGINT, was)
    pool: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while len(pool) < workers and time.monotonic() < deadline:  # the pool is up and working
            pool = [c for c in children_of(p.pid) if b"spawn_main" in _cmdline(c)]
            time.sleep(0.2)
        assert len(pool) == workers, out.read_text()
        time.sleep(settle_s)
        if how == "SIGTERM":
            p.send_signal(signal.SIGTERM)
        elif how == "SIGTERM to the group":  # as `timeout` and a CI runner's cancel stop a command
            os.killpg(p.pid, signal.SIGTERM)
        else:
            os.killpg(p.pid, signal.SIGINT)
        rc = p.wait(timeout=60)
        # after Ctrl-C a shell reports 130 for either. `swarm train mcts` stopped at once
        # twice exited other than 130 right after its one line, on a loaded host (the code
        # was not recorded; a hand run of an earlier pool start gave -2, death by SIGINT, which
        # leaves nothing more on the output); not seen in 15 runs since, cause not found
        ok = (130, -signal.SIGINT) if how == "Ctrl-C" else (130,)
        assert rc in ok, f"exit {rc}: {out.read_text()[-2000:]}"
        text = out.read_text()
        assert "Traceback" not in text, text
        deadline = time.monotonic() + 10
        while any(running(w) for w in pool) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(running(w) for w in pool)
        return text
    finally:
        for pid in [*pool, p.pid]:
            if running(pid):
                os.kill(pid, signal.SIGKILL)
        if p.poll() is None:
            p.wait(timeout=10)


def _cmdline(pid: int) -> bytes:
    """``pid``'s command line, or b"" once it has ended (between listing and reading it)."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""
