"""Radio-medium forwarding latency: robot tx → medium → peer rx, over Zenoh on loopback.

Processes: a Zenoh router, a world-like forwarder (subscribes ``radio/*/tx``, decodes the
:class:`~swarm.messages.Datagram`, routes it through :class:`~swarm.medium.Medium` with a
2-robot hop matrix, publishes a one-datagram :class:`~swarm.messages.RxBatch` on
``radio/<dst>/rx``) and two robot client processes: robot 0 sends ``--n`` datagrams paced
``--interval-ms`` apart, robot 1 receives them through :class:`~swarm.transport.AsyncSubscriber`
and computes ``rx time - tx time`` (``time.monotonic_ns``, one clock for all processes on
one host). Setups:

* ``world_router``: the forwarder runs on the router's own session (the world node in
  router mode, the design's default).
* ``separate_router``: ``swarm router`` in its own process, the forwarder as a client.
* ``direct``: robot 0 publishes straight to robot 1's key through the router — one Zenoh
  hop, the floor under the medium's two hops.

    python bench/bench_medium_latency.py [--n 2000] [--interval-ms 2] [--out reports]

Writes ``<out>/bench_medium_latency.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import importlib.metadata
import json
import os
import platform
import signal
import struct
import sys
import tempfile
import time
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
import zenoh

REPO = Path(__file__).resolve().parents[1]
EXPRESS = os.environ.get("BENCH_EXPRESS", "0") == "1"  # the runtime's publishers are not express
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from swarm import messages as m  # noqa: E402
from swarm.keys import Keys  # noqa: E402
from swarm.medium import Medium, MediumConfig  # noqa: E402
from swarm.transport import (  # noqa: E402
    Router,
    client_config,
    declare_publisher,
    declare_token,
    loopback_endpoint,
    open_session,
    subscribe,
    subscribe_liveliness,
    wait_matching,
)
from worldsim.comm import hops  # noqa: E402

RUN = "bench"
KEYS = Keys(RUN)
SETUPS = ("world_router", "separate_router", "direct")
WARMUP = 50
ME = str(Path(__file__).resolve())
IDLE_S = 5.0  # the receiver gives up after this long without a datagram
MAX_INTERVAL_MS = 1000.0
MAX_PAD = 65536  # a datagram's body is far below the messages' 1 MiB cap


# ---------------------------------------------------------------------------------------
# robot roles (child processes)
# ---------------------------------------------------------------------------------------


async def _receiver(ep: str, n: int, idle_s: float, key: str) -> None:
    lat_ns: list[int] = []  # send → receiver's Zenoh callback
    loop_ns: list[int] = []  # send → the receiver's event loop has it
    seqs: set[int] = set()
    with open_session(client_config([ep])) as s, subscribe(s, key, maxsize=8192) as sub:
        token = declare_token(s, KEYS.alive(1))
        counters = m.Counters()
        while len(lat_ns) < n:
            try:
                raw = await asyncio.wait_for(sub.get(), idle_s)
            except TimeoutError:
                break
            now = raw.received_ns
            now_loop = time.monotonic_ns()
            batch = m.try_decode(raw.payload, (m.RxBatch, m.Datagram), counters)
            if batch is None:
                continue
            dgs = batch.datagrams if isinstance(batch, m.RxBatch) else (batch,)
            for dg in dgs:
                (sent,) = struct.unpack("<q", dg.body[:8])
                lat_ns.append(now - sent)
                loop_ns.append(now_loop - sent)
                seqs.add(dg.seq)
        token.undeclare()
        missing = sorted(set(range(n)) - seqs)
        result = {
            "lat_ns": lat_ns,
            "loop_ns": loop_ns,
            "missing_seqs": missing,
            "counters": counters.as_dict(),
            "queue": sub.counters,
        }
    sys.stdout.write(json.dumps(result) + "\n")


def _sender(ep: str, n: int, interval_ms: float, key: str, pad: int, cc: str) -> None:
    with open_session(client_config([ep])) as s:
        pub = declare_publisher(s, key, congestion=cc, express=EXPRESS)  # type: ignore[arg-type]
        if not asyncio.run(wait_matching(pub, 10.0)):
            raise SystemExit("sender: nobody subscribed to " + key)
        time.sleep(0.2)
        next_t = time.monotonic()
        for seq in range(n):
            body = struct.pack("<q", time.monotonic_ns()) + b"\x00" * pad
            dg = m.Datagram(src=0, dst=1, seq=seq, tick=seq, kind="state", body=body)
            if "rx" in key:  # direct: the robot 1 format, without a medium
                pub.put(m.encode(m.RxBatch(tick=seq, robot=1, datagrams=(dg,))))
            else:
                pub.put(m.encode(dg))
            next_t += interval_ms / 1000.0
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        time.sleep(0.2)
        pub.undeclare()


# ---------------------------------------------------------------------------------------
# forwarder (the world's radio medium) and orchestration
# ---------------------------------------------------------------------------------------


async def _forward(session: zenoh.Session, proc_ns: list[int], cc: str) -> None:
    medium = Medium(MediumConfig(), np.random.default_rng(0))
    hops_matrix = hops(np.array([[False, True], [True, False]]))
    pubs = {
        r: declare_publisher(session, KEYS.rx(r), congestion=cc, express=EXPRESS)  # type: ignore[arg-type]
        for r in (0, 1)
    }
    counters = m.Counters()
    tick = 0
    with subscribe(session, KEYS.robot_wildcard("tx"), maxsize=8192) as sub:
        try:
            while True:
                raw = await sub.get()
                t0 = time.monotonic_ns()
                dg = m.try_decode(raw.payload, m.Datagram, counters, key=raw.key)
                if dg is None or KEYS.parse(raw.key) != ("tx", dg.src):
                    counters.inc("dropped_spoofed")
                    continue
                medium.submit(tick, dg, hops_matrix)
                for receiver, out in medium.due(tick):
                    batch = m.RxBatch(tick=tick, robot=receiver, datagrams=(out,))
                    pubs[receiver].put(m.encode(batch))
                tick += 1
                proc_ns.append(time.monotonic_ns() - t0)
        finally:
            for p in pubs.values():
                p.undeclare()


@contextlib.asynccontextmanager
async def _child(*args: str, quiet: bool = False) -> AsyncIterator[asyncio.subprocess.Process]:
    """A child process, ended by PID. ``quiet``: its stderr (a router's "listening" and
    "stopped" lines, once per setup) is kept in a file and shown only if it failed."""
    with tempfile.TemporaryFile("w+") as err:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, *args, cwd=REPO, stdout=asyncio.subprocess.PIPE, stderr=err if quiet else None
        )
        try:
            yield proc
        finally:
            if proc.returncode is None:
                os.kill(proc.pid, signal.SIGKILL)
                await proc.wait()
            elif quiet and proc.returncode != 0:
                err.seek(0)
                sys.stderr.write(err.read())


async def _run_setup(setup: str, n: int, interval_ms: float, pad: int, cc: str) -> dict:
    ep = loopback_endpoint()
    proc_ns: list[int] = []
    async with contextlib.AsyncExitStack() as stack:
        if setup == "separate_router":
            router_proc = await stack.enter_async_context(
                _child("-m", "swarm", "router", "--listen", ep, quiet=True)
            )
            assert router_proc.stdout is not None
            await asyncio.wait_for(router_proc.stdout.readline(), 15)  # "listening on ..."
            session = stack.enter_context(open_session(client_config([ep])))
        else:
            session = stack.enter_context(Router([ep])).session
        forwarder = None
        if setup != "direct":
            forwarder = asyncio.create_task(_forward(session, proc_ns, cc))
        alive = stack.enter_context(subscribe_liveliness(session, KEYS.alive(1)))
        rx_key = KEYS.rx(1)
        receiver = await stack.enter_async_context(
            _child(ME, "--role", "receiver", "--connect", ep, "--n", str(n), "--key", rx_key)
        )
        await asyncio.wait_for(alive.get(), 15)
        await asyncio.sleep(0.3)  # let robot 1's subscription reach the router
        tx_key = rx_key if setup == "direct" else KEYS.tx(0)
        sender = await stack.enter_async_context(
            _child(
                ME, "--role", "sender", "--connect", ep, "--n", str(n),
                "--interval-ms", str(interval_ms), "--key", tx_key, "--pad", str(pad),
                "--congestion", cc,
            )
        )  # fmt: skip
        assert receiver.stdout is not None
        line = await asyncio.wait_for(receiver.stdout.readline(), 60 + n * interval_ms / 1000)
        await asyncio.wait_for(sender.wait(), 30)
        await asyncio.wait_for(receiver.wait(), 30)
        if forwarder is not None:
            forwarder.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await forwarder
        if setup == "separate_router":
            session.close()
            os.kill(router_proc.pid, signal.SIGTERM)
            await asyncio.wait_for(router_proc.wait(), 10)
    result = json.loads(line)
    lat = np.array(result["lat_ns"][WARMUP:], dtype=np.float64) / 1e3
    loop = np.array(result["loop_ns"][WARMUP:], dtype=np.float64) / 1e3
    if lat.size == 0:  # no percentile of nothing: the setup failed, and says so rather than a traceback
        raise RuntimeError(f"{setup} ({cc}): {len(result['lat_ns'])} of {n} datagrams arrived, none after the "
                           f"{WARMUP} warm-up ones; no latency to report")
    row = {
        "setup": setup,
        "congestion": cc,
        "sent": n,
        "received": len(result["lat_ns"]),
        "measured": int(lat.size),
        "p50_us": float(np.percentile(lat, 50)),
        "p90_us": float(np.percentile(lat, 90)),
        "p99_us": float(np.percentile(lat, 99)),
        "max_us": float(lat.max()),
        "mean_us": float(lat.mean()),
        "loop_p50_us": float(np.percentile(loop, 50)),
        "loop_p99_us": float(np.percentile(loop, 99)),
        "missing_seqs_first": result["missing_seqs"][:20],
        "receiver_counters": result["counters"],
        "receiver_queue": result["queue"],
    }
    if proc_ns:
        p = np.array(proc_ns[WARMUP:], dtype=np.float64) / 1e3
        row["forwarder_p50_us"] = float(np.percentile(p, 50))
        row["forwarder_p99_us"] = float(np.percentile(p, 99))
    return row


def _markdown(report: dict) -> str:
    lines = [
        f"# Radio medium forwarding latency ({report.get('date', '')})",
        "",
        report.get("header", ""),
        "",
        f"robot 0 tx → medium → robot 1 rx, Zenoh {report['zenoh']} on loopback, "
        f"{report['n']} datagrams ({report['body_bytes']} B body) every "
        f"{report['interval_ms']} ms, first {WARMUP} dropped; {report['cpus']} CPUs "
        f"(1-min load average {report['loadavg_1min_before_after'][0]} before, "
        f"{report['loadavg_1min_before_after'][1]} after: the host is shared, so tails "
        f"are noisy), Python {report['python']}. Times from `time.monotonic_ns` at send "
        "and in the receiver's Zenoh callback.",
        "",
        "| setup | congestion | received | p50 µs | p90 µs | p99 µs | max µs "
        "| in loop p50/p99 µs | forwarder p50/p99 µs |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in report["rows"]:
        fwd = (
            f"{r['forwarder_p50_us']:.0f} / {r['forwarder_p99_us']:.0f}"
            if "forwarder_p50_us" in r
            else "—"
        )
        lines.append(
            f"| {r['setup']} | {r['congestion']} | {r['received']}/{r['sent']} | {r['p50_us']:.0f} | "
            f"{r['p90_us']:.0f} | {r['p99_us']:.0f} | {r['max_us']:.0f} | "
            f"{r['loop_p50_us']:.0f} / {r['loop_p99_us']:.0f} | {fwd} |"
        )
    lines += [
        "",
        "`world_router`: forwarder on the router's own session (world node in router mode). "
        "`separate_router`: `swarm router` process + forwarder client (one more hop). "
        "`direct`: robot to robot through the router, no medium (the floor). "
        "Latency columns stop at the receiver's Zenoh callback; *in loop* stops when the "
        "receiver's asyncio task has the sample (after the `call_soon_threadsafe` hand-over). "
        "Forwarder time: decode + route + encode + put of one datagram. "
        "`block`/`drop`: the publishers' congestion control (Zenoh's `put` default is drop, "
        "which discards after `wait_before_drop` = 1 ms of a full link queue).",
        "",
    ]
    return "\n".join(lines)


def _interval_ms(text: str) -> float:
    """An argparse ``type`` for ``--interval-ms``: a finite number in (0, MAX_INTERVAL_MS]
    (NaN paced nothing and timed out; a negative one was reported as such)."""
    import math

    from worldsim.errors import plain_float, plain_float_error

    v = plain_float(text)  # float() took '1_0' as 10
    if v is None:
        raise argparse.ArgumentTypeError(plain_float_error(text))
    if not (math.isfinite(v) and 0 < v <= MAX_INTERVAL_MS):
        raise argparse.ArgumentTypeError(f"{v} is out of range: use 0 < ms <= {MAX_INTERVAL_MS:g} (the receiver "
                                         f"gives up after {IDLE_S:g} s without a datagram)")
    return v


def main(argv: list[str] | None = None) -> int:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paper import ArgumentParser, at_least, git_commit, header_line, out_stem

    p = ArgumentParser(description=__doc__.split("\n\n")[0])  # the first paragraph: a whole sentence
    p.add_argument("--n", type=at_least(WARMUP + 1, 10**6), default=2000,
                   help=f"datagrams per setup, the first {WARMUP} of them a warm-up that is not counted "
                        f"({WARMUP + 1}..{10**6}; default 2000)")
    p.add_argument("--interval-ms", type=_interval_ms, default=2.0,
                   help=f"milliseconds between two datagrams (0 < ms <= {MAX_INTERVAL_MS:g}; default 2)")
    p.add_argument("--pad", type=at_least(0, MAX_PAD), default=100,
                   help=f"extra body bytes after the timestamp (0..{MAX_PAD}; default 100)")
    p.add_argument("--setups", nargs="+", default=list(SETUPS), choices=SETUPS)
    p.add_argument("--congestion", nargs="+", default=["block", "drop"], choices=("block", "drop"))
    p.add_argument("--out", default=str(REPO / "reports" / "bench_medium_latency"),
                   help="where the report goes: a file stem (NAME.md and NAME.json are written) or a folder")
    p.add_argument("--role", choices=("receiver", "sender"), help=argparse.SUPPRESS)
    p.add_argument("--connect", help=argparse.SUPPRESS)
    p.add_argument("--key", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.role == "receiver":
        asyncio.run(_receiver(args.connect, args.n, IDLE_S, args.key))
        return 0
    if args.role == "sender":
        _sender(args.connect, args.n, args.interval_ms, args.key, args.pad, args.congestion[0])
        return 0
    out = out_stem(args.out, "bench_medium_latency")
    commit = git_commit()
    load_before = os.getloadavg()[0]
    rows = []
    for cc in args.congestion:
        for setup in args.setups:
            try:
                row = asyncio.run(_run_setup(setup, args.n, args.interval_ms, args.pad, cc))
            except RuntimeError as exc:  # a setup that measured nothing: one line, exit 1, no report
                print(f"bench_medium_latency: error: {exc}", file=sys.stderr)
                return 1
            print(
                f"{setup} ({cc}): {row['received']}/{row['sent']} received, "
                f"p50 {row['p50_us']:.0f} us, p99 {row['p99_us']:.0f} us",
                flush=True,
            )
            rows.append(row)
    report = {
        "zenoh": importlib.metadata.version("eclipse-zenoh"),  # the one installed, not the pin's
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "n": args.n,
        "interval_ms": args.interval_ms,
        "body_bytes": 8 + args.pad,
        "warmup_dropped": WARMUP,
        "loadavg_1min_before_after": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "rows": rows,
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "header": header_line(commit),
    }
    out.with_name(out.name + ".json").write_text(json.dumps(report, indent=2) + "\n")
    out.with_name(out.name + ".md").write_text(_markdown(report))
    print(f"wrote {out.with_name(out.name + '.md')}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from paper import script_main

    script_main(main, "bench_medium_latency")
