"""The compiled codecs of swarm.messages (``_fast_encoder``, ``_fast_decoder``) against their
slow twin, the generic field-by-field walk (``_to_map``, ``_from_map``): the same bytes out,
the same messages in, and never a map accepted that the walk refuses."""

from __future__ import annotations

import dataclasses
from typing import Annotated, Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_messages import MSGPACK_VALUES
from test_messages import SAMPLES as OWN_SAMPLES
from test_protocol import SAMPLES as PROTOCOL_SAMPLES

from swarm import messages as m
from swarm.messages import PROTOCOL_VERSION, MessageError, decode, encode

SAMPLES: dict[str, m.Message] = {**OWN_SAMPLES, **PROTOCOL_SAMPLES}
SETTINGS = settings(max_examples=400, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])


def _slow_envelope(msg: m.Message) -> dict[str, Any]:
    env: dict[str, Any] = {"v": PROTOCOL_VERSION, "t": msg.TAG}
    env.update(m._to_map(msg))
    return env


def _slow(cls: type[m.Message], env: dict[str, Any]) -> m.Message | MessageError:
    try:
        return m._from_map(cls, env, cls.TAG, skip=frozenset({"v", "t"}))
    except MessageError as exc:
        return exc


def _same(a: m.Message, b: m.Message) -> None:
    """Equal, and field by field of the same types (tuples stay tuples, arrays read-only int32)."""
    assert type(a) is type(b)
    assert a == b
    for name, _ in a._CODECS:
        x, y = getattr(a, name), getattr(b, name)
        assert type(x) is type(y), name
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype == np.int32 and x.shape == y.shape and not x.flags.writeable and not y.flags.writeable
        if isinstance(x, tuple):
            for u, v in zip(x, y, strict=True):
                if isinstance(u, m.Message):
                    _same(u, v)
                else:
                    assert type(u) is type(v), name


def test_every_registered_type_is_sampled() -> None:
    assert set(SAMPLES) == set(m.message_types())


@pytest.mark.parametrize("tag", sorted(SAMPLES))
def test_the_compiled_encoder_writes_the_walks_bytes(tag: str) -> None:
    msg = SAMPLES[tag]
    fast = m._fast_encoder(type(msg), True)(msg)
    slow = _slow_envelope(msg)
    assert list(fast) == list(slow)  # the same keys in the same order: the same bytes
    assert msgpack.packb(fast, use_bin_type=True) == msgpack.packb(slow, use_bin_type=True) == encode(msg)


@pytest.mark.parametrize("tag", sorted(SAMPLES))
def test_the_compiled_decoder_builds_the_walks_message(tag: str) -> None:
    msg = SAMPLES[tag]
    env = msgpack.unpackb(encode(msg), raw=False)
    fast = m._fast_decoder(type(msg), True)(env)
    slow = _slow(type(msg), env)
    assert fast is not None and not isinstance(slow, MessageError)
    _same(fast, slow)
    _same(fast, msg)


def test_the_compiled_codecs_are_the_ones_in_use() -> None:
    """decode() takes the compiled path for a valid message (the walk is never entered) and
    encode() the compiled encoder, so the tests above test what runs."""
    msg = SAMPLES["obs_batch"]
    payload = encode(msg)
    walked = []
    real = m._from_map
    try:
        m._from_map = lambda *a, **k: walked.append(a) or real(*a, **k)  # type: ignore[assignment]
        assert decode(payload) == msg
        assert walked == []
        env = msgpack.unpackb(payload, raw=False)
        env["robot"] = -1
        with pytest.raises(MessageError, match=r"obs_batch\.robot: -1 is outside"):
            decode(msgpack.packb(env, use_bin_type=True))
        assert len(walked) == 1  # refused by the compiled path, explained by the walk
    finally:
        m._from_map = real  # type: ignore[assignment]


