"""``swarm launch``: start a world node and N robot processes, show live progress, print the
metrics at the end.

Bad input (a robot count out of range, a missing policy file, a bad config or map) is refused
with one line and exit 2 before any process starts. Exit 0 only if every process exited 0;
130 after Ctrl-C / SIGTERM (children get SIGINT, the world first); 1 otherwise.

Auth is on unless ``--no-auth``: the run's credentials, router dictionary and ACL go to
``runs/<run>/secrets/`` (:mod:`deploy.security`), each robot may touch only its own keys,
and the progress line logs in as ``operator``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shlex
import signal
import sys
import time
from pathlib import Path
from typing import Any

from swarm.runargs import (
    add_run_arguments,
    add_runtime_arguments,
    load_grid,
    nonempty_path,
    path_text,
    run_config_from_args,
    runtime_from_args,
    seconds,
)
from worldsim.errors import InputError

NAME = "launch"
HELP = "start a world node and N robot processes"

# run flags forwarded to `swarm world` as given (dest, flag)
_FORWARD = [("config", "--config"), ("size", "--size"), ("rho", "--rho"),
            ("comm_model", "--comm-model"), ("los", "--los"), ("sensor_range", "--sensor-range"), ("lidar", "--lidar"),
            ("pacing", "--pacing"), ("reconnect", "--reconnect"), ("max_ticks", "--max-ticks"),
            ("ready_timeout", "--ready-timeout"), ("lost_timeout", "--lost-timeout"),
            ("loss", "--loss"), ("latency_ticks", "--latency-ticks"), ("latency_ms", "--latency-ms"),
            ("bitrate", "--bitrate")]


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_run_arguments(p, with_policy_overrides=True)
    p.add_argument("--run", metavar="ID", help="run id (default YYYYmmdd-HHMMSS-xxxx)")
    add_runtime_arguments(p)
    p.add_argument("--out", type=nonempty_path, metavar="DIR", help="runs root (default $SWARM_RUNS_DIR or ./runs)")
    p.add_argument("--no-progress", action="store_true", help="no live progress line")
    p.add_argument("--save", metavar="FILE.rrd", type=path_text, help="the merged Rerun recording (default runs/<run>/<run>.rrd)")
    p.add_argument("--no-record", action="store_true", help="no Rerun recording at all")
    p.add_argument("--viewer", action="store_true", help="open the native Rerun viewer live (needs a display)")
    p.add_argument("--serve-web", action="store_true", help="serve the Rerun web viewer live (watch in a browser)")
    p.add_argument("--rerun-url", metavar="URL", help="stream to a Rerun viewer that is already running")
    p.add_argument("--start-timeout", type=seconds, default=60.0, metavar="S",
                   help="how long the world may take to listen on its port (default 60)")
    p.add_argument("--log-level", metavar="LEVEL", default=None,
                   help="every node's log level, DEBUG, INFO, WARNING or ERROR (default WARNING): "
                        "their logs are runs/<run>/world.log and robot-K.log")
    p.add_argument("--no-auth", action="store_true",
                   help="no per-run credentials and ACL (by default every process logs in and a robot "
                        "may touch only its own keys: see deploy/security.py)")


def world_args(args: argparse.Namespace, cfg: Any) -> list[str]:
    """The run flags for ``swarm world``: the resolved team, map, seed and decider, plus the
    other flags as given (the world reads the same ``--config``)."""
    from deploy.config import parse_policy_overrides

    # FLAG=VALUE: a value that starts with '-' (a map file -x.npy) is not taken for a flag
    out = ["--robots", str(cfg.episode.n_robots), f"--map={cfg.map}", "--seed", str(cfg.seed)]
    policies = getattr(args, "policy", None) or []
    bare = any(-1 in parse_policy_overrides([item]) for item in policies)
    if cfg.decider and not bare:  # a bare FILE goes as given: it also overrides the config's [robots.N]
        out += [f"--decider={cfg.decider}"]
    for dest, flag in _FORWARD:
        value = getattr(args, dest, None)
        if value is not None:  # numbers, choices; a path as FLAG=PATH
            out += [f"{flag}={value}"] if dest == "config" else [flag, str(value)]
    for item in policies:  # the world records who runs what
        out += [f"--policy={item}"]
    return out


def _log_level(level: str | None) -> str | None:
    """As the nodes take it (any name logging knows), checked before any of them starts."""
    if level is None:
        return None
    from swarm.commands.world import check_log_level

    check_log_level(level)
    return level.upper()


def build_plan(args: argparse.Namespace):
    """Validate everything (config, map, every robot's decider) and return the LaunchPlan."""
    from deploy.launcher import LaunchPlan, plan_run_id, robot_policy_specs, validate_policy_specs
    from deploy.runs import RunDir, runs_root

    cfg = runtime_from_args(args, run_config_from_args(args))
    load_grid(cfg)
    specs = robot_policy_specs(cfg)
    validate_policy_specs(specs)
    plan = LaunchPlan(
        run=plan_run_id(args.run),
        n_robots=cfg.episode.n_robots,
        world_args=tuple(world_args(args, cfg)),
        robot_policies=specs,
        mode=cfg.runtime.mode,
        rate=cfg.runtime.rate if cfg.runtime.mode == "realtime" else None,
        ready_timeout_s=args.start_timeout,
        log_level=_log_level(args.log_level),
    )
    rd = RunDir(runs_root(args.out), plan.run)
    if rd.path.exists() and (not rd.path.is_dir() or any(rd.path.iterdir())):
        raise InputError(f"run folder {rd.path} already exists: pick another --run or remove it")
    if args.save is not None and not args.save.strip():
        raise InputError("--save: empty path; pass FILE.rrd, or leave --save out for runs/<run>/<run>.rrd")
    if args.save and args.no_record:
        raise InputError("--save names the recording and --no-record turns recording off; give one")
    if args.viewer and args.serve_web:  # it served the web viewer and said so, the native one asked for
        raise InputError("--viewer opens the native Rerun viewer and --serve-web serves the web one; give one")
    if args.rerun_url and (args.viewer or args.serve_web):
        raise InputError(f"--rerun-url streams to a viewer that runs already and --{'viewer' if args.viewer else 'serve-web'} "
                         "starts one of this launch's; give one")
    if args.save:
        from swarm.runargs import check_recording_paths

        check_recording_paths(argparse.Namespace(save=args.save))
        if Path(args.save).exists():  # another run's recording, perhaps: said, not silently lost
            print(f"swarm launch: --save {args.save} exists; this run's recording will replace it when the run ends",
                  file=sys.stderr, flush=True)
    from dataclasses import replace

    if not args.no_record:
        plan = replace(plan, parts_dir=str(rd.path / "parts"), recording=str(Path(args.save).absolute() if args.save else rd.rrd))
    if not args.no_auth:
        from deploy.security import secrets_dir

        plan = replace(plan, secrets_dir=str(secrets_dir(rd.path)))
    if args.rerun_url:
        from deploy.recording import viewer_reachable

        if not viewer_reachable(args.rerun_url):  # InputError (exit 2) for what is no viewer url
            then = "nothing is recorded (--no-record)" if args.no_record else "the run records to its files only"
            print(f"swarm launch: no Rerun viewer answers at {args.rerun_url}; {then} "
                  "(start `rerun` first to watch it live)", file=sys.stderr, flush=True)
        plan = replace(plan, rerun_url=args.rerun_url)
    return cfg, plan


def _open_progress_session(connect: str, login: tuple[str, str] | None):
    """A client session for the progress line: with the operator's ``login`` if given. A
    router without auth refuses a session that brings credentials, and one with auth
    refuses an anonymous one, so each is tried once at once before the patient attempt."""
    import zenoh

    from swarm.transport import client_config

    user, password = login if login is not None else (None, None)
    if login is not None:
        for u, pw in ((user, password), (None, None)):
            try:
                return zenoh.open(client_config([connect], user=u, password=pw))
            except zenoh.ZError:
                pass
    return zenoh.open(client_config([connect], user=user, password=password, connect_timeout_ms=2000))


class Progress:
    """Live metrics from ``world/metrics``: a ring channel of one sample read on the main
    thread (no Python callback on Zenoh's threads at all)."""

    def __init__(self, connect: str, run: str, n_robots: int, tty: bool,
                 login: tuple[str, str] | None = None, show: bool = True) -> None:
        import zenoh

        from swarm.keys import Keys

        self.n_robots = n_robots
        self.tty = tty
        self.show = show
        """False (--no-progress): the metrics are read, for :meth:`alive`, and nothing is printed."""
        self.last: Any = None
        self.last_at = 0.0  # time.monotonic() when self.last came
        self.last_print = 0.0
        self.started = time.monotonic()
        self._shown = False
        self._dirty = False
        self._width = 0
        self.session = _open_progress_session(connect, login)
        self.sub = self.session.declare_subscriber(Keys(run).metrics, zenoh.handlers.RingChannel(1))

    def line(self) -> str:
        m = self.last
        if m is None:
            return f"waiting for the first tick ({time.monotonic() - self.started:.0f} s)"
        peers = m.extra.get("peers_mean")
        alive = m.extra.get("alive")
        nobody = alive is not None and int(alive) == 0  # no graph to be connected or split
        parts = [f"tick {m.tick}", f"coverage {100 * m.coverage:5.1f}%",
                 "connected -  " if nobody else f"connected {'yes' if m.connected else 'no '}",
                 f"components {m.n_components}",
                 f"peers {peers:.1f}" if peers is not None else "peers -",
                 f"alive {int(alive)}/{self.n_robots}" if alive is not None else "alive -"]
        if "radio_delivered" in m.extra:  # a lossy, delayed or capped radio (--loss, --latency-*, --bitrate)
            lost, cap = int(m.extra.get("radio_lost", 0)), int(m.extra.get("radio_over_cap", 0))
            parts.append(f"radio {int(m.extra['radio_delivered'])} delivered, {lost} lost, {cap} over cap")
        return " | ".join(parts)

    def update(self) -> None:
        from swarm.messages import MessageError, Metrics, decode

        sample = self.sub.try_recv()
        fresh = False
        if sample is not None:
            try:
                self.last = decode(sample.payload.to_bytes(), Metrics)
                self.last_at = time.monotonic()
                fresh = True
            except MessageError:
                pass
        if not self.show:
            return
        self._dirty = self._dirty or fresh
        now = time.monotonic()
        if self.tty:  # redraw the \r line on news, and each second (the wait counter)
            if fresh or now - self.last_print >= 1.0:
                self._draw(self.line())
                self.last_print = now
        elif self._dirty and now - self.last_print >= 1.0:  # plain lines, at most 1/s
            print(self.line(), flush=True)
            self.last_print, self._dirty = now, False
        elif self.last is None and now - self.last_print >= 10.0:
            print(self.line(), flush=True)
            self.last_print = now

    def alive(self, stale_s: float) -> int | None:
        """The robots the world counts alive in its last metrics, if they came within ``stale_s``
        (it sends them every tick); None when it has said nothing as recent, or not the count.
        It counts the robots started by hand into the run too, which the launcher does not know."""
        m = self.last
        if m is None or time.monotonic() - self.last_at > stale_s or "alive" not in m.extra:
            return None
        return int(m.extra["alive"])

    def _draw(self, text: str) -> None:
        pad = max(0, self._width - len(text))
        sys.stdout.write("\r" + text + " " * pad)
        sys.stdout.flush()
        self._width = len(text)
        self._shown = True

    def clear(self) -> None:
        """End the \\r line (before other output)."""
        if self.tty and self._shown:
            sys.stdout.write("\r" + " " * self._width + "\r")
            sys.stdout.flush()
            self._shown = False
            self._width = 0

    def close(self) -> None:
        from zenoh import ZError

        if self.tty and self._shown:  # keep the last state on screen
            sys.stdout.write("\n")
            sys.stdout.flush()
            self._shown = False
        with contextlib.suppress(ZError):
            self.sub.undeclare()
        with contextlib.suppress(ZError):
            self.session.close()


def _print_summary(result, console) -> None:
    from deploy.runs import read_json
    from swarm.commands.sim import metrics_card

    data = read_json(result.metrics_json)
    metrics = data.get("metrics") if isinstance(data, dict) else None
    if isinstance(metrics, dict):
        # the world's own word too: stopped once every robot process had gone (realtime), or
        # failed (lockstep: every robot lost), it wrote partial metrics and its done_reason
        why = "failed" if metrics.get("done_reason") == "failed" else "stopped"
        whole = data.get("partial") is False  # a Ctrl-C after the world wrote a whole episode's metrics
        title = ("episode metrics (whole; stopped after its end)" if result.interrupted and whole
                 else "partial metrics (interrupted)" if result.interrupted
                 else f"partial metrics ({why})" if data.get("partial") is True else "episode metrics")
        console.print(metrics_card(metrics, title=title))
        print(f"metrics: {result.metrics_json}")
    else:
        print(f"metrics: none (the world wrote no {result.metrics_json})")
    print(f"logs:    {result.run_dir}/")
    failed = {k: v for k, v in result.codes.items() if v != 0}
    if failed:
        print("exits:   " + exits_text(result.codes))


def exits_text(codes: dict[str, int]) -> str:
    """``world=1; robots 0-29=3; robots 30-63=0``: each process's exit, robots that ended alike
    as id ranges (a team of 64 named all 65 processes on one line)."""
    from swarm.keys import id_ranges

    out = [f"{k}={_exit_text(v)}" for k, v in codes.items() if not k.startswith("robot-")]
    alike: dict[str, list[int]] = {}
    for k, v in codes.items():
        if k.startswith("robot-") and k[6:].isdigit():
            alike.setdefault(_exit_text(v), []).append(int(k[6:]))
    for text, ids in sorted(alike.items(), key=lambda kv: min(kv[1])):
        out.append(f"robot-{ids[0]}={text}" if len(ids) == 1 else f"robots {id_ranges(ids)}={text}")
    return "; ".join(out)


def _exit_text(code: int) -> str:
    """A process's exit code as a shell shows it: 137 (SIGKILL) for one a signal ended."""
    if code >= 0:
        return str(code)
    try:
        return f"{128 - code} ({signal.Signals(-code).name})"
    except ValueError:
        return str(128 - code)


def _start_viewer(native: bool):
    """A Rerun viewer owned by this launch: the native one (a window) or a gRPC server with
    the web viewer. Returns (process, gRPC url for the children, web url or None)."""
    import subprocess

    from deploy.recording import rerun_cli
    from swarm.transport import free_port

    grpc = free_port()
    # on loopback, as `swarm view`'s default (the viewer's own default is every interface);
    # to watch from another machine, stream there with --rerun-url or serve a saved run
    # with `swarm view --bind`
    if native:
        cmd = [rerun_cli(), "--port", str(grpc), "--bind", "127.0.0.1"]
        web_url = None
    else:
        web = free_port()
        cmd = [rerun_cli(), "--serve-web", "--port", str(grpc), "--web-viewer-port", str(web), "--bind", "127.0.0.1"]
        web_url = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy"
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
                            start_new_session=True, preexec_fn=_end_with_us if sys.platform.startswith("linux") else None)
    time.sleep(1.0)  # let it bind before the processes connect
    return proc, f"rerun+http://127.0.0.1:{grpc}/proxy", web_url


