"""``swarm view``: open a saved run (.rrd) in the Rerun viewer.

swarm view run.rrd                  # the native viewer when a display exists, else the web viewer
swarm view run.rrd --web            # always the web viewer; prints the URL to open
swarm view run.rrd --web --port 9090 --grpc-port 9876 --bind 0.0.0.0
swarm view runs/<run>               # a run folder: its merged recording (made from parts/ if need be)

The file must load (``rerun rrd verify``). A file without a footer, as a killed process
or a cut copy leaves it, is shown too, with a warning that its end may be missing. Runs until the viewer is closed or Ctrl-C.
"""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import subprocess
import sys
from pathlib import Path
from types import FrameType
from urllib.parse import quote

from swarm.runargs import integer, nonempty_path
from worldsim.errors import InputError

NAME = "view"
HELP = "open a saved .rrd recording"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=nonempty_path, metavar="FILE.rrd|RUN_DIR",
                        help="a recording saved by a run (e.g. the merged run.rrd), or a run folder (runs/<run>: its "
                             "recording, merged from its parts first if the launcher was killed before it could)")
    parser.add_argument("--web", action="store_true", help="serve the web viewer even when a display exists")
    parser.add_argument("--port", type=integer, default=9090, help="web viewer HTTP port (default 9090)")
    parser.add_argument("--grpc-port", type=integer, default=9876, help="gRPC port the web viewer reads from (default 9876)")
    parser.add_argument("--bind", default="127.0.0.1", help="address the web viewer listens on (default 127.0.0.1)")


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def web_url(port: int, grpc_port: int, host: str = "127.0.0.1") -> str:
    """The address that opens the web viewer on the served recording (an IPv6 host in brackets)."""
    if ":" in host and not host.startswith("["):
        host = f"[{host}]"
    return f"http://{host}:{port}/?url=" + quote(f"rerun+http://{host}:{grpc_port}/proxy", safe="")


def viewer_command(rerun: str, path: Path, web: bool, port: int, grpc_port: int, bind: str) -> list[str]:
    """The ``rerun`` command line that opens ``path``."""
    if not web:
        return [rerun, str(path)]
    return [rerun, str(path), "--serve-web", "--web-viewer-port", str(port), "--port", str(grpc_port), "--bind", bind]


def resolve_recording(path: Path) -> Path:
    """``path``, or for a run folder its recording: the one its ``run.json`` names (``--save``
    may have put it elsewhere), else ``<run>.rrd``, which is made from the folder's ``parts/``
    first when the launcher did not get to merge them (it was killed). The parts are only
    read. A run whose launcher still runs is refused: its parts are still being written."""
    if not path.is_dir():
        return path
    from deploy.runs import read_json, read_latest

    folder = path.resolve()
    info = read_json(folder / "run.json")
    run = info.get("run") if isinstance(info, dict) and isinstance(info.get("run"), str) else folder.name
    named = info.get("recording") if isinstance(info, dict) else None
    saved = info.get("saved") if isinstance(info, dict) else None
    if isinstance(named, str):
        p = Path(named)
        # the launcher's own place for it is the run's folder: this folder, wherever it is now
        # (a run folder copied or moved keeps the path it was written with); "saved": --save
        # put it elsewhere. A run.json from before "saved" is judged by the path's names
        elsewhere = saved if isinstance(saved, bool) else not (p.name == f"{run}.rrd" and p.parent.name == run)
        # "merged": false: the launcher's merge failed or was cut short, so a file there is
        # not this run's (another run's, that --save was to replace): the parts are
        if elsewhere and p.is_file() and info.get("merged") is not False:
            return p
    for own in (folder / f"{run}.rrd", folder / f"{folder.name}.rrd"):
        if own.is_file():
            return own
    latest = read_latest(folder.parent)
    if latest is not None and latest.run == folder.name and "launcher" in latest.pids and latest.live and info is None:
        raise InputError(f"{path}: run {folder.name} is still going (its launcher, pid {latest.pids['launcher']}, "
                         "runs): its recording is made when it ends; to watch it live, launch with --serve-web")
    merged = folder / f"{folder.name}.rrd"
    parts = folder / "parts"
    found = [*parts.glob("*.tape"), *parts.glob("*.rrd")] if parts.is_dir() else []
    if not merged.is_file() and found:
        import os
        import tempfile

        from deploy.recording import merge_parts
        from deploy.tape import nothing_recorded

        # as the launcher judges it: a run stopped as it started leaves tapes with their headers alone
        if nothing_recorded(found):
            raise InputError(f"{path}: run {run} stopped before any process recorded: there is no recording")

        if not os.access(folder, os.W_OK):  # a read-only copy of a run: merged elsewhere, the folder left as it is
            import hashlib

            tag = hashlib.blake2b(str(folder).encode(), digest_size=4).hexdigest()  # one per user and folder
            merged = Path(tempfile.gettempdir()) / f"swarm-view-{os.getuid()}-{tag}-{folder.name}.rrd"
        try:
            _, n = merge_parts(parts, merged, warn=lambda text: sys.stderr.write(f"swarm view: {text}\n"),
                               keep_parts=True)
        except (RuntimeError, OSError) as exc:
            raise InputError(f"{path}: its parts do not merge into a recording ({str(exc).splitlines()[0]})") from None
        print(f"recording: {merged} ({n} parts merged, verified)", flush=True)
    if not merged.is_file():
        if folder.name == "parts" and (any(folder.glob("*.tape")) or any(folder.glob("*.rrd"))):
            raise InputError(f"{path} is a run's parts folder; give the run folder, `swarm view {shlex.quote(str(folder.parent))}`, "
                             "which merges them")
        raise InputError(f"{path}: a folder with no recording in it (no {merged.name}, no parts/); give a .rrd file "
                         "or a run folder")
    return merged