def _check_mutation(cls: type[m.Message], env: dict[str, Any]) -> None:
    """The compiled decoder accepts only what the walk accepts, and then builds its message;
    decode() gives the walk's answer either way."""
    slow = _slow(cls, env)
    try:
        fast = m._fast_decoder(cls, True)(env)
    except (MessageError, TypeError, ValueError, OverflowError):
        fast = None
    if fast is not None:
        assert not isinstance(slow, MessageError), f"compiled accepted what the walk refuses: {slow}"
        _same(fast, slow)
    payload = msgpack.packb(env, use_bin_type=True)
    if isinstance(slow, MessageError):
        with pytest.raises(MessageError) as err:
            decode(payload, cls)
        if not str(err.value).startswith("not msgpack"):  # msgpack's own limits come first
            assert str(err.value) == str(slow)
    else:
        _same(decode(payload, cls), slow)


def _nested_fields(env: dict[str, Any]) -> list[tuple[dict[str, Any], str]]:
    """(map, key) of every field, the fields of nested messages included."""
    out = []
    for k, v in env.items():
        out.append((env, k))
        if isinstance(v, list):
            out += [pair for item in v if isinstance(item, dict) for pair in _nested_fields(item)]
    return out


EDGE_LIST = [
    0, 1, -1, 2, 7, 2**31 - 1, 2**31, 2**63 - 1, 2**63, -(2**63), 65535, 65536, True, False,
    0.0, 1.5, float("nan"), float("inf"), "", "a", "state", "plan", "A", "x" * 5000, b"", b"\x01" * 8,
    b"\xff" * 8, [], [0], [1, 2], [1, b"\x00" * 8], [1, b"\xff" * 8], [2, b"\x00" * 8], [[0, 1]], [[0, 1, 2]],
    [[True, 1]], [[-1, 1]], {}, {"a": 1.0}, {"a": 1}, None,
    -2, float("-inf"), -0.0, "a!", "a\n", "ok\n", "state\n", "\x7f", "\u2028", [1, 2, 3], [1, b"\x00" * 8, 0],
    [0, b""], [0, b"", 0], [True, b"\x00" * 8], [1.0, b"\x00" * 8], "\x00" * 8,
]
EDGE_VALUES = st.sampled_from(EDGE_LIST)


@pytest.mark.parametrize("tag", sorted(SAMPLES))
def test_every_field_at_every_edge_agrees_with_the_walk(tag: str) -> None:
    """Each field of the sample (nested ones too) set in turn to each edge value: bounds
    either side, bools for ints, non-finite floats, names off their pattern, short or long
    cell bytes, bad pairs, wrong containers."""
    cls = type(SAMPLES[tag])
    n_fields = len(_nested_fields(msgpack.unpackb(encode(SAMPLES[tag]), raw=False)))
    refused = 0
    for f in range(n_fields):
        for value in EDGE_LIST:
            env = msgpack.unpackb(encode(SAMPLES[tag]), raw=False)
            d, k = _nested_fields(env)[f]
            if d is env and k in ("v", "t"):
                continue
            d[k] = value
            _check_mutation(cls, env)
            refused += isinstance(_slow(cls, env), MessageError)
    assert refused > 0


def _fields(cls: type[m.Message], env: dict[str, Any]) -> list[tuple[dict[str, Any], str, m.Codec]]:
    """(map, key, codec) of every field, nested messages' fields included."""
    out = []
    for name, codec in cls._CODECS:
        out.append((env, name, codec))
        if type(codec) is m.MessageList and isinstance(env.get(name), list):
            out += [f for item in env[name] if isinstance(item, dict) for f in _fields(codec.cls, item)]
    return out


def _int_limits(c: m.Int) -> list[int]:
    return [c.lo, c.hi, c.lo - 1, c.hi + 1]


