"""The runtime protocol's messages round-trip, and malformed ones are refused."""

from __future__ import annotations

import numpy as np
import pytest

from swarm.messages import Datagram, MessageError, decode, encode, message_types
from swarm.protocol import (
    TX_BATCH_MAX,
    DecideReq,
    ObsBatch,
    Plan,
    RadioPlan,
    RadioState,
    TickObs,
    TxBatch,
    WorldInfo,
    alive_array,
    codes_array,
    wire_label,
)
from worldsim.memory import pack_belief, unpack_belief

CELLS = np.array([[1, 2], [3, 4]], np.int32)
DGRAM = Datagram(src=1, dst=-1, seq=5, tick=3, kind="state", body=b"x", hops=2, rx_tick=3)
OBS = TickObs(tick=3, robot=1, pose=(5, 6), path_idx=2, cells=CELLS, codes=b"\x01\x02", peers=((0, 1), (2, 2)),
              alive=b"\x01\x01\x01", arrived=True, blocked=False, decide=False, rx_seq=7, flush=False)
SAMPLES = {
    "tick_obs": OBS,
    "obs_batch": ObsBatch(robot=1, obs=(OBS, OBS)),
    "decide": DecideReq(tick=3, robot=1, seq=4, rx_seq=8, goal_row=-1, goal_col=-1, rx=(DGRAM, DGRAM)),
    "tx_batch": TxBatch(robot=1, datagrams=(DGRAM,)),
    "plan": Plan(tick=3, robot=1, seq=4, path=CELLS, goal=(3, 4), index=2, idle=False, digest="abc",
                 radio=(Datagram(src=1, dst=-1, seq=6, tick=3, kind="plan", body=b"p"),), decider="policy:a:shield"),
    "radio_state": RadioState(tick=3, robot=1, path=CELLS, cells=CELLS, codes=b"\x01\x01", full=b""),
    "radio_plan": RadioPlan(tick=3, robot=1, path=CELLS),
    "world_info": WorldInfo(run="r1", mode="lockstep", episode="{}", seed=0, height=10, width=10,
                            starts=CELLS, deciders="{}"),
}


def test_every_protocol_type_is_sampled():
    own = {t for t, c in message_types().items() if c.__module__ == "swarm.protocol"}
    assert set(SAMPLES) == own


@pytest.mark.parametrize("tag", sorted(SAMPLES))
def test_round_trip(tag):
    msg = SAMPLES[tag]
    back = decode(encode(msg), type(msg))
    assert back == msg


