"""CLI flags shared by ``swarm sim``, ``swarm launch`` and ``swarm world``: a TOML config
(``--config``) with flags on top, resolved into one :class:`deploy.config.RunConfig`."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from deploy.config import (
    MAX_WAIT_S,
    RunConfig,
    check_robot_ids,
    check_seed_arg,
    home,
    load_toml,
    parse_policy_overrides,
    run_config_from_dict,
)
from worldsim.errors import InputError, plain_float, plain_float_error, plain_int, plain_int_error

if TYPE_CHECKING:
    from collections.abc import Collection

    from deploy.config import RuntimeConfig
    from worldsim.config import EpisodeConfig

TRAIN_EXTRA = "install the train extra: pip install torch==2.13.0 'onnx>=1.15' (from a checkout: pip install -e '.[train]')"
"""The fix for a missing torch or onnx, true of a wheel's install as of a checkout's (``.[train]``
names a project only where the command runs in one)."""


def integer(text: str) -> int:
    """An argparse ``type`` for every integer flag: plain decimal only (``int`` took ``1_0`` as
    10, so ``--robots 1_0`` ran ten robots), else argparse's one-line error naming the flag."""
    v = plain_int(text)
    if v is None:
        raise argparse.ArgumentTypeError(plain_int_error(text))
    return v


def real(text: str) -> float:
    """An argparse ``type`` for every float flag: plain decimal only (``float`` took ``2_5`` as
    25, so ``--rho 2_5`` ran with a range of 25 cells), else argparse's one-line error."""
    v = plain_float(text)
    if v is None:
        raise argparse.ArgumentTypeError(plain_float_error(text))
    return v


def seconds(text: str) -> float:
    """An argparse ``type``: a wait in seconds, finite and in (0, MAX_WAIT_S]."""
    import math

    v = plain_float(text)
    if v is None:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds; {plain_float_error(text).split('; ', 1)[1]}")
    if not (math.isfinite(v) and 0 < v <= MAX_WAIT_S):
        raise argparse.ArgumentTypeError(f"must be a number of seconds in (0, {MAX_WAIT_S:g}], got {text}")
    return v


def add_episode_rule_arguments(p: argparse.ArgumentParser) -> None:
    """The motion guard, reconnect rule and lidar flags (``swarm eval`` takes them too)."""
    p.add_argument("--pacing", choices=["off", "leader", "all"], help="motion guard (default all)")
    p.add_argument("--reconnect", choices=["straight", "walk"],
                   help="how the expert measures the way back to the team (default walk; straight is the paper's rule)")
    p.add_argument("--lidar", choices=["sampled", "exact"], help="how a lidar ray finds its cells: sampled every "
                   "0.25 cells (the default, what the stored benchmarks ran; sees past some wall corners) or exact")


def episode_rules_from_args(args: argparse.Namespace, ep: EpisodeConfig) -> EpisodeConfig:
    """``ep`` with the flags of :func:`add_episode_rule_arguments` that were given."""
    if args.pacing is not None:
        ep = replace(ep, pacing=args.pacing)
    if args.reconnect is not None:
        ep = replace(ep, reconnect=args.reconnect)
    if args.lidar is not None:
        ep = replace(ep, sensor=replace(ep.sensor, rays=args.lidar))
    return ep


def path_text(text: str) -> str:
    """argparse type of every path flag (and of a spec that may name a file: ``--map``,
    ``--decider``) kept as a string: a leading ``~`` is the home folder (:func:`deploy.config.home`),
    since no shell expands it after ``=`` (``--out=~/runs`` made a folder named ``~``)."""
    return home(text)


def nonempty_path(text: str) -> Path:
    """argparse type of a path option: ``''`` is refused (``Path('')`` is the current folder,
    where an output would land unasked); ``~`` as :func:`path_text`."""
    return Path(nonempty_text(text))


def nonempty_text(text: str) -> str:
    """:func:`nonempty_path` for an option kept as a string (``''`` was taken for 'not given')."""
    if text == "":
        raise argparse.ArgumentTypeError("empty path; pass a file or folder (. for the current folder)")
    return path_text(text)