def _limit_values(codec: m.Codec, value: Any) -> list[Any]:
    """Values at and just past a field's own limits: ints at lo and hi and one past each
    (those of a cell's coordinates and of each side of a pair too), strings of max_len and
    max_len + 1 characters, a valid string with a character its pattern refuses at the end,
    nested lists of max_len and max_len + 1 items."""
    if type(codec) is m.Int:
        return _int_limits(codec)
    if type(codec) is m.Cell:
        return [[x, 0] for x in _int_limits(m.COORD)] + [[0, x] for x in _int_limits(m.COORD)]
    if type(codec) is m.Pairs:
        return ([[[x, codec.second.lo]] for x in _int_limits(codec.first)]
                + [[[codec.first.lo, x]] for x in _int_limits(codec.second)])
    if type(codec) is m.Str:
        fill = value[:1] if isinstance(value, str) and value else "a"
        return [fill * codec.max_len, fill * (codec.max_len + 1), f"{value}\n", f"{value}!"]
    if type(codec) is m.MessageList and isinstance(value, list) and value:
        return [value[:1] * codec.max_len, value[:1] * (codec.max_len + 1)]
    return []


@pytest.mark.parametrize("tag", sorted(SAMPLES))
def test_every_field_at_its_own_limits_agrees_with_the_walk(tag: str) -> None:
    cls = type(SAMPLES[tag])
    n_fields = len(_fields(cls, msgpack.unpackb(encode(SAMPLES[tag]), raw=False)))
    for f in range(n_fields):
        env = msgpack.unpackb(encode(SAMPLES[tag]), raw=False)
        _, name, codec = _fields(cls, env)[f]
        for value in _limit_values(codec, _fields(cls, env)[f][0][name]):
            env = msgpack.unpackb(encode(SAMPLES[tag]), raw=False)
            d, k, _ = _fields(cls, env)[f]
            d[k] = value
            _check_mutation(cls, env)


def test_limits_above_the_message_size_limit_are_kept_by_both() -> None:
    """With a larger max_bytes the codecs' own limits (cells per array, bytes per field)
    can be reached; both paths refuse one past them, with the walk's words."""
    from swarm.protocol import RadioPlan

    n = m.CELLS.max_cells + 1
    env = {"v": PROTOCOL_VERSION, "t": "radio_plan", "tick": 1, "robot": 1, "path": [n, b"\x00" * (8 * n)]}
    assert m._fast_decoder(RadioPlan, True)(env) is None
    with pytest.raises(MessageError, match=f"cell count must be an int in \\[0, {n - 1}\\]"):
        decode(msgpack.packb(env, use_bin_type=True), RadioPlan, max_bytes=4 << 20)
    big = b"x" * (m.MAX_MESSAGE_BYTES + 1)
    env = {"v": PROTOCOL_VERSION, "t": "dgram", "src": 1, "dst": -1, "seq": 1, "tick": 1, "kind": "state", "body": big,
           "hops": 0, "rx_tick": -1}
    assert m._fast_decoder(m.Datagram, True)(env) is None
    with pytest.raises(MessageError, match="bytes is longer than"):
        decode(msgpack.packb(env, use_bin_type=True), m.Datagram, max_bytes=4 << 20)


def test_a_codec_with_limits_that_are_not_ints_is_called_not_compiled() -> None:
    """Only int limits are written into the compiled source: Int(0, inf) would have made a
    decoder that raises NameError."""
    import math

    @dataclasses.dataclass(frozen=True, eq=False)
    class Odd(m.Message):
        TAG = "odd_test_only"  # a class attribute, not a field
        x: Annotated[int, m.Int(0, math.inf)]  # type: ignore[arg-type]

    Odd._CODECS = (("x", m.Int(0, math.inf)),)  # as register() would, without registering it  # type: ignore[arg-type]
    Odd._NAMES = frozenset({"x"})
    fast = m._fast_decoder(Odd)
    assert fast({"x": 5}).x == 5
    for bad in (-1, True):  # the codec called as it is: its MessageError, which decode() turns into the walk
        with pytest.raises(MessageError, match=r"odd_test_only\.x"):
            fast({"x": bad})


@dataclasses.dataclass(frozen=True, eq=False)
class Tagged(m.Datagram):
    """A datagram with a field more: registered only inside the test that uses it."""

    TAG = "dgram_tagged_test_only"  # a class attribute, not a field
    note: Annotated[str, m.TEXT] = ""


