"""A scripted robot for medium tests: speaks the runtime protocol, follows waypoints, and
logs every datagram it hears as JSON lines ``{"tick", "src", "hops", "kind"}``.

    python tests/fake_robot.py --id K --run RUN --connect EP --script '[[r, c, wait], ...]' --out FILE
"""

from __future__ import annotations

import argparse
import asyncio
import json

import numpy as np

from swarm.keys import Keys
from swarm.messages import Clock, Datagram, RxBatch, decode, encode
from swarm.protocol import DecideReq, ObsBatch, Plan, RadioPlan, RadioState, TickObs, WorldInfo
from swarm.transport import (
    AsyncQueryable,  # noqa: F401 - imported to check the module loads
    client_config,
    declare_publisher,
    declare_token,
    open_session,
    query,
    subscribe,
)


def line(a, b) -> list[tuple[int, int]]:
    """8-connected straight-ish path from a to b (both included)."""
    out = [tuple(a)]
    r, c = a
    while (r, c) != tuple(b):
        r += int(np.sign(b[0] - r))
        c += int(np.sign(b[1] - c))
        out.append((r, c))
    return out


async def main(a) -> None:
    keys = Keys(a.run)
    script = json.loads(a.script)
    step = 0
    seq = 0
    out = open(a.out, "w")  # noqa: SIM115, ASYNC230
    with open_session(client_config([a.connect], connect_timeout_ms=20000)) as s:
        while True:
            rep = await asyncio.to_thread(query, s, f"{keys.prefix}/world/info", None, timeout_s=1.0)
            if rep and not rep[0].error:
                info = decode(rep[0].payload, WorldInfo)
                break
        pos = tuple(int(x) for x in info.starts[a.id])
        path = np.array([pos], np.int32)
        tx = declare_publisher(s, keys.tx(a.id))
        cmd = declare_publisher(s, keys.cmd(a.id))
        obs = subscribe(s, keys.obs(a.id))
        rx = subscribe(s, keys.rx(a.id))
        clock = subscribe(s, keys.clock)
        await asyncio.sleep(0.05)
        token = declare_token(s, keys.alive(a.id))
        done = asyncio.Event()

        async def body():
            nonlocal path, step, seq, pos
            while True:
                m = decode((await obs.get()).payload, (TickObs, ObsBatch, DecideReq))
                if isinstance(m, ObsBatch):
                    log_rx(m.rx)  # what the medium routed rides on the next batch of a deciding tick
                if not isinstance(m, DecideReq):
                    for o in m.obs if isinstance(m, ObsBatch) else (m,):
                        pos = o.pose
                        rem = path[min(o.path_idx, len(path) - 1):]
                        st = RadioState(tick=o.tick, robot=a.id, path=rem, cells=np.zeros((0, 2), np.int32),
                                        codes=b"", full=b"")
                        tx.put(encode(Datagram(src=a.id, dst=-1, seq=o.tick, tick=o.tick, kind="state", body=encode(st))))
                else:
                    log_rx(m.rx)
                    if step < len(script):
                        r, c, wait = script[step]
                        step += 1
                        cells = line(pos, (r, c)) + [(r, c)] * int(wait)
                    else:
                        cells = [pos] * 5
                    path = np.array(cells, np.int32)
                    radio = Datagram(src=a.id, dst=-1, seq=10**6 + m.seq, tick=m.tick, kind="plan",
                                     body=encode(RadioPlan(tick=m.tick, robot=a.id, path=path)))
                    cmd.put(encode(Plan(tick=m.tick, robot=a.id, seq=m.seq, path=path, goal=tuple(cells[-1]),
                                        index=-1, idle=False, digest="", radio=(radio,))))

        def log_rx(datagrams):
            # "tick": when the medium delivered it (lockstep: routed, see swarm.protocol)
            for d in datagrams:
                out.write(json.dumps({"tick": d.rx_tick, "sent": d.tick, "src": d.src, "hops": d.hops, "kind": d.kind}) + "\n")
            out.flush()

        async def radio():
            while True:
                log_rx(decode((await rx.get()).payload, RxBatch).datagrams)

        async def clk():
            while True:
                if decode((await clock.get()).payload, Clock).done:
                    await asyncio.sleep(0.5)  # let the radio task log what is still queued
                    done.set()
                    return

        tasks = [asyncio.create_task(x()) for x in (body, radio, clk)]
        await done.wait()
        for t in tasks:
            t.cancel()
        token.undeclare()
    out.close()


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--id", type=int)
    ap.add_argument("--run")
    ap.add_argument("--connect")
    ap.add_argument("--script")
    ap.add_argument("--out")
    asyncio.run(main(ap.parse_args()))
