"""Start and supervise one run: a world node and N robot processes.

``with Launcher(plan) as launcher: launcher.start(); result = launcher.supervise()``

* :meth:`Launcher.start` picks a free port, starts the world
  (``python -m swarm world ... --listen tcp/127.0.0.1:PORT``), waits (bounded) until that
  port accepts TCP connections — the world's in-process Zenoh router is up — and then starts
  the robots (``python -m swarm robot --id K --connect tcp/127.0.0.1:PORT ...``). A world that
  exits first raises :class:`LaunchError` with the last lines of its log.
* With ``plan.secrets_dir`` set (``swarm launch`` does, unless ``--no-auth``), ``start``
  first writes the run's credentials, router dictionary and ACL there
  (:func:`deploy.security.make_credentials`); the world gets ``--auth-dictionary`` and
  ``--acl``, each robot its own credentials file in ``$SWARM_CREDENTIALS``.
* Robots that run ``swarm robot`` are forked from a zygote that has imported what a robot
  needs while the world started (:mod:`deploy.zygote`; Linux), so N robots are ready in a
  fraction of the time N fresh interpreters take; ``$SWARM_NO_ZYGOTE`` turns this off.
  A forked robot is still the launcher's own child process, waited for by PID.
* Each child runs in its own session/process group (``start_new_session=True``) with
  stdout + stderr in ``<run>/<name>.log``, so a Ctrl-C in the terminal reaches only the
  launcher, which decides how children end. A world or robot child also gets SIGTERM if the
  launcher dies without ending it, even by SIGKILL (``swarm.cli.die_with_parent``).
* :meth:`Launcher.supervise` polls the children. A robot that fails is noted and the run
  goes on (the world copes), but the result's exit code is non-zero; one that fails while the
  world is ending (its port closed) is noted after the world's end, which says why, and no
  robot is started once the world has ended or is ending (it gave up waiting for the team,
  ``--ready-timeout``). When the world exits,
  robots get ``robot_grace_s`` (5 s) to exit on their own, then SIGTERM, then after
  ``term_s`` (2 s) SIGKILL — always by PID.
* SIGINT or SIGTERM to the launcher: SIGINT goes to every child, the world first (it writes
  its partial metrics), everyone gets ``interrupt_s`` (5 s) in all, stragglers get SIGKILL;
  the exit code is 130.
* On leaving the ``with`` block no child is left: every one is reaped (``waitpid``).

Child commands are injectable (``world_cmd`` / ``robot_cmd``) so tests can stand fakes in.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, Literal, Self

from deploy.runs import (
    LatestRun,
    RunDir,
    mark_latest_ended,
    new_run_id,
    now_iso,
    runs_root,
    write_json_atomic,
    write_latest,
)
from deploy.security import ENV_CREDENTIALS
from deploy.zygote import ForkedProcess, Zygote, ZygoteError
from deploy.zygote import available as zygote_available
from swarm.keys import id_ranges, validate_run
from worldsim.errors import InputError

log = logging.getLogger(__name__)

REPO_ROOT = Path(__file__).resolve().parent.parent
EXIT_INTERRUPTED = 130
NO_ZYGOTE_ENV = "SWARM_NO_ZYGOTE"
"""Set to a non-empty value to start every robot as its own command rather than fork it."""

Mode = Literal["lockstep", "realtime"]


class LaunchError(RuntimeError):
    """The run could not be started (e.g. the world exited before listening); one line."""


# ---------------------------------------------------------------------------------------
# The plan: what to start
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LaunchPlan:
    """Everything the launcher needs to know about one run (no process started yet)."""

    run: str
    """Run id (the Zenoh key prefix ``swarm/<run>/`` and the run folder's name)."""
    n_robots: int
    """Team size; robots 0..n-1 are started, robot 0 leads."""
    world_args: tuple[str, ...] = ()
    """Run flags handed to ``swarm world`` verbatim (``--config``, ``--map``, ``--seed``...)."""
    robot_policies: dict[int, str] = field(default_factory=dict)
    """Robot id -> decider spec passed as ``--policy`` (robots absent here get none)."""
    mode: Mode = "lockstep"
    rate: float | None = None
    """Tick rate (Hz) in realtime mode; None = the world's default."""
    host: str = "127.0.0.1"
    """Address the world listens on and robots connect to."""
    ready_timeout_s: float = 60.0
    """How long the world may take to accept TCP connections on its port."""
    parts_dir: str | None = None
    """Folder for each process's own part of the recording (``world.tape``, ``robot-K.tape``, or
    ``.rrd`` with a live viewer); None = off."""
    recording: str | None = None
    """The merged recording the parts become at the end (``run.json`` names it)."""
    rerun_url: str | None = None
    """A live Rerun viewer every process also streams to."""
    secrets_dir: str | None = None
    """Folder for the run's credentials, router dictionary and ACL (:mod:`deploy.security`),
    written when the run starts; None = no auth (anyone on the network may join)."""
    log_level: str | None = None
    """``--log-level`` of every node (their logs are ``<run>/<name>.log``); None = their default."""

    def __post_init__(self) -> None:
        validate_run(self.run)
        if isinstance(self.n_robots, bool) or not isinstance(self.n_robots, int) or self.n_robots < 1:
            raise InputError(f"robot count must be >= 1, got {self.n_robots!r}; pass e.g. --robots 5")
        if self.mode not in ("lockstep", "realtime"):
            raise InputError(f"mode {self.mode!r}: use 'lockstep' or 'realtime'")
        if self.rate is not None and not self.rate > 0:
            raise InputError(f"--rate must be > 0 Hz, got {self.rate}")
        if not self.ready_timeout_s > 0:
            raise InputError(f"ready timeout must be > 0 s, got {self.ready_timeout_s}")
        for rid in self.robot_policies:
            if not 0 <= rid < self.n_robots:
                raise InputError(f"policy for robot {rid}, but the team has robots 0..{self.n_robots - 1}")


def robot_policy_specs(cfg: Any) -> dict[int, str]:
    """Robot id -> decider spec for a :class:`deploy.config.RunConfig`.

    Followers (1..n-1) get their ``[robots.N]`` / ``--policy N=`` override, else the run's
    decider, else :func:`swarm.deciders.default_decider_spec`. The leader (0) gets a spec
    only when one is given for it explicitly.
    """
    from swarm.deciders import default_decider_spec

    n = cfg.episode.n_robots
    default = cfg.decider or default_decider_spec()
    specs = {i: cfg.robot_policies.get(i) or default for i in range(1, n)}
    if cfg.robot_policies.get(0):
        specs[0] = cfg.robot_policies[0]
    return dict(sorted(specs.items()))


def validate_policy_specs(specs: dict[int, str], load: bool = True) -> None:
    """Resolve every distinct spec once (:class:`InputError` for a bad name or a missing,
    unreadable policy file), so bad input is refused before any process starts. ``load=False``
    (the world node, which never runs a policy): check the names and that the files exist,
    without loading them."""
    from swarm.deciders import decider_label, is_policy_path, resolve_decider, split_spec

    seen: set[str] = set()
    for rid, spec in specs.items():
        if spec in seen:
            continue
        seen.add(spec)
        _, bare = split_spec(spec.strip())  # InputError for 'shield:' twice or around nothing
        if is_policy_path(bare) and not Path(bare).is_file():
            if Path(bare).is_dir():
                raise InputError(f"policy file '{bare}' for robot {rid} is a folder, not a policy file; check the path")
            from policy.inference import shipped_hint

            raise InputError(f"policy file '{bare}' for robot {rid} not found{shipped_hint(bare)}")
        try:
            resolve_decider(spec) if load else decider_label(spec)
        except InputError as exc:
            raise InputError(f"robot {rid}: {exc}") from None


def world_cmd_default(plan: LaunchPlan, port: int, json_path: Path) -> list[str]:
    """``python -m swarm world <run flags> --run R --listen tcp/HOST:PORT --mode M --json OUT``."""
    # FLAG=VALUE for a run id or path: one that starts with '-' (--run=-x, --out=-runs) is no flag
    argv = [sys.executable, "-m", "swarm", "world", *plan.world_args,
            f"--run={plan.run}", "--listen", f"tcp/{plan.host}:{port}",
            "--mode", plan.mode, f"--json={json_path}"]
    if plan.rate is not None:
        argv += ["--rate", f"{plan.rate:g}"]
    if plan.secrets_dir is not None:
        from deploy.security import acl_path, dictionary_path

        argv += [f"--auth-dictionary={dictionary_path(plan.secrets_dir)}",
                 f"--acl={acl_path(plan.secrets_dir)}"]
    return argv + _log_args(plan) + _record_args(plan, "world")


def _log_args(plan: LaunchPlan) -> list[str]:
    return ["--log-level", plan.log_level] if plan.log_level else []


def _record_args(plan: LaunchPlan, name: str) -> list[str]:
    """A node that only records to a file writes a tape (``--tape``, no Rerun in it: see
    :mod:`deploy.tape`), which :func:`swarm.commands.launch` turns into its ``.rrd`` part at
    the end; with a live viewer to stream to, every node writes Rerun."""
    out = []
    if plan.parts_dir is not None:
        if not plan.rerun_url:
            return [f"--tape={Path(plan.parts_dir) / f'{name}.tape'}"]
        out += [f"--save={Path(plan.parts_dir) / f'{name}.rrd'}"]
    if plan.rerun_url:
        out += ["--rerun-url", plan.rerun_url]
    return out


def robot_cmd_default(plan: LaunchPlan, robot: int, connect: str) -> list[str]:
    """``python -m swarm robot --id K --connect EP --run R [--policy SPEC]``.

    With auth on, the launcher hands each robot its credentials file in
    ``$SWARM_CREDENTIALS`` (what ``swarm robot --credentials`` defaults to), see
    :func:`robot_env`."""
    argv = [sys.executable, "-m", "swarm", "robot", "--id", str(robot),
            "--connect", connect, f"--run={plan.run}"]
    spec = plan.robot_policies.get(robot)
    if spec:
        argv += [f"--policy={spec}"]
    return argv + _log_args(plan) + _record_args(plan, f"robot-{robot}")


def robot_env(plan: LaunchPlan, robot: int) -> dict[str, str]:
    """Environment entries of robot ``robot``'s process: its credentials file, if auth is on."""
    if plan.secrets_dir is None:
        return {}
    from deploy.security import credentials_path, robot_user

    return {ENV_CREDENTIALS: str(credentials_path(plan.secrets_dir, robot_user(robot)))}


WorldCmd = Callable[[LaunchPlan, int, Path], Sequence[str]]
RobotCmd = Callable[[LaunchPlan, int, str], Sequence[str]]


# ---------------------------------------------------------------------------------------
# Children
# ---------------------------------------------------------------------------------------


def _is_swarm(argv: Sequence[str], command: str) -> bool:
    """Whether ``argv`` runs ``python -m swarm <command>`` with this interpreter."""
    return list(argv[:4]) == [sys.executable, "-m", "swarm", command]


def _signal_name(num: int) -> str:
    try:
        return signal.Signals(num).name
    except ValueError:
        return f"signal {num}"


@dataclass
class Child:
    """One child process and how it ended."""

    name: str
    """``world`` or ``robot-K``; also the log file's stem."""
    role: Literal["world", "robot"]
    robot: int | None
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen[bytes] | ForkedProcess | None = None
    returncode: int | None = None
    signalled: str | None = None
    """The last signal the launcher sent ('SIGINT', 'SIGTERM', 'SIGKILL'), if any."""

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def poll(self) -> int | None:
        """The exit code once the child has ended (and is reaped), else None."""
        if self.proc is not None and self.returncode is None:
            self.returncode = self.proc.poll()
        return self.returncode

    @property
    def running(self) -> bool:
        return self.proc is not None and self.poll() is None

    def send(self, sig: signal.Signals) -> None:
        """Send ``sig`` to this child's PID (only while it is not yet reaped). SIGINT and
        SIGTERM are followed by SIGCONT, as a service manager does: a child stopped by
        SIGSTOP (or Ctrl-Z) would act on neither until continued, and was killed instead of
        ending as asked (with its recording's tape left unclosed)."""
        if self.running:
            assert self.proc is not None
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.proc.pid, sig)
                if sig in (signal.SIGINT, signal.SIGTERM):
                    os.kill(self.proc.pid, signal.SIGCONT)
            self.signalled = sig.name

    def describe_exit(self) -> str:
        code = self.returncode
        if code is None:
            return "running"
        if code < 0:
            try:
                return f"killed by {signal.Signals(-code).name}"
            except ValueError:
                return f"killed by signal {-code}"
        if code > 128:
            with contextlib.suppress(ValueError):
                return f"exited with code {code} (stopped by {signal.Signals(code - 128).name})"
        return f"exited with code {code}"