@pytest.mark.parametrize("tag", sorted(SAMPLES))
def test_truncated_is_refused(tag):
    payload = encode(SAMPLES[tag])
    for cut in range(0, len(payload) - 1, max(1, len(payload) // 10)):
        with pytest.raises(MessageError):
            decode(payload[:cut], type(SAMPLES[tag]))


def test_field_checks():
    with pytest.raises(MessageError):
        codes_array(b"\x01", 2, "x")
    with pytest.raises(MessageError):
        codes_array(b"\x03\x01", 2, "x")
    with pytest.raises(MessageError):  # 0 is "unknown": no cell is seen or said to be that
        codes_array(b"\x01\x00", 2, "x")
    assert codes_array(b"\x01\x02", 2, "x").tolist() == [1, 2]
    with pytest.raises(MessageError):
        alive_array(b"\x01\x02", 2, "x")
    assert alive_array(b"\x01\x00", 2, "x").tolist() == [True, False]


def test_a_plan_names_its_decider_in_printable_text_only():
    import msgpack

    wire = msgpack.unpackb(encode(SAMPLES["plan"]))
    assert wire["decider"] == "policy:a:shield"
    for bad in ("policy:a\n[fake line]", "x\x1b[31m", 7, "p" * 1025):
        wire["decider"] = bad
        with pytest.raises(MessageError, match=r"plan\.decider"):
            decode(msgpack.packb(wire), Plan)
    # what a robot puts there from any policy file's stem is accepted
    for stem in ("a\nb", "\x7f" * 2000, "ok"):
        label = wire_label(f"policy:{stem}")
        assert decode(encode(replace_plan(decider=label)), Plan).decider == label


def replace_plan(**kw):
    p = SAMPLES["plan"]
    fields = {n: getattr(p, n) for n, _ in p._CODECS}
    return Plan(**{**fields, **kw})


def test_belief_packing_round_trip_and_refusals():
    b = np.random.default_rng(0).integers(0, 3, (7, 9)).astype(np.uint8)
    assert (unpack_belief(pack_belief(b), (7, 9)) == b).all()
    with pytest.raises(ValueError):
        unpack_belief(b"not zlib", (7, 9))
    with pytest.raises(ValueError):
        unpack_belief(pack_belief(b), (7, 10))
    with pytest.raises(ValueError, match="expected 56"):  # too many cells: not cut to fit
        unpack_belief(pack_belief(b), (7, 8))
    with pytest.raises(ValueError):
        unpack_belief(pack_belief(np.full((7, 9), 9, np.uint8)), (7, 9))
    with pytest.raises(ValueError, match="codes"):  # 3: the first code past OCCUPIED
        unpack_belief(pack_belief(np.full((7, 9), 3, np.uint8)), (7, 9))


def test_a_tx_batch_holds_at_most_tx_batch_max_datagrams():
    wire = encode(TxBatch(robot=1, datagrams=(DGRAM,) * TX_BATCH_MAX))
    assert len(decode(wire, TxBatch).datagrams) == TX_BATCH_MAX
    with pytest.raises(MessageError, match="more than"):
        TxBatch(robot=1, datagrams=(DGRAM,) * (TX_BATCH_MAX + 1))


def test_an_obs_batch_holds_at_most_tx_batch_max_observations_and_a_plan_one_datagram():
    assert len(decode(encode(ObsBatch(robot=1, obs=(OBS,) * TX_BATCH_MAX)), ObsBatch).obs) == TX_BATCH_MAX
    with pytest.raises(MessageError, match="more than"):
        ObsBatch(robot=1, obs=(OBS,) * (TX_BATCH_MAX + 1))
    with pytest.raises(MessageError, match="more than"):
        Plan(tick=3, robot=1, seq=4, path=CELLS, goal=(3, 4), index=2, idle=False, digest="abc", radio=(DGRAM, DGRAM))


def test_a_world_info_that_decodes_but_cannot_be_used_is_named():
    """Each of these once killed a joining robot (a 10^6-cell side: the map's allocation; the
    JSON: a JSONDecodeError; too few starts: a reshape) or the policy set client."""
    import json

    from swarm.protocol import WorldInfo, world_info_problem

    def info(**kw):
        base = dict(run="r", mode="lockstep", episode=json.dumps({"n_robots": 3}), seed=0, height=30, width=40,
                    starts=np.array([[1, 1], [1, 2], [29, 39]], np.int32), deciders=json.dumps({"2": "nearest"}))
        return WorldInfo(**(base | kw))

    assert world_info_problem(info()) is None
    bad = {
        "each side must be": info(height=10**6, width=10**6),
        "each side must be ": info(height=4),
        "do not parse": info(episode="{not json"),
        "do not parse ": info(episode=json.dumps({"n_robots": 3, "no_such_rule": 1})),
        "do not parse  ": info(episode=json.dumps({"n_robots": 0})),
        "deciders are not a table": info(deciders=json.dumps([1, 2])),
        "deciders are not a table ": info(deciders=json.dumps({"x": "nearest"})),
        "2 start cells for a team of 3": info(starts=np.array([[1, 1], [1, 2]], np.int32)),
        "a start cell off the 30x40 map": info(starts=np.array([[1, 1], [1, 2], [30, 1]], np.int32)),
        "neither lockstep nor realtime": info(mode="other"),
    }
    for why, i in bad.items():
        got = world_info_problem(i)
        assert got is not None and why.strip() in got, (why, got)