def _end_with_us() -> None:
    """In the viewer's child before exec (no threads run yet in the launcher): SIGTERM when
    the launcher dies, even by SIGKILL (Linux ``PR_SET_PDEATHSIG``)."""
    import ctypes

    ctypes.CDLL(None).prctl(1, int(signal.SIGTERM))


def _stop(proc) -> None:
    import subprocess

    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=3)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=3)


def _serve_until_stopped(viewer, web_url: str) -> None:
    """Say where the web viewer is, then wait on it until it exits, Ctrl-C or SIGTERM; then
    end it. The handler is in place before the line that invites the signal is printed."""

    def stop(signum, frame):
        raise KeyboardInterrupt

    before = signal.signal(signal.SIGTERM, stop)
    try:
        print(f"swarm launch: still serving the viewer at {web_url}; Ctrl-C (or SIGTERM) stops it", flush=True)
        viewer.wait()
    except KeyboardInterrupt:  # the run had ended: its exit code stands
        print("swarm launch: viewer stopped", file=sys.stderr, flush=True)
    finally:
        signal.signal(signal.SIGTERM, before)
        _stop(viewer)


def _merge(plan, out: Path) -> bool:
    """Merge the run's parts into ``out``; False (said in one line) when it could not be saved."""
    parts = Path(plan.parts_dir) if plan.parts_dir else None
    run_dir = parts.parent if parts is not None else Path(".")
    try:  # a Ctrl-C anywhere in here (importing rerun's side too) leaves the parts for `swarm view`
        from deploy.recording import merge_parts
        from deploy.tape import nothing_recorded

        found = [*parts.glob("*.tape"), *parts.glob("*.rrd")] if parts is not None and parts.is_dir() else []
        # stopped before any node recorded a thing (a tape then holds its header alone)
        if nothing_recorded(found):
            print("swarm launch: no recording: the run stopped before any process recorded", file=sys.stderr)
            return False
        # replaying the tapes takes seconds: say what the wait is for
        print(f"recording: replaying and merging {len(found)} part{'s' if len(found) != 1 else ''} ...", flush=True)
        out, n = merge_parts(plan.parts_dir, out, warn=lambda text: print(f"swarm launch: {text}", file=sys.stderr))
        print(f"recording: {out} ({n} parts merged, verified)", flush=True)
        return True
    except (RuntimeError, OSError) as exc:  # a full disk, a folder gone: the parts stay where they are
        print(f"swarm launch: recording not saved ({str(exc).splitlines()[0][:300]}); its parts are kept: "
              f"`swarm view {shlex.quote(str(run_dir))}` merges them", file=sys.stderr)
        return False
    except KeyboardInterrupt:  # a second Ctrl-C: the parts stay, and `swarm view` merges them
        print(f"swarm launch: recording not merged (interrupted); `swarm view {shlex.quote(str(run_dir))}` merges its parts",
              file=sys.stderr)
        raise