def test_the_encoder_writes_the_walks_bytes_for_odd_trusted_messages() -> None:
    """Messages built with .trusted may hold what the checked constructor refuses: a nested
    item of another type, a subclass with a field more, an instance without a defaulted
    field in its __dict__. encode() writes what the walk writes for each."""
    def walk_bytes(msg: m.Message) -> bytes:
        return msgpack.packb(_slow_envelope(msg), use_bin_type=True)

    clock = m.Clock(tick=1, phase="move", done=False)
    odd = m.RxBatch.trusted(tick=0, robot=0, datagrams=(clock,))
    assert encode(odd) == walk_bytes(odd)

    m.register(Tagged)
    try:
        item = Tagged.trusted(src=1, dst=-1, seq=1, tick=1, kind="state", body=b"x", note="more")
        batch = m.RxBatch.trusted(tick=0, robot=0, datagrams=(item,))
        assert encode(batch) == walk_bytes(batch)
        with pytest.raises(MessageError, match="unexpected fields"):
            decode(encode(batch))
    finally:
        m._REGISTRY.pop(Tagged.TAG)

    dg = m.Datagram.trusted(src=1, dst=-1, seq=1, tick=1, kind="state", body=b"x")
    del dg.__dict__["hops"]  # getattr finds the class default
    assert encode(dg) == walk_bytes(dg)
    rx = m.RxBatch.trusted(tick=0, robot=0, datagrams=(dg,))
    assert encode(rx) == walk_bytes(rx)


@SETTINGS
@given(st.sampled_from(sorted(SAMPLES)), st.data())
def test_random_mutations_agree_with_the_walk(tag: str, data: st.DataObject) -> None:
    cls = type(SAMPLES[tag])
    env = msgpack.unpackb(encode(SAMPLES[tag]), raw=False)
    for _ in range(data.draw(st.integers(1, 3))):
        fields = [(d, k) for d, k in _nested_fields(env) if k not in ("v", "t") or d is not env]
        if not fields:  # every field deleted
            break
        d, k = data.draw(st.sampled_from(fields))
        op = data.draw(st.sampled_from(["edge", "random", "delete", "extra"]))
        if op == "delete":
            del d[k]
        elif op == "extra":  # a nested message's map has no envelope: "v" and "t" are fields too many
            d[data.draw(st.sampled_from(["extra", k + "_"] + ([] if d is env else ["v", "t"])))] = 0
        else:
            d[k] = data.draw(EDGE_VALUES if op == "edge" else MSGPACK_VALUES)
    _check_mutation(cls, env)


@SETTINGS
@given(
    cells=st.lists(st.tuples(st.integers(0, 2**31 - 1), st.integers(0, 2**31 - 1)), max_size=30),
    peers=st.lists(st.tuples(st.integers(0, 65535), st.integers(0, 65535)), max_size=6),
    body=st.binary(max_size=64),
    ints=st.tuples(st.integers(0, m.MAX_TICK), st.integers(0, 65535), st.integers(-1, 2**31 - 1)),
    flags=st.tuples(st.booleans(), st.booleans(), st.booleans(), st.booleans()),
)
def test_random_valid_messages_agree_with_the_walk(cells, peers, body, ints, flags) -> None:
    from swarm.protocol import DecideReq, ObsBatch, TickObs

    tick, robot, idx = ints
    obs = TickObs(tick=tick, robot=robot, pose=(robot, robot), path_idx=idx, cells=cells, codes=bytes(len(cells)),
                  peers=tuple(peers), alive=body, arrived=flags[0], blocked=flags[1], decide=flags[2], rx_seq=tick,
                  flush=flags[3])
    dg = m.Datagram(src=robot, dst=-1, seq=tick, tick=tick, kind="state", body=body, hops=robot, rx_tick=tick)
    for msg in (obs, ObsBatch(robot=robot, obs=(obs,) * (1 + tick % 3), rx=(dg,) * (tick % 4)),
                DecideReq(tick=tick, robot=robot, seq=1, rx_seq=2, goal_row=idx, goal_col=-1, rx=(dg,))):
        payload = encode(msg)
        assert payload == msgpack.packb(_slow_envelope(msg), use_bin_type=True)
        env = msgpack.unpackb(payload, raw=False)
        _same(m._fast_decoder(type(msg), True)(env), _slow(type(msg), env))