def check_file(path: Path) -> None:
    """InputError unless ``path`` is a recording the viewer can load; a warning on stderr
    when it loads only as a file cut short."""
    from deploy.recording import verify_recording

    if not path.exists():
        raise InputError(f"{path}: no such file; give the path of a saved .rrd recording")
    if not path.is_file():
        raise InputError(f"{path}: not a file; give a .rrd recording")
    if verify_recording(path):
        return
    if not verify_recording(path, check_footers=False):
        raise InputError(f"{path}: not a Rerun recording the viewer can load (rerun rrd verify fails)")
    # what a killed process leaves, or a copy cut short: it loads, but its end may be missing
    sys.stderr.write(f"swarm view: warning: {path} has no footer (the process writing it was stopped, or the file "
                     "was cut short); the viewer shows what it holds, and its last part may be missing\n")


def run(args: argparse.Namespace) -> int:
    from deploy.recording import rerun_cli

    for name in ("port", "grpc_port"):
        if not 1 <= getattr(args, name) <= 65535:
            raise InputError(f"--{name.replace('_', '-')} must be in 1..65535, got {getattr(args, name)}")
    path = resolve_recording(args.file)
    if path.suffix == ".tape" and path.is_file():  # a node's raw record: the run folder's merge replays it
        run_dir = path.parent.parent if path.parent.name == "parts" else path.parent
        raise InputError(f"{path} is a node's tape, not a Rerun recording; give its run folder, `swarm view {shlex.quote(str(run_dir))}`, "
                         "which replays and merges the tapes")
    check_file(path)
    web = args.web or not has_display()
    if web:
        check_bind(args.bind, args.port, args.grpc_port)
    cmd = viewer_command(rerun_cli(), path, web, args.port, args.grpc_port, args.bind)
    if web:
        host = "127.0.0.1" if args.bind in ("0.0.0.0", "::") else args.bind
        print(f"serving {path} in the web viewer: open {web_url(args.port, args.grpc_port, host)} (Ctrl-C to stop)",
              flush=True)
    return run_viewer(cmd)


def check_bind(bind: str, port: int, grpc_port: int) -> None:
    """The web viewer's address and ports, checked before it starts: an IP address of this
    machine, two different ports, both free (the viewer's own errors are several lines)."""
    import errno
    import ipaddress
    import socket

    try:
        ip = ipaddress.ip_address(bind)
    except ValueError:
        raise InputError(f"--bind {bind!r} is not an IP address; pass e.g. --bind 127.0.0.1 or 0.0.0.0") from None
    if port == grpc_port:
        raise InputError(f"--port and --grpc-port are both {port}; pass two different ports")
    for flag, p in (("--port", port), ("--grpc-port", grpc_port)):
        with socket.socket(socket.AF_INET6 if ip.version == 6 else socket.AF_INET, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the viewer: TIME_WAIT is free
            try:
                s.bind((bind, p))
            except OSError as exc:
                if exc.errno == errno.EADDRINUSE:
                    raise InputError(f"{flag} {p} is in use on {bind}; pass another {flag}") from None
                raise InputError(f"cannot listen on {bind}:{p} ({exc.strerror}); pass an address of this machine "
                                 "with --bind, e.g. 127.0.0.1") from None


def run_viewer(cmd: list[str]) -> int:
    """Run the viewer until it exits; Ctrl-C or SIGTERM stops it (exit 130)."""
    # the viewer's own INFO lines (ANSI-coloured, naming "localhost") say nothing ours did not;
    # a RUST_LOG the user set is kept
    proc = subprocess.Popen(cmd, env={**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "warn")})
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        return proc.wait()
    except KeyboardInterrupt:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        sys.stderr.write("swarm view: interrupted\n")
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)


def _raise_interrupt(signum: int, frame: FrameType | None) -> None:
    raise KeyboardInterrupt