def run(args: argparse.Namespace) -> int:
    from deploy.launcher import Launcher, LaunchError
    from deploy.security import OPERATOR_USER
    from swarm.commands import console

    _, plan = build_plan(args)  # InputError -> exit 2, nothing started
    console = console()
    progress: Progress | None = None
    viewer, web_url = None, None
    if args.viewer or args.serve_web:
        from swarm.commands.view import has_display  # X11 or Wayland, as `swarm view` judges it

        viewer, url, web_url = _start_viewer(args.viewer and has_display())
        if args.viewer and not has_display():
            print("swarm launch: no display for the native viewer; serving the web viewer instead", file=sys.stderr)
        from dataclasses import replace

        plan = replace(plan, rerun_url=url)
        if web_url:
            print(f"Rerun web viewer: {web_url}", flush=True)

    def on_note(text: str) -> None:
        if progress is not None:
            progress.clear()
        print(f"swarm launch: {text}", file=sys.stderr, flush=True)

    # compile the simulator's kernels once here (a no-op when numba's cache is warm), so
    # that N robot processes do not all compile them at once on a fresh install
    from worldsim.grid import warm_up

    warm_up()
    # the world counts a dead robot lost at its next tick: asked 3 s after the launcher's own had
    # died, a world ticking slower still counted them alive ("started by hand"); two ticks on, it has not
    gone_s = max(3.0, 2.0 / plan.rate) if plan.mode == "realtime" and plan.rate else 3.0
    launcher = Launcher(plan, root=args.out, on_note=on_note, robots_gone_s=gone_s)
    with launcher:
        try:
            launcher.start()
        except LaunchError as exc:
            print(f"swarm launch: error: {exc}", file=sys.stderr)
            if viewer is not None:
                _stop(viewer)
            return 1
        print(f"run {plan.run}: world on {launcher.connect}, {plan.n_robots} robot{'s' if plan.n_robots != 1 else ''} "
              f"(logs in {launcher.run_dir.path}/)", flush=True)
        # with --no-progress too: the world's metrics count the robots alive, those started by
        # hand into the run among them, which keep the run going once the launcher's own are gone
        if launcher.stop_signal is None:
            try:
                creds = launcher.credentials
                login = creds.login(OPERATOR_USER) if creds is not None else None
                progress = Progress(launcher.connect, plan.run, plan.n_robots, sys.stdout.isatty(), login,
                                    show=not args.no_progress)
            except Exception as exc:  # zenoh.ZError and friends: run on without progress
                if not args.no_progress:
                    on_note(f"no live progress ({str(exc).splitlines()[0][:120]})")
                progress = None
        # metrics go out every tick: older than 3 ticks (2 s at least), the world has stalled
        stale_s = max(2.0, 3.0 / (plan.rate or 10.0)) if plan.mode == "realtime" else 2.0  # 10: the world's default
        try:
            result = launcher.supervise(on_poll=progress.update if progress else None,
                                        robots_alive=(lambda: progress.alive(stale_s)) if progress else None)
        finally:
            if progress is not None:
                progress.close()
    _print_summary(result, console)
    if plan.parts_dir is not None:
        try:
            if _merge(plan, Path(plan.recording)):
                launcher.recording_merged()
            elif result.exit_code == 0:
                launcher.amend_exit(1, "recording not saved")  # an output asked for and not made
        except KeyboardInterrupt:  # the command ends 130: run.json and latest.json say so too
            from deploy.launcher import EXIT_INTERRUPTED

            launcher.amend_exit(EXIT_INTERRUPTED, "recording not merged (interrupted)")
            raise
    if viewer is not None and web_url:  # (a native viewer's window stays until its user closes it)
        if result.interrupted:  # stopped by Ctrl-C or SIGTERM: the viewer goes too
            _stop(viewer)
        else:
            _serve_until_stopped(viewer, web_url)
    if result.interrupted:
        print("swarm launch: interrupted", file=sys.stderr)
    return result.exit_code