def decider_text(flag: str = "--decider", left_out: str = ""):
    """An argparse type for a decider flag's value: blank (an unset shell variable, quoted) ran
    a default policy unasked. ``left_out``: what leaving ``flag`` out runs, said in the error."""

    def check(text: str) -> str:
        if not text.strip():
            raise argparse.ArgumentTypeError(f"names no decider; give a baseline (greedy-conn, nearest, ...), a "
                                             f"policy file, or default (the shipped policy), or leave {flag} out"
                                             + (f" ({left_out})" if left_out else ""))
        return path_text(text)

    return check


def add_run_arguments(p: argparse.ArgumentParser, with_policy_overrides: bool = False) -> None:
    p.add_argument("--config", metavar="TOML", type=path_text, help="a TOML file with every setting (flags override it)")
    p.add_argument("--robots", type=integer, metavar="N", help="team size, robot 0 leads (default 5)")
    p.add_argument("--map", metavar="SPEC", type=path_text, help="std | random | maze | office | floorplan | train:K | val:K | test:K | a map file (PNG/PGM/YAML/NPY)")
    p.add_argument("--size", type=integer, metavar="CELLS", help="side of a generated map (not for std or files)")
    p.add_argument("--seed", type=integer, help="episode seed (map generator and robots' random streams)")
    p.add_argument("--decider", metavar="NAME|FILE", type=decider_text(), help="followers' decider: a baseline (greedy-conn, greedy, expert, nearest, hungarian, shield:NAME), a policy .pt/.onnx, "
                        "or default (the shipped policy; what it is when left out)")
    p.add_argument("--rho", type=real, help="comm range in cells (default 25)")
    p.add_argument("--comm-model", choices=["disk", "los"], help="comm model: disk or line of sight")
    p.add_argument("--los", choices=["sampled", "exact"], help="how --comm-model los finds a wall between two robots: "
                   "the segment sampled every 0.25 cells (the default; can slip past a wall's corner) or exact")
    p.add_argument("--sensor-range", type=real, help="lidar range in cells (default 10)")
    add_episode_rule_arguments(p)
    p.add_argument("--max-ticks", type=integer, help="tick cap (default 3000)")
    if with_policy_overrides:
        p.add_argument("--policy", action="append", metavar="[ROBOT=]FILE", help="policy per robot (repeatable): 2=a.onnx, 3=default (the shipped one); a bare FILE sets every follower")


def run_config_from_args(args: argparse.Namespace) -> RunConfig:
    cfg = (run_config_from_dict(load_toml(args.config), f"config '{args.config}'", base=Path(args.config).parent)
           if args.config is not None else RunConfig())
    ep = cfg.episode
    if args.robots is not None:
        ep = replace(ep, n_robots=args.robots)
    if args.rho is not None:
        ep = replace(ep, comm=replace(ep.comm, rho=args.rho))
    if args.comm_model is not None:
        ep = replace(ep, comm=replace(ep.comm, model=args.comm_model))
    if args.los is not None:
        ep = replace(ep, comm=replace(ep.comm, los=args.los))
    if args.sensor_range is not None:
        ep = replace(ep, sensor=replace(ep.sensor, range=args.sensor_range))
    ep = episode_rules_from_args(args, ep)
    if args.max_ticks is not None:
        ep = replace(ep, max_ticks=args.max_ticks)
    ep.validate()
    kw = {"episode": ep}
    if args.map is not None:
        kw["map"] = args.map
        from worldsim.maps import takes_size

        if args.size is None and cfg.size is not None and not takes_size(args.map):
            kw["size"] = None  # the config's size is for generated maps: std and map files take none
    if args.size is not None:
        kw["size"] = args.size
    if args.seed is not None:
        check_seed_arg(args.seed)
        kw["seed"] = args.seed
    if args.decider is not None:
        kw["decider"] = args.decider
    cfg = replace(cfg, **kw)
    overrides = parse_policy_overrides(getattr(args, "policy", None), cfg.episode.n_robots)
    named_by = {rid: f"[robots.{rid}] in config '{args.config}'" for rid in cfg.robot_policies}
    if overrides:
        pol = dict(cfg.robot_policies)
        if -1 in overrides and args.decider is not None:  # both set every follower: which one was meant?
            raise InputError(f"--decider {args.decider} and --policy {overrides[-1]} both set every follower's decider; "
                             "give one (--policy N=FILE sets one robot's)")
        if -1 in overrides:  # every follower's: the config's [robots.N] tables too (--policy N= still wins)
            cfg = replace(cfg, decider=overrides.pop(-1))
            pol = {}
        pol.update(overrides)
        cfg = replace(cfg, robot_policies=pol)
        named_by.update({rid: f"--policy {rid}={path}" for rid, path in overrides.items()})
    check_robot_ids(cfg, named_by)
    if cfg.episode.n_robots == 1 and cfg.decider:
        # a team of one has no follower to run it, but a bad decider is bad input all the same
        from swarm.deciders import resolve_decider

        resolve_decider(cfg.decider)
    return cfg


