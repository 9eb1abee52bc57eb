"""Message schema: round trips of every type, and every malformed input → MessageError only."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from swarm import messages as m
from swarm.keys import Keys, parse_key, validate_robot_id, validate_run
from swarm.messages import PROTOCOL_VERSION, MessageError, decode, encode
from worldsim.errors import InputError

SETTINGS = settings(
    max_examples=500,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)


def _cells(*pairs: tuple[int, int]) -> np.ndarray:
    return np.array(pairs, dtype=np.int32).reshape(-1, 2)


DGRAM = m.Datagram(src=1, dst=m.BROADCAST, seq=7, tick=3, kind="state", body=b"\x81\xa1a\x01")

SAMPLES: dict[str, m.Message] = {
    "obs": m.Obs(
        tick=5,
        robot=2,
        pose=(10, 11),
        free=_cells((1, 2), (3, 4), (5, 6)),
        occupied=_cells((0, 0)),
        arrived=True,
        decide=False,
        blocked=False,
    ),
    "cmd": m.Cmd(tick=5, robot=2, path=_cells((1, 1), (1, 2)), goal=(1, 2), seq=4),
    "dgram": m.Datagram(
        src=0, dst=3, seq=1, tick=9, kind="map", body=b"x" * 100, hops=2, rx_tick=11
    ),
    "rx": m.RxBatch(tick=11, robot=3, datagrams=(DGRAM, DGRAM)),
    "clock": m.Clock(tick=12, phase="decide", done=False),
    "metrics": m.Metrics(
        tick=12, coverage=0.25, connected=True, n_components=1, extra={"makespan": 3.5}
    ),
    "status": m.RobotStatus(
        robot=1,
        policy_kind="onnx",
        policy_path="policy/checkpoints/p.onnx",
        tick=-1,
        peers=((0, 1),),
        counters={"received": 10, "dropped_malformed": 2},
    ),
    "policy_swap": m.PolicySwap(path="/tmp/p.onnx"),
    "ack": m.Ack(ok=False, detail="no such file"),
    "leader_goto": m.LeaderGoto(x=40, y=12),
}


def test_samples_cover_every_registered_type() -> None:
    # the runtime protocol's own types (swarm.protocol) are sampled in tests/test_protocol.py
    own = {tag for tag, cls in m.message_types().items() if cls.__module__ == m.__name__}
    assert set(SAMPLES) == own


@pytest.mark.parametrize("tag", sorted(SAMPLES))
def test_round_trip(tag: str) -> None:
    msg = SAMPLES[tag]
    payload = encode(msg)
    back = decode(payload, type(msg))
    assert type(back) is type(msg)
    assert back == msg
    assert encode(back) == payload
    assert decode(payload) == msg  # no expected type


def test_empty_and_default_fields_round_trip() -> None:
    obs = m.Obs(
        tick=0,
        robot=0,
        pose=(0, 0),
        free=[],
        occupied=np.zeros((0, 2), np.int64),
        arrived=False,
        decide=True,
        blocked=False,
    )
    back = decode(encode(obs), m.Obs)
    assert back.free.shape == (0, 2) and back.free.dtype == np.int32
    metrics = m.Metrics(tick=1, coverage=1, connected=False, n_components=2)
    assert decode(encode(metrics)).extra == {}
    assert isinstance(decode(encode(metrics)).coverage, float)
    empty = m.RxBatch(tick=0, robot=0, datagrams=[])
    assert decode(encode(empty)).datagrams == ()


def test_cells_are_compact_read_only_int32() -> None:
    n = 5000
    cells = np.random.default_rng(0).integers(0, 1024, size=(n, 2))
    obs = m.Obs(
        tick=1,
        robot=0,
        pose=(1, 1),
        free=cells,
        occupied=[],
        arrived=False,
        decide=False,
        blocked=False,
    )
    payload = encode(obs)
    assert 8 * n <= len(payload) < 8 * n + 200  # raw bytes, not msgpack ints
    back = decode(payload, m.Obs)
    assert back.free.dtype == np.int32 and back.free.shape == (n, 2)
    np.testing.assert_array_equal(back.free, cells)
    assert not back.free.flags.writeable
    assert not obs.free.flags.writeable
    cells[0, 0] = 999_999  # the message copied the caller's array
    assert obs.free[0, 0] != 999_999


def test_expected_type_mismatch() -> None:
    with pytest.raises(MessageError, match="expected cmd"):
        decode(encode(SAMPLES["obs"]), m.Cmd)
    assert decode(encode(SAMPLES["obs"]), (m.Cmd, m.Obs)) == SAMPLES["obs"]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"tick": True}, "expected an int"),
        ({"tick": -1}, "outside"),
        ({"tick": 1.0}, "expected an int"),
        ({"robot": 70000}, "outside"),
        ({"pose": (1,)}, "pair"),
        ({"pose": (1, -2)}, "outside"),
        ({"free": [[1.5, 2.0]]}, r"\(n, 2\) int"),
        ({"free": [[1, 2, 3]]}, r"\(n, 2\) int"),
        ({"free": [[-1, 2]]}, r"\[0, 2\*\*31"),
        ({"free": [[2**32 + 5, 0]]}, r"\[0, 2\*\*31"),  # int32 would wrap it to cell (5, 0)
        ({"occupied": np.array([[0, 2**31]], np.int64)}, r"\[0, 2\*\*31"),
        ({"free": [[True, False]]}, r"\(n, 2\) int"),
        ({"arrived": 1}, "expected a bool"),
    ],
)
def test_constructor_validates(kwargs: dict[str, Any], match: str) -> None:
    base = {
        "tick": 1,
        "robot": 0,
        "pose": (0, 0),
        "free": [],
        "occupied": [],
        "arrived": False,
        "decide": False,
        "blocked": False,
    }
    with pytest.raises(MessageError, match=match):
        m.Obs(**{**base, **kwargs})


def test_cells_beyond_int32_are_refused_not_wrapped() -> None:
    """A coordinate past int32 is refused, not cast: 2**32 + 5 would come out as cell 5,
    inside the map, and 2**31 as a negative one."""
    for bad in (2**32 + 5, 2**31, 2**40):
        with pytest.raises(MessageError, match=r"\[0, 2\*\*31 - 1\]"):
            m.Cells().check(np.array([[bad, 0]]), "x")
        with pytest.raises(MessageError, match=r"\[0, 2\*\*31 - 1\]"):
            m.Cells().check(np.array([[0, bad]], np.uint64), "x")
    np.testing.assert_array_equal(m.Cells().check(np.array([[2**31 - 1, 0]]), "x"), [[2**31 - 1, 0]])


def test_the_largest_tick_leaves_int32_room_to_add_to() -> None:
    """MAX_TICK's promise: ticks are kept in int32 arrays and added to (a robot's tick + 1,
    an episode's ticks on top of it), so the largest tick a message may carry lies below
    int32's range by more than any episode's length (at most MAX_TICKS)."""
    from worldsim.config import MAX_TICKS

    assert MAX_TICKS < m.MAX_TICK
    assert m.MAX_TICK + MAX_TICKS <= m.INT31
    heard = np.full(3, m.MAX_TICK, np.int32)
    assert int((heard + np.int32(MAX_TICKS)).min()) == m.MAX_TICK + MAX_TICKS  # no wrap
    with pytest.raises(MessageError, match="outside"):
        m.Datagram(src=0, dst=-1, seq=0, tick=m.MAX_TICK + 1, kind="state", body=b"")


def test_constructor_validates_floats_and_names() -> None:
    for bad in (math.nan, math.inf, -math.inf, True, "0.5"):
        with pytest.raises(MessageError):
            m.Metrics(tick=0, coverage=bad, connected=True, n_components=1)
    with pytest.raises(MessageError):
        m.Metrics(tick=0, coverage=0.1, connected=True, n_components=1, extra={"x": math.nan})
    with pytest.raises(MessageError, match="does not match"):
        m.Datagram(src=0, dst=-1, seq=0, tick=0, kind="Bad Kind", body=b"")
    with pytest.raises(MessageError, match="outside"):
        m.Datagram(src=0, dst=-2, seq=0, tick=0, kind="state", body=b"")
    with pytest.raises(MessageError, match="expected Datagram"):
        m.RxBatch(tick=0, robot=0, datagrams=[SAMPLES["ack"]])


def test_encode_rejects_oversize_and_foreign_objects() -> None:
    big = m.Datagram(src=0, dst=-1, seq=0, tick=0, kind="map", body=b"x" * m.MAX_MESSAGE_BYTES)
    with pytest.raises(MessageError, match="limit"):
        encode(big)
    with pytest.raises(MessageError, match="not a registered"):
        encode(object())  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------
# Malformed payloads, class by class
# ---------------------------------------------------------------------------------------


def _envelope(msg: m.Message) -> dict[str, Any]:
    return msgpack.unpackb(encode(msg), raw=False)


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def test_truncated_payloads() -> None:
    for tag, msg in SAMPLES.items():
        payload = encode(msg)
        for cut in range(len(payload)):
            with pytest.raises(MessageError):
                decode(payload[:cut])
        assert decode(payload) == msg, tag


def test_trailing_bytes() -> None:
    with pytest.raises(MessageError, match="not msgpack"):
        decode(encode(SAMPLES["clock"]) + b"\x00")


def test_oversize_is_refused_before_unpacking(monkeypatch: pytest.MonkeyPatch) -> None:
    def boom(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("unpackb must not run on an oversize payload")

    monkeypatch.setattr(msgpack, "unpackb", boom)
    with pytest.raises(MessageError, match="exceeds"):
        decode(b"\x00" * (m.MAX_MESSAGE_BYTES + 1))
    with pytest.raises(MessageError, match="exceeds"):
        decode(b"\x80" * 64, max_bytes=32)


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xc1",  # never-used msgpack byte
        _pack([1, 2, 3]),
        _pack("obs"),
        _pack(None),
        _pack({1: 2}),  # non-str key
        b"\x81\xa1v\xa2\xff\xfe",  # invalid utf-8
        b"\x91" * 5000 + b"\xc0",  # nesting far deeper than msgpack's stack
        _pack(msgpack.ExtType(5, b"\x00")),
        b"\xd6\xff\x00\x00\x00\x01",  # msgpack timestamp ext
        b"\xdd\xff\xff\xff\xff",  # array32 claiming 4G items
    ],
    ids=["empty", "c1", "list", "str", "nil", "intkey", "utf8", "deep", "ext", "timestamp", "huge"],
)
def test_not_a_message(payload: bytes) -> None:
    with pytest.raises(MessageError):
        decode(payload)


def test_not_bytes() -> None:
    with pytest.raises(MessageError, match="must be bytes"):
        decode("obs")  # type: ignore[arg-type]
    assert decode(bytearray(encode(SAMPLES["ack"]))) == SAMPLES["ack"]
    assert decode(memoryview(encode(SAMPLES["ack"]))) == SAMPLES["ack"]


@pytest.mark.parametrize("version", [0, PROTOCOL_VERSION - 1, PROTOCOL_VERSION + 1, str(PROTOCOL_VERSION), True, float(PROTOCOL_VERSION), None])
def test_wrong_version(version: Any) -> None:
    env = _envelope(SAMPLES["clock"])
    env["v"] = version
    with pytest.raises(MessageError, match="protocol version"):
        decode(_pack(env))
    del env["v"]
    with pytest.raises(MessageError, match="protocol version"):
        decode(_pack(env))


@pytest.mark.parametrize("tag", ["nope", 3, None, b"obs", ""])
def test_unknown_type(tag: Any) -> None:
    env = _envelope(SAMPLES["clock"])
    env["t"] = tag
    with pytest.raises(MessageError, match="unknown message type"):
        decode(_pack(env))


def test_missing_and_extra_fields() -> None:
    for msg in SAMPLES.values():
        env = _envelope(msg)
        for name in [k for k in env if k not in ("v", "t")]:
            short = {k: v for k, v in env.items() if k != name}
            with pytest.raises(MessageError, match="missing fields"):
                decode(_pack(short))
        env["bogus"] = 1
        with pytest.raises(MessageError, match="unexpected fields"):
            decode(_pack(env))


WRONG_TYPES = [
    ("clock", "tick", True),
    ("clock", "tick", 1.0),
    ("clock", "tick", -5),
    ("clock", "tick", 2**64 - 1),
    ("clock", "tick", "3"),
    ("clock", "done", 1),
    ("clock", "done", None),
    ("clock", "phase", b"decide"),
    ("clock", "phase", "x" * 33),
    ("metrics", "coverage", math.nan),
    ("metrics", "coverage", math.inf),
    ("metrics", "coverage", 1),  # ints are not floats on the wire
    ("metrics", "connected", 0),
    ("metrics", "extra", {"a": math.nan}),
    ("metrics", "extra", {"a": 1}),
    ("metrics", "extra", [1.0]),
    ("metrics", "extra", {"a": True}),
    ("dgram", "src", -1),
    ("dgram", "dst", -2),
    ("dgram", "body", "text"),
    ("dgram", "body", [1, 2]),
    ("dgram", "kind", "Upper"),
    ("dgram", "hops", False),
    ("status", "peers", [[1]]),
    ("status", "peers", [[1, 2, 3]]),
    ("status", "peers", [[1, True]]),
    ("status", "peers", [[1, -1]]),
    ("status", "peers", [(1, 2.0)]),
    ("status", "peers", {"1": 2}),
    ("status", "counters", {"a": 1.5}),
    ("status", "counters", {"a": False}),
    ("status", "tick", -2),
    ("leader_goto", "x", -1),
    ("leader_goto", "x", 1.5),
    ("cmd", "goal", [1]),
    ("cmd", "goal", [1, 2, 3]),
    ("cmd", "goal", [True, 2]),
    ("cmd", "goal", [1, -2]),
    ("cmd", "goal", "1,2"),
    ("rx", "datagrams", [{"src": 0}]),
    ("rx", "datagrams", [1]),
    ("rx", "datagrams", "x"),
]


@pytest.mark.parametrize(("tag", "field", "value"), WRONG_TYPES)
def test_wrong_field_types(tag: str, field: str, value: Any) -> None:
    env = _envelope(SAMPLES[tag])
    env[field] = value
    with pytest.raises(MessageError):
        decode(_pack(env))


def _with_cells(field: str, wire: Any) -> bytes:
    env = _envelope(SAMPLES["obs"])
    env[field] = wire
    return _pack(env)


@pytest.mark.parametrize(
    "wire",
    [
        [3, b"\x00" * 23],  # one byte short
        [3, b"\x00" * 25],  # one byte long
        [1, b""],
        [0, b"\x00" * 8],
        [-1, b""],
        [True, b"\x00" * 8],
        [1.0, b"\x00" * 8],
        [1, "\x00" * 8],  # str, not bytes
        [1, b"\x00" * 8, 0],
        [[1, 2]],  # a list of pairs is not the wire format
        b"\x00" * 8,
        [1, b"\xff\xff\xff\xff\x00\x00\x00\x00"],  # row = -1
        [m.MAX_MESSAGE_BYTES, b""],  # count beyond the limit
    ],
)
def test_bad_cell_arrays(wire: Any) -> None:
    with pytest.raises(MessageError):
        decode(_with_cells("free", wire))


def test_nested_datagram_errors_name_the_field() -> None:
    env = _envelope(SAMPLES["rx"])
    env["datagrams"][1]["seq"] = -3
    with pytest.raises(MessageError, match=r"datagrams\[1\]\.seq"):
        decode(_pack(env))


def test_counters_and_try_decode() -> None:
    c = m.Counters("received")
    assert c["received"] == 0 and c["other"] == 0
    assert c.inc("received") == 1 and c.inc("dropped_malformed", 2) == 2
    assert c.as_dict() == {"received": 1, "dropped_malformed": 2}
    assert m.try_decode(b"junk", m.Obs, c) is None
    assert c["dropped_malformed"] == 3
    assert m.try_decode(encode(SAMPLES["ack"]), m.Ack, c) == SAMPLES["ack"]


# ---------------------------------------------------------------------------------------
# Property tests: nothing but MessageError, ever
# ---------------------------------------------------------------------------------------


def _decode_or_message_error(payload: bytes) -> None:
    try:
        msg = decode(payload)
    except MessageError:
        return
    # whatever decodes must be a valid message that re-encodes and decodes the same
    assert decode(encode(msg)) == msg


@SETTINGS
@given(st.binary(max_size=256))
def test_random_bytes(payload: bytes) -> None:
    _decode_or_message_error(payload)


ENCODED = [encode(msg) for msg in SAMPLES.values()]


@SETTINGS
@given(
    st.sampled_from(ENCODED),
    st.lists(
        st.tuples(
            st.sampled_from(["flip", "set", "insert", "delete", "truncate"]),
            st.integers(0, 10_000),
            st.integers(0, 255),
        ),
        min_size=1,
        max_size=4,
    ),
)
def test_random_byte_mutations(payload: bytes, edits: list[tuple[str, int, int]]) -> None:
    buf = bytearray(payload)
    for op, pos, value in edits:
        i = pos % max(len(buf), 1)
        if op == "flip" and buf:
            buf[i] ^= 1 << (value % 8)
        elif op == "set" and buf:
            buf[i] = value
        elif op == "insert":
            buf.insert(i, value)
        elif op == "delete" and buf:
            del buf[i]
        elif op == "truncate":
            del buf[i:]
    _decode_or_message_error(bytes(buf))


MSGPACK_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=40)
    | st.binary(max_size=40),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)


@SETTINGS
@given(st.sampled_from(sorted(SAMPLES)), st.data())
def test_random_field_values(tag: str, data: st.DataObject) -> None:
    env = _envelope(SAMPLES[tag])
    names = sorted(env)
    for _ in range(data.draw(st.integers(1, 3))):
        name = data.draw(st.sampled_from([*names, "extra_field"]))
        if data.draw(st.booleans()) and name in env:
            del env[name]
        else:
            env[name] = data.draw(MSGPACK_VALUES)
    _decode_or_message_error(_pack(env))


@SETTINGS
@given(
    tick=st.integers(0, m.MAX_TICK),  # ticks stop at MAX_TICK (int32 arrays hold them)
    robot=st.integers(0, m.MAX_ROBOT_ID),
    cells=st.lists(st.tuples(st.integers(0, 2**31 - 1), st.integers(0, 2**31 - 1)), max_size=20),
    flags=st.tuples(st.booleans(), st.booleans(), st.booleans()),
    body=st.binary(max_size=64),
    dst=st.integers(-1, m.MAX_ROBOT_ID),
)
def test_random_valid_messages_round_trip(
    tick: int,
    robot: int,
    cells: list[tuple[int, int]],
    flags: tuple[bool, bool, bool],
    body: bytes,
    dst: int,
) -> None:
    obs = m.Obs(
        tick=tick,
        robot=robot,
        pose=(robot, robot),
        free=cells,
        occupied=cells[::-1],
        arrived=flags[0],
        decide=flags[1],
        blocked=flags[2],
    )
    assert decode(encode(obs), m.Obs) == obs
    dg = m.Datagram(src=robot, dst=dst, seq=tick, tick=tick, kind="state", body=body)
    batch = m.RxBatch(tick=tick, robot=robot, datagrams=[dg])
    assert decode(encode(batch), m.RxBatch) == batch


# ---------------------------------------------------------------------------------------
# Keys
# ---------------------------------------------------------------------------------------


def test_keys_build_and_parse() -> None:
    k = Keys("demo-1_a")
    assert k.prefix == "swarm/demo-1_a"
    built = {
        "obs": k.obs(3),
        "cmd": k.cmd(3),
        "tx": k.tx(3),
        "rx": k.rx(3),
        "alive": k.alive(3),
        "status": k.status(3),
        "policy": k.policy(3),
    }
    assert built["tx"] == "swarm/demo-1_a/radio/3/tx"
    assert built["obs"] == "swarm/demo-1_a/body/3/obs"
    assert built["alive"] == "swarm/demo-1_a/robot/3/alive"
    for kind, key in built.items():
        assert k.parse(key) == (kind, 3)
    assert k.clock == "swarm/demo-1_a/world/clock"
    for kind in ("clock", "metrics", "control", "world_alive", "info"):
        assert k.parse(getattr(k, kind)) == (kind, None)
    assert k.world_alive == "swarm/demo-1_a/world/alive"
    assert k.robot_wildcard("tx") == "swarm/demo-1_a/radio/*/tx"
    assert parse_key("swarm/other/radio/0/rx") == ("other", "rx", 0)


@pytest.mark.parametrize(
    "key",
    [
        "swarm/demo/radio/x/tx",
        "swarm/demo/radio/01/tx",
        "swarm/demo/radio/-1/tx",
        "swarm/demo/radio/3/cmd",
        "swarm/demo/world/nope",
        "swarm/demo/radio/99999999/tx",
        "swarm/demo/radio/65536/tx",
        "swarm/demo/radio/3/tx/more",
        "swarm",
        "",
        "other/demo/world/clock",
        "swarm/demo",
        "swarm/de*mo/world/clock",
    ],
)
def test_bad_keys(key: str) -> None:
    with pytest.raises(InputError):
        parse_key(key)


def test_key_validation() -> None:
    for bad in ("", "a/b", "a*", "a b", "$x", "x" * 65):
        with pytest.raises(InputError, match="run id"):
            validate_run(bad)
    with pytest.raises(InputError, match="belongs to run"):
        Keys("a").parse("swarm/b/world/clock")
    for bad in (-1, True, 1.0, 70000):
        with pytest.raises(InputError, match="robot id"):
            validate_robot_id(bad)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="unknown robot key kind"):
        Keys("a").robot_key("nope", 1)
    with pytest.raises(InputError, match="unknown robot key kind"):
        Keys("a").robot_wildcard("nope")
    assert validate_robot_id(65535) == 65535
    assert Keys("a").parse("swarm/a/radio/65535/tx") == ("tx", 65535)


@pytest.mark.parametrize("tag", sorted(SAMPLES))
def test_trusted_construction_equals_the_checked_one(tag: str) -> None:
    msg = SAMPLES[tag]
    fields = {n: getattr(msg, n) for n, _ in type(msg)._CODECS}
    fast = type(msg).trusted(**fields)
    assert fast == msg and encode(fast) == encode(msg)
    assert decode(encode(fast)) == msg


def test_trusted_construction_fills_defaults_and_refuses_wrong_fields() -> None:
    d = m.Datagram.trusted(src=1, dst=-1, seq=2, tick=3, kind="state", body=b"x")
    assert (d.hops, d.rx_tick) == (0, -1)
    assert d == m.Datagram(src=1, dst=-1, seq=2, tick=3, kind="state", body=b"x")
    with pytest.raises(MessageError, match=r"missing fields \['body'\]"):
        m.Datagram.trusted(src=1, dst=-1, seq=2, tick=3, kind="state")
    with pytest.raises(MessageError, match=r"unexpected fields \['colour'\]"):
        m.Datagram.trusted(src=1, dst=-1, seq=2, tick=3, kind="state", body=b"x", colour=1)


def test_a_dropped_message_is_said_once_at_warning_then_at_debug_and_always_counted(caplog):
    """At the default level a node said nothing of what it dropped (DEBUG only); a flood must
    not flood the log either."""
    import logging

    from swarm.messages import Counters

    c = Counters("dropped_malformed")
    logger = logging.getLogger("swarm.test_drops")
    with caplog.at_level(logging.DEBUG, logger="swarm.test_drops"):
        for k in range(5):
            c.drop("dropped_malformed", logger, "dropped a malformed datagram: %s", f"bad {k}")
        c.drop("dropped_malformed", logger, "dropped a malformed clock message: %s", "worse")
    assert c["dropped_malformed"] == 6
    levels = [(r.levelname, r.getMessage()) for r in caplog.records]
    assert levels[0] == ("WARNING", "dropped a malformed datagram: bad 0; further ones are counted in "
                                    "dropped_malformed and logged at DEBUG")
    assert [lv for lv, _ in levels[1:5]] == ["DEBUG"] * 4 and levels[5][0] == "WARNING"