def tail(path: Path, lines: int = 5, max_bytes: int = 8192) -> list[str]:
    """The last non-empty ``lines`` lines of a text file (empty when unreadable)."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - max_bytes))
            data = f.read().decode("utf-8", "replace")
    except OSError:
        return []
    return [ln.strip() for ln in data.splitlines() if ln.strip()][-lines:]


def world_failure(path: Path) -> str | None:
    """Why the world node failed, as it said last in its log (``swarm world: failed: ...``,
    ``swarm world: error: ...``); None when it said neither (its metrics card, which it prints
    after the line, is no reason)."""
    for line in reversed(tail(path, 64, 32768)):
        for head in ("swarm world: failed: ", "swarm world: error: "):
            if line.startswith(head):
                return line[len(head):][:500]
    return None


def _names(children: Sequence[Child]) -> str:
    """``robot-3`` for one, ``robots 0-29, 31`` for many (a team of 64 made a line 900 wide)."""
    if len(children) == 1:
        return children[0].name
    return "robots " + id_ranges(c.robot for c in children if c.robot is not None)


def port_accepts(host: str, port: int, timeout_s: float = 0.2) -> bool:
    """Whether a TCP connection to ``host:port`` succeeds now."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


@dataclass
class LaunchResult:
    """How the run ended."""

    run: str
    run_dir: Path
    connect: str
    exit_code: int
    """0 only if every process exited 0; 130 after SIGINT/SIGTERM; else 1."""
    interrupted: bool
    codes: dict[str, int | None]
    """Child name -> exit code (negative: killed by that signal)."""
    notes: list[str]
    metrics_json: Path
    logs: dict[str, Path]