def add_runtime_arguments(p: argparse.ArgumentParser) -> None:
    """Flags over the config's ``[runtime]`` table (``None`` = as the config says)."""
    p.add_argument("--mode", choices=["lockstep", "realtime"], help="lockstep (deterministic, default) or realtime ticks")
    p.add_argument("--rate", type=real, metavar="HZ", help="ticks per second in realtime mode (default 10)")
    p.add_argument("--ready-timeout", type=real, help=f"seconds to wait for the robots, at most {MAX_WAIT_S:g} (default 60)")
    p.add_argument("--lost-timeout", type=real, metavar="S",
                   help="realtime: seconds a world whose every robot is lost waits for one to rejoin, then the run "
                        "fails (default 60; 0 waits to the tick cap)")
    p.add_argument("--loss", type=real, help="radio: per-hop datagram loss probability in [0, 1)")
    p.add_argument("--latency-ticks", type=integer, help="radio: ticks of delay per hop")
    p.add_argument("--latency-ms", type=real, help="radio: milliseconds of delay per hop (realtime)")
    p.add_argument("--bitrate", type=integer, help="radio: body bytes one robot may send per tick (0 = no cap)")


def runtime_from_args(args: argparse.Namespace, cfg: RunConfig) -> RunConfig:
    """``cfg`` with the runtime flags that were given on top of its ``[runtime]`` table."""
    given = {k: getattr(args, k) for k in ("mode", "rate", "ready_timeout", "lost_timeout", "loss", "latency_ticks", "latency_ms",
                                         "bitrate")
             if getattr(args, k, None) is not None}
    rt = replace(cfg.runtime, **given)
    try:  # a bad value first: the mode rules below take the values as valid
        rt.validate()
    except InputError as exc:  # name the flag when a flag brought the bad value
        bad = next((k for k in given if f"runtime.{k} " in str(exc)), None)
        if bad is None:
            raise
        raise InputError(str(exc).replace(f"runtime.{bad}", "--" + bad.replace("_", "-"))) from None
    own = cfg.runtime  # a realtime config's rate is moot once --mode lockstep overrides its mode
    if rt.mode == "lockstep" and ("rate" in given or (own.mode == "lockstep" and "rate" in cfg.runtime_keys)):
        # a lockstep run ticks as fast as its robots answer: a rate there would be ignored
        src = "--rate" if "rate" in given else f"rate = {rt.rate:g} in the config's [runtime]"
        raise InputError(f"{src} is for realtime mode only (a lockstep run ticks as fast as the robots answer); "
                         "add --mode realtime (or mode = \"realtime\" in [runtime]), or drop the rate")
    check_latency_in_reach(rt, cfg.episode.max_ticks, given)
    if rt.mode == "lockstep" and rt.latency_ms > 0:
        raise InputError("latency_ms (--latency-ms) is a wall-clock delay and would make a lockstep run "
                         "non-deterministic; in lockstep use latency_ticks (--latency-ticks), or run --mode realtime")
    return replace(cfg, runtime=rt)


def check_latency_in_reach(rt: RuntimeConfig, cap: int, given: Collection[str] = ()) -> None:
    """InputError when one hop's latency (``rt.latency_ticks``, or a realtime ``latency_ms`` at
    ``rt.rate``) is not below the episode's ``cap`` ticks: no datagram would ever arrive. ``given``:
    the settings a flag brought (named as flags), the rest named as the config's."""
    if rt.latency_ticks >= cap:  # even one hop would come due after the last tick
        src = (f"--latency-ticks {rt.latency_ticks}" if "latency_ticks" in given
               else f"latency_ticks = {rt.latency_ticks} in the config's [runtime]")
        raise InputError(f"{src} is not below the episode's tick cap ({cap}): no datagram would "
                         "ever arrive; give fewer ticks per hop (or raise --max-ticks)")
    if rt.mode == "realtime" and rt.latency_ms / 1000.0 * rt.rate >= cap:  # the same, on the clock
        src = (f"--latency-ms {rt.latency_ms:g}" if "latency_ms" in given
               else f"latency_ms = {rt.latency_ms:g} in the config's [runtime]")
        raise InputError(f"{src} is not below the episode's length ({cap} ticks at {rt.rate:g} ticks/s = "
                         f"{cap / rt.rate:g} s): no datagram would ever arrive; give fewer milliseconds per hop "
                         "(or raise --max-ticks)")


TLS_HELP = {
    "router": ("this router's certificate (PEM; it must name the host clients dial) for its tls/ endpoints",
               "the certificate's private key (PEM)",
               "a CA (PEM): turns on mutual TLS, every client must show a certificate it signed"),
    "client": ("with a router that wants mutual TLS: this node's certificate (PEM)",
               "the certificate's private key (PEM)",
               "the CA (PEM) that signed the router's certificate (default: the host's trusted roots)"),
}
TLS_HELP["world"] = tuple(f"{a} (as the router); {b} (with --connect)" for a, b in zip(
    ("its certificate for tls/ --listen endpoints", "the certificate's private key",
     "a CA: mutual TLS for the robots"),
    ("this node's, for a router that wants mutual TLS", "its key",
     "the CA that signed the router's certificate"), strict=True))


def add_tls_arguments(p: argparse.ArgumentParser, role: str) -> None:
    """``--tls-cert``, ``--tls-key``, ``--tls-ca`` for ``tls/`` endpoints
    (:class:`swarm.transport.Tls`); ``role``: "router", "client" or "world" (either)."""
    cert, key, ca = TLS_HELP[role]
    p.add_argument("--tls-cert", metavar="PEM", type=path_text, help=cert)
    p.add_argument("--tls-key", metavar="PEM", type=path_text, help=key)
    p.add_argument("--tls-ca", metavar="PEM", type=path_text, help=ca)


def tls_from_args(args: argparse.Namespace):
    """The :class:`swarm.transport.Tls` of the flags, or None when none is given."""
    from swarm.transport import Tls

    tls = Tls(ca=getattr(args, "tls_ca", None), cert=getattr(args, "tls_cert", None),
              key=getattr(args, "tls_key", None))
    return tls or None


def read_files(args: argparse.Namespace, cfg: RunConfig | None = None) -> dict:
    """Every file a command reads, flag -> path (for :func:`worldsim.errors.distinct_paths`,
    so that no output replaces one): --config, the map (and a ROS yaml's image), each
    robot's policy file, the logins, the router's dictionary and ACL, the TLS files."""
    from swarm.deciders import is_policy_path, split_spec
    from worldsim.errors import map_inputs

    out: dict = {"--config": getattr(args, "config", None)}
    if cfg is not None:
        out |= map_inputs(cfg.map)
        for i in range(1, cfg.episode.n_robots):
            path = split_spec(cfg.decider_for(i) or "")[1]
            if is_policy_path(path):
                out[f"the policy of robot {i}"] = path
    for flag in ("credentials", "auth_dictionary", "acl", "tls_ca", "tls_cert", "tls_key"):
        out[f"--{flag.replace('_', '-')}"] = getattr(args, flag, None)
    return out


def settings_record(cfg: RunConfig, deciders: dict[int, str]) -> dict:
    """A run's settings as its JSON output holds them (``config``): what a rerun needs."""
    import dataclasses

    return {"map": cfg.map, "size": cfg.size, "seed": cfg.seed, "n_robots": cfg.episode.n_robots,
            "deciders": deciders, "episode": dataclasses.asdict(cfg.episode)}