# ---------------------------------------------------------------------------------------
# The launcher
# ---------------------------------------------------------------------------------------


class Launcher:
    """Owns the child processes of one run (see the module docstring)."""

    def __init__(
        self,
        plan: LaunchPlan,
        *,
        root: str | os.PathLike[str] | None = None,
        world_cmd: WorldCmd | None = None,
        robot_cmd: RobotCmd | None = None,
        env: dict[str, str] | None = None,
        handle_signals: bool = True,
        robot_grace_s: float = 5.0,
        term_s: float = 2.0,
        interrupt_s: float = 5.0,
        poll_s: float = 0.1,
        robots_gone_s: float = 3.0,
        on_note: Callable[[str], None] | None = None,
    ) -> None:
        self.plan = plan
        self.root = runs_root(root)
        self.run_dir = RunDir(self.root, plan.run)
        # None = the real nodes (looked up now, so tests can stand fakes in)
        self.world_cmd: WorldCmd = world_cmd if world_cmd is not None else world_cmd_default
        self.robot_cmd: RobotCmd = robot_cmd if robot_cmd is not None else robot_cmd_default
        self.env = env
        self.handle_signals = handle_signals
        self.robot_grace_s = robot_grace_s
        self.term_s = term_s
        self.interrupt_s = interrupt_s
        self.poll_s = poll_s
        self.robots_gone_s = robots_gone_s
        """How long the world runs on once every robot process has failed, before it is stopped."""
        self._robots_gone_at: float | None = None
        self.on_note = on_note
        self.port: int | None = None
        self.credentials: Any = None
        """The run's :class:`deploy.security.Credentials` once started with auth on."""
        self.world: Child | None = None
        self.robots: list[Child] = []
        self.notes: list[str] = []
        self.started_at = ""
        self.stop_signal: int | None = None
        self._interrupted = False
        self._previous_handlers: dict[int, Any] = {}
        self._result: LaunchResult | None = None
        self._failed_noted: set[str] = set()
        self._others_noted = False
        self._world_noted = False
        """Whether the world's end was noted: robots that failed after it are noted after it."""
        self._zygote: Zygote | None = None
        self._merged = False
        self._not_started: list[int] = []
        """Robots not started because the world had exited first (said after the world's end)."""

    # -- context manager and signals --------------------------------------------------------
    def __enter__(self) -> Self:
        if self.handle_signals:
            for s in (signal.SIGINT, signal.SIGTERM):
                self._previous_handlers[s] = signal.signal(s, self._on_signal)
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            self.shutdown()
        finally:
            for s, handler in self._previous_handlers.items():
                signal.signal(s, handler)
            self._previous_handlers.clear()
            if self.started_at:
                code = self._result.exit_code if self._result else 1
                with contextlib.suppress(OSError):
                    mark_latest_ended(self.root, self.plan.run, code)

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        # Only record it: the supervision loop (main thread) acts on it.
        if self.stop_signal is None:
            self.stop_signal = signum

    def request_stop(self, signum: int = signal.SIGINT) -> None:
        """Ask the supervision loop to stop the run as after a Ctrl-C."""
        self._on_signal(signum, None)

    # -- properties ----------------------------------------------------------------------
    @property
    def connect(self) -> str:
        if self.port is None:
            raise RuntimeError("the launcher has not started the world yet")
        return f"tcp/{self.plan.host}:{self.port}"

    @property
    def children(self) -> list[Child]:
        return ([self.world] if self.world is not None else []) + self.robots

    def pids(self) -> dict[str, int]:
        out = {"launcher": os.getpid()}
        out.update({c.name: c.pid for c in self.children if c.pid is not None})
        return out

    def note(self, text: str) -> None:
        self.notes.append(text)
        if self.on_note is None:
            log.warning("%s", text)
        else:
            log.info("%s", text)
            self.on_note(text)

    # -- starting ------------------------------------------------------------------------
    def _child_env(self, extra: dict[str, str] | None = None) -> dict[str, str]:
        env = dict(os.environ if self.env is None else self.env)
        env.pop(ENV_CREDENTIALS, None)  # a child gets its own, or none
        env.update(extra or {})
        env["PYTHONUNBUFFERED"] = "1"
        env["SWARM_PARENT_PID"] = str(os.getpid())  # swarm.cli.die_with_parent: no child outlives us
        parts = [str(REPO_ROOT)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
        env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(parts))
        return env

    def _spawn(self, child: Child, extra_env: dict[str, str] | None = None) -> Child:
        if self._zygote is not None and _is_swarm(child.argv, "robot"):
            try:
                child.proc = self._zygote.spawn(child.argv[3:], child.log_path, self._child_env(extra_env))
            except ZygoteError as exc:
                self._close_zygote()
                if self.stop_signal is not None:
                    return child  # stopped meanwhile: start nothing more
                log.info("forking %s failed (%s): starting it and the rest as commands", child.name, exc)
            else:
                log.info("forked %s (pid %d): %s", child.name, child.proc.pid, " ".join(child.argv))
                return child
        with open(child.log_path, "ab") as logf:
            child.proc = subprocess.Popen(
                child.argv,
                stdin=subprocess.DEVNULL,
                stdout=logf,
                stderr=subprocess.STDOUT,
                start_new_session=True,
                env=self._child_env(extra_env),
            )
        log.info("started %s (pid %d): %s", child.name, child.proc.pid, " ".join(child.argv))
        return child

    def _write_latest(self) -> None:
        write_latest(self.root, LatestRun(self.plan.run, self.connect, self.started_at, self.pids()))

    def start(self) -> None:
        """Start the world, wait until it listens, then start every robot.

        Raises :class:`LaunchError` when the world exits (or never listens) first. After a
        stop signal it starts no further process (``supervise`` then ends the run).
        """
        from swarm.transport import free_port

        if self.world is not None:
            raise RuntimeError("Launcher.start() was called twice")
        self.run_dir.create()
        if self.plan.secrets_dir is not None:
            from deploy.security import make_credentials

            try:
                self.credentials = make_credentials(self.run_dir.path, self.plan.n_robots,
                                                    run=self.plan.run, folder=self.plan.secrets_dir)
            except InputError as exc:
                raise LaunchError(str(exc)) from None
        self.port = free_port(self.plan.host)
        self.started_at = now_iso()
        world = Child("world", "world", None,
                      [str(a) for a in self.world_cmd(self.plan, self.port, self.run_dir.metrics_json)],
                      self.run_dir.log("world"))
        self.world = self._spawn(world)
        self._write_latest()
        argvs = [[str(a) for a in self.robot_cmd(self.plan, rid, self.connect)] for rid in range(self.plan.n_robots)]
        if any(_is_swarm(argv, "robot") for argv in argvs):
            self._start_zygote()  # its imports run while the world starts
        try:
            self._wait_world_ready()
            for rid, argv in enumerate(argvs):
                if self.stop_signal is not None:
                    return
                if self._world_ending():  # it gave up meanwhile (its ready timeout): supervise says why
                    self._not_started = list(range(rid, self.plan.n_robots))
                    break
                name = f"robot-{rid}"
                child = self._spawn(Child(name, "robot", rid, argv, self.run_dir.log(name)), robot_env(self.plan, rid))
                if child.proc is not None:
                    self.robots.append(child)
        finally:
            self._close_zygote()  # every robot is forked: it has nothing left to do
        self._write_latest()

    def _start_zygote(self) -> None:
        """Robots that run ``swarm robot`` are forked from a preloaded zygote
        (:mod:`deploy.zygote`) where that works, unless ``$SWARM_NO_ZYGOTE`` is set."""
        env = self._child_env()
        if env.get(NO_ZYGOTE_ENV) or not zygote_available():
            return
        try:
            self._zygote = Zygote(env, self.run_dir.log("zygote"), should_stop=lambda: self.stop_signal is not None)
        except ZygoteError as exc:
            log.info("no zygote (%s): robots start as commands", exc)

    def _close_zygote(self) -> None:
        z, self._zygote = self._zygote, None
        if z is not None:
            z.close()

    def _wait_world_ready(self) -> None:
        assert self.world is not None and self.port is not None
        deadline = time.monotonic() + self.plan.ready_timeout_s
        while True:
            code = self.world.poll()
            if code is not None:
                lines = tail(self.world.log_path, 3)
                last = " | ".join(lines) if lines else "(empty log)"
                raise LaunchError(
                    f"the world node {self.world.describe_exit()} before listening on "
                    f"{self.connect}: {last} (log: {self.world.log_path})"
                )
            if self.stop_signal is not None:
                return
            if port_accepts(self.plan.host, self.port):
                return
            if time.monotonic() >= deadline:
                raise LaunchError(
                    f"the world node did not listen on {self.connect} within "
                    f"{self.plan.ready_timeout_s:g} s (log: {self.world.log_path})"
                )
            time.sleep(0.05)

    def _world_ending(self) -> bool:
        """The world has exited, or is ending: its router no longer takes connections (it
        closes them before its process exits, and robots that lose it exit meanwhile)."""
        assert self.world is not None and self.port is not None
        return self.world.poll() is not None or not port_accepts(self.plan.host, self.port)

    # -- supervision ---------------------------------------------------------------------
    def poll(self) -> bool:
        """One supervision step: note robots that failed; True while the world runs.

        Robots that fail after the world ended are noted once the world's own end is (which
        says why), in one line per way of ending: with a large team they were a line each,
        dozens of them above the one that named the cause."""
        world_running = self.world is not None and self.world.poll() is None
        failed = [r for r in self.robots if r.poll() not in (None, 0) and r.name not in self._failed_noted]
        if self._interrupted or (not world_running and not self._world_noted):
            return world_running
        if world_running:
            if failed and self._world_ending():  # they lost it: said after its end, which says why
                return world_running
            for r in failed:
                self._failed_noted.add(r.name)
                self.note(f"{r.name} {r.describe_exit()}; the run goes on without it (log: {r.log_path})")
            return world_running
        by_exit: dict[str, list[Child]] = {}
        for r in failed:
            self._failed_noted.add(r.name)
            by_exit.setdefault(r.describe_exit(), []).append(r)
        for how, group in by_exit.items():
            logs = f"log: {group[0].log_path}" if len(group) == 1 else f"logs: {self.run_dir.path / 'robot-K.log'}"
            self.note(f"{_names(group)} {how} after the world ended ({logs})")
        return world_running

    def supervise(self, on_poll: Callable[[], None] | None = None,
                  robots_alive: Callable[[], int | None] | None = None) -> LaunchResult:
        """Run until the world exits or a stop signal arrives; end every child; the result.

        ``robots_alive``: how many robots the world counts alive now, from its live metrics (None
        when it has said nothing lately); see :meth:`_every_robot_gone`."""
        if self.world is None:
            raise RuntimeError("call Launcher.start() before supervise()")
        while self.stop_signal is None and self.poll():
            if on_poll is not None:
                on_poll()
            if self._every_robot_gone(robots_alive):
                self._end_world("every robot process has exited, so nothing is left to explore: stopping the world")
                break
            time.sleep(self.poll_s)
        if self.stop_signal is not None:
            self.interrupt()
        else:
            self._after_world_exit()
        self.poll()
        return self.result()

    def _every_robot_gone(self, robots_alive: Callable[[], int | None] | None = None) -> bool:
        """Every robot process this launcher started has failed (exited non-zero) and the
        world has run on for ``robots_gone_s`` since: it would wait for robots to rejoin, and
        this launcher starts none again. (Robots that exit 0 saw the run end: the world is
        finishing, its recording perhaps, and is left to it.) A robot started again by hand
        (the README's way to bring one back) is no process of this launcher's: while the
        world's live metrics (``robots_alive``) count one alive, the run has a team and goes
        on; it was stopped 3 s after the last of the launcher's own robots died."""
        if not self.robots or any(r.running or r.returncode == 0 for r in self.robots):
            self._robots_gone_at = None
            return False
        if self._robots_gone_at is None:
            self._robots_gone_at = time.monotonic()
        if time.monotonic() - self._robots_gone_at < self.robots_gone_s:
            return False
        # asked only now: the world has had robots_gone_s to count this launcher's robots lost
        alive = robots_alive() if robots_alive is not None else None
        if alive:
            if not self._others_noted:
                self._others_noted = True
                self.note(f"every robot process this launcher started has exited, but the world counts {alive} "
                          f"robot{'s' if alive != 1 else ''} alive (started by hand): the run goes on")
            self._robots_gone_at = time.monotonic()  # and is looked at again robots_gone_s on
            return False
        return True

    def _end_world(self, why: str) -> None:
        """SIGINT to the world (it writes its partial metrics), ``interrupt_s``, then SIGKILL."""
        assert self.world is not None
        self.note(why)
        self.world.send(signal.SIGINT)
        if self._wait_all([self.world], self.interrupt_s):
            self._kill([self.world])

    def _wait_all(self, children: Sequence[Child], timeout_s: float) -> list[Child]:
        """Wait up to ``timeout_s`` for ``children`` to exit; the ones still running."""
        deadline = time.monotonic() + timeout_s
        while True:
            left = [c for c in children if c.running]
            if not left or time.monotonic() >= deadline:
                return left
            time.sleep(0.02)

    def _kill(self, children: Sequence[Child]) -> None:
        for c in children:
            c.send(signal.SIGKILL)
        for c in children:
            if c.proc is not None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    c.proc.wait(timeout=5.0)
                c.poll()

    def _after_world_exit(self) -> None:
        assert self.world is not None
        if self.world.returncode != 0:
            why = world_failure(self.world.log_path)
            self.note(f"the world node {self.world.describe_exit()}{': ' + why if why else ''} "
                      f"(log: {self.world.log_path})")
        if self._not_started:
            ids = self._not_started
            self.note(f"{'robot ' + str(ids[0]) if len(ids) == 1 else 'robots ' + id_ranges(ids)} not started: "
                      "the world had exited first")
        self._world_noted = True
        left = self._wait_all(self.robots, self.robot_grace_s)
        self.poll()  # those that failed meanwhile, before what is done to the rest
        if not left:
            return
        self.note(f"{_names(left)} still running {self.robot_grace_s:g} s after the world exited: SIGTERM")
        for c in left:
            c.send(signal.SIGTERM)
        left = self._wait_all(left, self.term_s)
        if left:
            self.note(f"{_names(left)} ignored SIGTERM: SIGKILL")
            self._kill(left)

    def interrupt(self) -> None:
        """SIGINT to every child (world first), ``interrupt_s`` in all, then SIGKILL."""
        self._interrupted = True
        name = signal.Signals(self.stop_signal or signal.SIGINT).name
        self.note(f"launcher got {name}: stopping the run")
        for c in self.children:
            c.send(signal.SIGINT)
        left = self._wait_all(self.children, self.interrupt_s)
        if left:
            self.note(f"{', '.join(c.name for c in left)} still running {self.interrupt_s:g} s "
                      "after SIGINT: SIGKILL")
            self._kill(left)

    def shutdown(self) -> None:
        """End whatever still runs (SIGTERM, ``term_s``, SIGKILL) and reap every child."""
        left = [c for c in self.children if c.running]
        if left:
            for c in left:
                c.send(signal.SIGTERM)
            left = self._wait_all(left, self.term_s)
            self._kill(left)
        for c in self.children:  # reap: no zombie left behind
            if c.proc is not None and c.returncode is None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    c.proc.wait(timeout=5.0)
                c.poll()
        if self.world is not None:
            self._write_run_json()

    # -- result --------------------------------------------------------------------------
    def result(self) -> LaunchResult:
        codes = {c.name: c.poll() for c in self.children}
        if self._interrupted:
            exit_code = EXIT_INTERRUPTED
        elif self.world is not None and len(self.robots) == self.plan.n_robots and all(
            v == 0 for v in codes.values()
        ):
            exit_code = 0
        else:
            exit_code = 1
        self._result = LaunchResult(
            run=self.plan.run,
            run_dir=self.run_dir.path,
            connect=self.connect,
            exit_code=exit_code,
            interrupted=self._interrupted,
            codes=codes,
            notes=list(self.notes),
            metrics_json=self.run_dir.metrics_json,
            logs={c.name: c.log_path for c in self.children},
        )
        return self._result

    def amend_exit(self, code: int, note: str) -> None:
        """After the run: the command ends with ``code`` after all (a Ctrl-C while the
        recording merges), so ``run.json`` and ``latest.json`` say what the command returned."""
        self.notes.append(note)
        if self._result is not None:
            self._result.exit_code = code
            self._result.notes.append(note)
        self._write_run_json()
        with contextlib.suppress(OSError):
            mark_latest_ended(self.root, self.plan.run, code)

    def recording_merged(self) -> None:
        """After the run: its recording was merged and verified, so ``run.json`` says so
        (until then ``swarm view`` of the run folder merges the parts: a file --save names
        may be another run's, left as it was by a merge that failed or was interrupted)."""
        self._merged = True
        self._write_run_json()

    def _write_run_json(self) -> None:
        with contextlib.suppress(OSError):
            write_json_atomic(self.run_dir.run_json, {
                "run": self.plan.run,
                "connect": self.connect,
                "started": self.started_at,
                "ended": now_iso(),
                "mode": self.plan.mode,
                "recording": self.plan.recording,
                # --save put it outside the run folder (else it is <run>.rrd in it, wherever the folder goes)
                "saved": self.plan.recording is not None
                and Path(self.plan.recording).absolute() != Path(self.run_dir.rrd).absolute(),
                "merged": self._merged if self.plan.recording is not None else None,
                "exit_code": self._result.exit_code if self._result else None,
                "processes": {
                    c.name: {"pid": c.pid, "argv": c.argv, "exit": c.returncode,
                             # the signal that ended it (from anyone), and the last one we sent
                             "killed_by": _signal_name(-c.returncode) if c.returncode is not None and c.returncode < 0 else None,
                             "signalled": c.signalled, "log": str(c.log_path)}
                    for c in self.children
                },
                "notes": self.notes,
            })


def plan_run_id(run: str | None) -> str:
    """``run`` validated, or a fresh :func:`deploy.runs.new_run_id`."""
    return validate_run(run) if run is not None else new_run_id()