def load_grid(cfg: RunConfig):
    """The run's map (``cfg.map`` at ``cfg.size``); checks that the team fits at the start."""
    from worldsim.maps import make_map

    grid = make_map(cfg.map, seed=cfg.seed, size=cfg.size)
    grid.start_cells(cfg.episode.n_robots)  # raises InputError if the team does not fit
    return grid


def add_recording_arguments(p: argparse.ArgumentParser, what: str) -> None:
    """``--save``, ``--tape`` and ``--rerun-url`` of a node; ``what`` it records."""
    p.add_argument("--save", metavar="FILE.rrd", type=nonempty_text, help=f"record {what} to a Rerun file")
    p.add_argument("--tape", metavar="FILE", type=nonempty_text, help="record the same to a tape, which `swarm launch` gives the nodes it "
                   "starts and turns into Rerun data at the end (the process then never loads Rerun: about 70 MB and "
                   "its logging time less); a node started alone records with --save")
    p.add_argument("--rerun-url", metavar="URL", help="stream to a live Rerun viewer, e.g. rerun+http://HOST:9876/proxy")


def check_recording_paths(args: argparse.Namespace) -> None:
    """``--save`` must name a writable ``.rrd`` file and ``--tape`` a writable file, neither a
    file of another kind: both are refused before the node starts, not when it first writes."""
    from deploy.tape import MAGIC as TAPE_MAGIC
    from deploy.tape import RRD_MAGIC
    from worldsim.errors import check_writable

    if getattr(args, "save", None):
        if not str(args.save).endswith(".rrd"):
            raise InputError(f"--save {args.save!r}: the recording file must end in .rrd")
        check_writable(args.save, "--save", beside=True)  # merges are written beside it and moved in
        _check_replaces_its_kind(args.save, "--save", RRD_MAGIC, "a Rerun recording")
    if getattr(args, "tape", None):
        check_writable(args.tape, "--tape")
        _check_replaces_its_kind(args.tape, "--tape", TAPE_MAGIC, "a swarm tape")


def _check_replaces_its_kind(path, flag: str, magic: bytes, what: str) -> None:
    """An output replaces only what is missing or empty, no regular file, or a file of its own
    kind: ``--save notes.rrd`` replaced a text file with the run's recording."""
    p = Path(path)
    if not p.is_file() or p.stat().st_size == 0:
        return
    try:
        with open(p, "rb") as f:
            head = f.read(len(magic))
    except OSError:  # unreadable: writing it is refused or fails as check_writable says
        return
    if head != magic:
        raise InputError(f"{flag} {str(p)!r} exists and is not {what}, so it is kept; pass another path, or move "
                         "that file first")


def recorder_from_args(args: argparse.Namespace, robot: int | None = None):
    """The node's recorder, on a thread of its own, from ``--tape`` / ``--save`` /
    ``--rerun-url`` (None without them); ``robot`` None is the world node's."""
    if args.tape and (args.save or args.rerun_url):
        raise InputError("--tape is instead of --save and --rerun-url (a tape becomes Rerun data later); give one")
    check_recording_paths(args)
    if args.tape:
        from deploy.background import BackgroundRecorder
        from deploy.tape import RobotTape, WorldTape

        return BackgroundRecorder(WorldTape(args.tape, args.run) if robot is None
                                  else RobotTape(args.tape, args.run, robot))
    if args.save or args.rerun_url:
        from deploy.recording import (
            BackgroundRecorder,
            RecordingOptions,
            RobotRecorder,
            WorldRecorder,
        )

        opts = RecordingOptions(run=args.run, save=Path(args.save) if args.save else None, connect_url=args.rerun_url)
        return BackgroundRecorder(WorldRecorder(opts) if robot is None else RobotRecorder(opts, robot))
    return None


def close_recorder(rec, args: argparse.Namespace) -> None:
    """Close what :func:`recorder_from_args` gave: a write that fails there (a full disk) is an
    InputError naming its flag and file, not a bare OSError."""
    from worldsim.errors import written

    flag = next((f for f in ("tape", "save", "rerun_url") if getattr(args, f, None)), "save")
    with written(getattr(args, flag, None), "--" + flag.replace("_", "-")):
        rec.close()
