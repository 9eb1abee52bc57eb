"""Typed, versioned msgpack messages of the runtime.

Every message is a frozen dataclass with a ``TAG``; on the wire it is one msgpack map
``{"v": PROTOCOL_VERSION, "t": TAG, <field>: <value>, ...}``. :func:`decode` never trusts the
bytes: it checks the size *before* unpacking, unpacks with msgpack's own length limits, then
validates every field (exact field set, exact types — an int is never a bool, ids and ticks
in range, floats finite, cell arrays of the right byte length) and raises
:class:`MessageError` — and nothing else — for anything wrong.

Cell arrays (``(n, 2)`` int32, rows of ``(row, col)``) travel as ``[n, <8n bytes>]``:
raw little-endian int32, not lists of ints, so a 5,000-cell sensor scan is 40 KB of bytes
rather than 10,000 msgpack ints.

Adding a message type is a few lines::

    @register
    @dataclass(frozen=True, eq=False)
    class Ping(Message):
        TAG: ClassVar[str] = "ping"
        tick: Annotated[int, TICK]

Each field names its :class:`Codec` in its ``Annotated`` type; construction normalises and
checks the values (lists of cells become read-only int32 arrays, tuples stay tuples), so a
message that exists is a valid message.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Final, Self, TypeVar, get_type_hints

import msgpack
import numpy as np

log = logging.getLogger(__name__)

PROTOCOL_VERSION: Final = 7
#: Largest encoded message (bytes); checked before unpacking and after packing.
MAX_MESSAGE_BYTES: Final = 1 << 20
#: Largest msgpack array / map anywhere in a message (msgpack's own unpack limits).
MAX_ARRAY_LEN: Final = 65536
MAX_MAP_LEN: Final = 1024
MAX_STR_LEN: Final = 65536
#: Broadcast destination of a :class:`Datagram`.
BROADCAST: Final = -1

INT63: Final = (1 << 63) - 1
INT31: Final = (1 << 31) - 1
MAX_ROBOT_ID: Final = 65535


class MessageError(ValueError):
    """A payload that is not a valid message (or a message that cannot be encoded)."""


# ---------------------------------------------------------------------------------------
# Field codecs
# ---------------------------------------------------------------------------------------


class Codec:
    """How one field is checked, put on the wire and read back.

    ``check`` normalises a Python value given to a constructor (lenient: numpy scalars,
    tuples or lists); ``from_wire`` validates what msgpack produced (strict); both raise
    :class:`MessageError`. ``to_wire`` returns a msgpack-able value.
    """

    def check(self, value: Any, where: str) -> Any:
        raise NotImplementedError

    def to_wire(self, value: Any) -> Any:
        return value

    def from_wire(self, wire: Any, where: str) -> Any:
        return self.check(wire, where)

    def equal(self, a: Any, b: Any) -> bool:
        return bool(a == b)


def _fail(where: str, problem: str) -> MessageError:
    return MessageError(f"{where}: {problem}")


def _is_int(value: Any) -> bool:
    if type(value) is int:  # fast path
        return True
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


@dataclass(frozen=True)
class Int(Codec):
    """An int in ``[lo, hi]``; bools are refused."""

    lo: int = 0
    hi: int = INT63

    def check(self, value: Any, where: str) -> int:
        if not _is_int(value):
            raise _fail(where, f"expected an int, got {type(value).__name__}")
        v = int(value)
        if not self.lo <= v <= self.hi:
            raise _fail(where, f"{v} is outside [{self.lo}, {self.hi}]")
        return v

    def from_wire(self, wire: Any, where: str) -> int:
        if type(wire) is not int:
            raise _fail(where, f"expected an int, got {type(wire).__name__}")
        if not self.lo <= wire <= self.hi:
            raise _fail(where, f"{wire} is outside [{self.lo}, {self.hi}]")
        return wire


@dataclass(frozen=True)
class Bool(Codec):
    def check(self, value: Any, where: str) -> bool:
        if not isinstance(value, bool | np.bool_):
            raise _fail(where, f"expected a bool, got {type(value).__name__}")
        return bool(value)

    def from_wire(self, wire: Any, where: str) -> bool:
        if type(wire) is not bool:
            raise _fail(where, f"expected a bool, got {type(wire).__name__}")
        return wire


@dataclass(frozen=True)
class Float(Codec):
    """A finite float (ints accepted when constructing, never on the wire)."""

    def check(self, value: Any, where: str) -> float:
        if isinstance(value, bool | np.bool_) or not isinstance(
            value, float | int | np.floating | np.integer
        ):
            raise _fail(where, f"expected a float, got {type(value).__name__}")
        v = float(value)
        if not math.isfinite(v):
            raise _fail(where, f"{v} is not finite")
        return v

    def from_wire(self, wire: Any, where: str) -> float:
        if type(wire) is not float:
            raise _fail(where, f"expected a float, got {type(wire).__name__}")
        return self.check(wire, where)


@dataclass(frozen=True)
class Str(Codec):
    """A str of at most ``max_len`` characters, optionally matching ``pattern``."""

    max_len: int = 4096
    pattern: str | None = None

    def check(self, value: Any, where: str) -> str:
        if not isinstance(value, str):
            raise _fail(where, f"expected a str, got {type(value).__name__}")
        if len(value) > self.max_len:
            raise _fail(where, f"str of {len(value)} chars is longer than {self.max_len}")
        if self.pattern is not None and re.fullmatch(self.pattern, value) is None:
            raise _fail(where, f"{value[:40]!r} does not match {self.pattern}")
        return value


@dataclass(frozen=True)
class Bytes(Codec):
    max_len: int = MAX_MESSAGE_BYTES

    def check(self, value: Any, where: str) -> bytes:
        if not isinstance(value, bytes | bytearray | memoryview):
            raise _fail(where, f"expected bytes, got {type(value).__name__}")
        v = bytes(value)
        if len(v) > self.max_len:
            raise _fail(where, f"{len(v)} bytes is longer than {self.max_len}")
        return v

    def from_wire(self, wire: Any, where: str) -> bytes:
        if type(wire) is not bytes:
            raise _fail(where, f"expected bytes, got {type(wire).__name__}")
        if len(wire) > self.max_len:
            raise _fail(where, f"{len(wire)} bytes is longer than {self.max_len}")
        return wire


@dataclass(frozen=True)
class Cell(Codec):
    """One grid cell ``(row, col)``, both in ``[0, 2**31 - 1]``; ``[row, col]`` on the wire."""

    def check(self, value: Any, where: str) -> tuple[int, int]:
        if isinstance(value, np.ndarray):
            value = value.tolist()
        if not isinstance(value, tuple | list) or len(value) != 2:
            raise _fail(where, "expected a (row, col) pair")
        return (COORD.check(value[0], where), COORD.check(value[1], where))

    def to_wire(self, value: tuple[int, int]) -> list[int]:
        return [value[0], value[1]]

    def from_wire(self, wire: Any, where: str) -> tuple[int, int]:
        if type(wire) is not list or len(wire) != 2:
            raise _fail(where, "expected a [row, col] pair")
        return (COORD.from_wire(wire[0], where), COORD.from_wire(wire[1], where))


COORD: Final = Int(0, INT31)
_WIRE_I4: Final = np.dtype("<i4")
_MIN: Final = np.minimum.reduce  # arr.min() without numpy's Python-level wrapper
_EMPTY_CELLS = np.zeros((0, 2), dtype=np.int32)
_EMPTY_CELLS.flags.writeable = False


@dataclass(frozen=True)
class Cells(Codec):
    """An ``(n, 2)`` int32 array of cells, read-only; ``[n, <8n little-endian bytes>]``."""

    max_cells: int = MAX_MESSAGE_BYTES // 8

    def check(self, value: Any, where: str) -> np.ndarray:
        if (
            isinstance(value, np.ndarray)
            and value.dtype == np.int32
            and value.ndim == 2
            and value.shape[1] == 2
            and not value.flags.writeable
            and value.flags.c_contiguous
        ):
            arr = value  # already ours (read-only): no copy
        else:
            try:
                raw = np.asarray(value)
            except (TypeError, ValueError) as exc:
                raise _fail(where, f"not an array of cells ({exc})") from None
            if raw.size == 0:
                return _EMPTY_CELLS
            if raw.dtype.kind not in "iu" or raw.ndim != 2 or raw.shape[1] != 2:
                raise _fail(where, f"expected an (n, 2) int array, got {raw.dtype} {raw.shape}")
            if raw.min() < 0 or raw.max() > INT31:
                raise _fail(where, "cell coordinates must lie in [0, 2**31 - 1]")
            arr = np.array(raw, dtype=np.int32, order="C", copy=True)
            arr.flags.writeable = False
        if arr.shape[0] > self.max_cells:
            raise _fail(where, f"{arr.shape[0]} cells is more than {self.max_cells}")
        if arr.size and arr.min() < 0:
            raise _fail(where, "cell coordinates must be >= 0")
        return arr

    def to_wire(self, value: np.ndarray) -> list[Any]:
        return [int(value.shape[0]), value.astype("<i4", copy=False).tobytes()]

    def from_wire(self, wire: Any, where: str) -> np.ndarray:
        if type(wire) is not list or len(wire) != 2:
            raise _fail(where, "expected [count, bytes]")
        n, raw = wire
        if type(n) is not int or not 0 <= n <= self.max_cells:
            raise _fail(where, f"cell count must be an int in [0, {self.max_cells}]")
        if type(raw) is not bytes or len(raw) != 8 * n:
            got = len(raw) if isinstance(raw, bytes) else type(raw).__name__
            raise _fail(where, f"expected {8 * n} bytes for {n} cells, got {got}")
        if n == 0:
            return _EMPTY_CELLS
        arr = np.frombuffer(raw, dtype=_WIRE_I4).astype(np.int32, copy=False).reshape(n, 2)
        if arr.flags.writeable:  # big-endian host: astype copied
            arr.flags.writeable = False
        if _MIN(arr, axis=None) < 0:  # the count and the dtype are right by construction
            raise _fail(where, "cell coordinates must be >= 0")
        return arr

    def equal(self, a: Any, b: Any) -> bool:
        return bool(np.array_equal(a, b))


@dataclass(frozen=True)
class Pairs(Codec):
    """A list of int pairs (e.g. ``(peer_id, hops)``); a tuple of tuples in Python."""

    first: Int = dataclasses.field(default_factory=Int)
    second: Int = dataclasses.field(default_factory=Int)
    max_len: int = MAX_ARRAY_LEN

    def _items(self, value: Any, where: str, strict: bool) -> tuple[tuple[int, int], ...]:
        ok = type(value) is list if strict else isinstance(value, list | tuple)
        if not ok:
            raise _fail(where, f"expected a list of pairs, got {type(value).__name__}")
        if len(value) > self.max_len:
            raise _fail(where, f"{len(value)} pairs is more than {self.max_len}")
        out = []
        for k, item in enumerate(value):
            w = f"{where}[{k}]"
            ok = type(item) is list if strict else isinstance(item, list | tuple)
            if not ok or len(item) != 2:
                raise _fail(w, "expected a pair")
            if strict:
                out.append((self.first.from_wire(item[0], w), self.second.from_wire(item[1], w)))
            else:
                out.append((self.first.check(item[0], w), self.second.check(item[1], w)))
        return tuple(out)

    def check(self, value: Any, where: str) -> tuple[tuple[int, int], ...]:
        return self._items(value, where, strict=False)

    def to_wire(self, value: tuple[tuple[int, int], ...]) -> list[list[int]]:
        return [[a, b] for a, b in value]

    def from_wire(self, wire: Any, where: str) -> tuple[tuple[int, int], ...]:
        return self._items(wire, where, strict=True)


@dataclass(frozen=True)
class StrDict(Codec):
    """A ``dict[str, float]`` or ``dict[str, int]`` (per ``value``), at most ``max_len`` keys."""

    value: Codec = dataclasses.field(default_factory=Float)
    max_len: int = 256
    key: Str = dataclasses.field(default_factory=lambda: Str(max_len=64))

    def _items(self, value: Any, where: str, strict: bool) -> dict[str, Any]:
        ok = type(value) is dict if strict else isinstance(value, Mapping)
        if not ok:
            raise _fail(where, f"expected a map, got {type(value).__name__}")
        if len(value) > self.max_len:
            raise _fail(where, f"{len(value)} entries is more than {self.max_len}")
        out = {}
        for k, v in value.items():
            key = self.key.check(k, f"{where} key")
            w = f"{where}[{key!r}]"
            out[key] = self.value.from_wire(v, w) if strict else self.value.check(v, w)
        return out

    def check(self, value: Any, where: str) -> dict[str, Any]:
        return self._items(value, where, strict=False)

    def to_wire(self, value: dict[str, Any]) -> dict[str, Any]:
        return {k: self.value.to_wire(v) for k, v in value.items()}

    def from_wire(self, wire: Any, where: str) -> dict[str, Any]:
        return self._items(wire, where, strict=True)


@dataclass(frozen=True)
class MessageList(Codec):
    """A list of nested messages of one type (maps of their fields, no envelope)."""

    cls: type[Message]
    max_len: int = 4096

    def check(self, value: Any, where: str) -> tuple[Message, ...]:
        if not isinstance(value, list | tuple):
            raise _fail(where, f"expected a list of {self.cls.__name__}")
        if len(value) > self.max_len:
            raise _fail(where, f"{len(value)} items is more than {self.max_len}")
        for k, item in enumerate(value):
            if type(item) is not self.cls:
                raise _fail(f"{where}[{k}]", f"expected {self.cls.__name__}")
        return tuple(value)

    def to_wire(self, value: tuple[Message, ...]) -> list[dict[str, Any]]:
        return [_to_map(item) for item in value]

    def from_wire(self, wire: Any, where: str) -> tuple[Message, ...]:
        if type(wire) is not list:
            raise _fail(where, f"expected a list of {self.cls.__name__}")
        if len(wire) > self.max_len:
            raise _fail(where, f"{len(wire)} items is more than {self.max_len}")
        return tuple(_from_map(self.cls, m, f"{where}[{k}]") for k, m in enumerate(wire))


# Shared field codecs.
MAX_TICK: Final = (1 << 30) - 1
"""The largest tick a message may carry: far above any episode's (at most 10^6 ticks), and
below int32's range with room to add to it (beliefs and paths keep ticks in int32 arrays: a
tick of 2^31 in a peer's radio state overflowed them and ended every robot that heard it)."""
TICK: Final = Int(0, MAX_TICK)
SEQ: Final = Int(0, INT63)
ROBOT: Final = Int(0, MAX_ROBOT_ID)
DST: Final = Int(BROADCAST, MAX_ROBOT_ID)
HOPS: Final = Int(0, MAX_ROBOT_ID)
OPT_TICK: Final = Int(-1, MAX_TICK)
OPT_COORD: Final = Int(-1, INT31)
COUNT: Final = Int(0, MAX_ROBOT_ID)
BOOL: Final = Bool()
FLOAT: Final = Float()
CELL: Final = Cell()
CELLS: Final = Cells()
NAME: Final = Str(max_len=32, pattern=r"[a-z][a-z0-9_]*")
PATH: Final = Str(max_len=4096)
TEXT: Final = Str(max_len=1024)
BODY: Final = Bytes(max_len=MAX_MESSAGE_BYTES)
PEERS: Final = Pairs(ROBOT, HOPS, max_len=MAX_ROBOT_ID + 1)
FLOAT_DICT: Final = StrDict(Float())
INT_DICT: Final = StrDict(Int(-INT63, INT63))


# ---------------------------------------------------------------------------------------
# Message base, registry, envelope
# ---------------------------------------------------------------------------------------

_REGISTRY: dict[str, type[Message]] = {}
_RESERVED: Final = frozenset({"v", "t"})


class Message:
    """Base of every message: frozen dataclass fields, each ``Annotated[type, codec]``."""

    TAG: ClassVar[str]
    _CODECS: ClassVar[tuple[tuple[str, Codec], ...]] = ()
    _DEFAULTS: ClassVar[dict[str, Any]] = {}
    _NAMES: ClassVar[frozenset[str]] = frozenset()
    _WHERE: ClassVar[tuple[tuple[str, Codec, str], ...]] = ()  # (name, codec, "<tag>.<name>")

    def __post_init__(self) -> None:
        for name, codec in self._CODECS:
            value = codec.check(getattr(self, name), f"{self.TAG}.{name}")
            object.__setattr__(self, name, value)

    @classmethod
    def trusted(cls, **fields: Any) -> Self:
        """Build a message without checking it: for the hot paths of a node that computed
        every value itself, already in the normal types (``int``, ``bool``, ``bytes``,
        tuples, ``(n, 2)`` int32 arrays). :func:`encode` still bounds its size and
        :func:`decode` still checks everything that arrives; the tests hold this to the
        checked constructor."""
        obj = object.__new__(cls)
        d = obj.__dict__
        d.update(cls._DEFAULTS)
        d.update(fields)
        if d.keys() != cls._NAMES:
            raise MessageError(f"{cls.TAG}: missing fields {sorted(cls._NAMES - d.keys())}, "
                               f"unexpected fields {sorted(d.keys() - cls._NAMES)}")
        return obj

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(codec.equal(getattr(self, n), getattr(other, n)) for n, codec in self._CODECS)

    __hash__ = None  # type: ignore[assignment]


M = TypeVar("M", bound=Message)


def register(cls: type[M]) -> type[M]:
    """Class decorator: add a message dataclass to the registry under its ``TAG``."""
    tag = getattr(cls, "TAG", None)
    if not isinstance(tag, str) or not tag:
        raise TypeError(f"{cls.__name__} needs a TAG")
    if tag in _REGISTRY and _REGISTRY[tag] is not cls:
        raise TypeError(f"message tag {tag!r} is used twice")
    hints = get_type_hints(cls, include_extras=True)
    codecs = []
    defaults: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        meta = getattr(hints.get(f.name), "__metadata__", ())
        codec = next((c for c in meta if isinstance(c, Codec)), None)
        if codec is None:
            raise TypeError(f"{cls.__name__}.{f.name} needs a type Annotated[..., codec]")
        if f.name in _RESERVED:
            raise TypeError(f"{cls.__name__}.{f.name}: field names 'v' and 't' are reserved")
        codecs.append((f.name, codec))
        if f.default is not dataclasses.MISSING:
            defaults[f.name] = f.default
    cls._CODECS = tuple(codecs)
    cls._DEFAULTS = defaults
    cls._NAMES = frozenset(n for n, _ in codecs)
    cls._WHERE = tuple((n, c, f"{tag}.{n}") for n, c in codecs)
    _REGISTRY[tag] = cls
    return cls


def message_types() -> dict[str, type[Message]]:
    """Registered message types by tag (a copy)."""
    return dict(_REGISTRY)


def _to_map(msg: Message) -> dict[str, Any]:
    return {name: codec.to_wire(getattr(msg, name)) for name, codec in msg._CODECS}


def _from_map(cls: type[M], m: Any, where: str, skip: frozenset[str] = frozenset()) -> M:
    if type(m) is not dict:
        raise _fail(where, f"expected a map of {cls.__name__} fields")
    names = cls._NAMES
    present = m.keys() - skip
    if present != names:
        missing = sorted(names - present)
        extra = sorted(map(str, present - names))
        raise _fail(where, f"{cls.TAG}: missing fields {missing}, unexpected fields {extra}")
    # every value is validated by from_wire: set the fields without re-running __post_init__
    obj = object.__new__(cls)
    d = obj.__dict__
    if where == cls.TAG:  # a message of its own: the field names of errors are made once
        for n, codec, w in cls._WHERE:
            d[n] = codec.from_wire(m[n], w)
    else:
        for n, codec in cls._CODECS:
            d[n] = codec.from_wire(m[n], f"{where}.{n}")
    return obj


# ---------------------------------------------------------------------------------------
# Compiled codecs: the hot path
# ---------------------------------------------------------------------------------------
#
# _to_map and _from_map walk the codecs field by field, a method call or two per field. For
# each message type the two functions below write that walk out once, as Python source with
# the checks of the simple codecs inline (Int, Bool, Float, Str, Bytes, Cell, int Pairs and
# nested lists); the others are called as they are. The compiled decoder never raises: on
# anything it does not accept it returns None, and decode() runs _from_map, which raises the
# precise MessageError (or, were the two ever to disagree, decides). It accepts a map only
# if _from_map would, and builds the same message: the tests hold the two to each other on
# valid, mutated and random maps, and the compiled encoder to _to_map's bytes.

_FAST_DECODERS: dict[type, Any] = {}
_FAST_ENCODERS: dict[type, Any] = {}


def _identity_codec(codec: Codec) -> bool:
    return type(codec).to_wire is Codec.to_wire


def _int_test(var: str, c: Int) -> str:
    return f"type({var}) is int and {c.lo} <= {var} <= {c.hi}"


def _int_limits(codec: Codec) -> bool:
    """Whether every limit a codec holds is an int (only ints are written into the source;
    a codec with any other limit is called as it is)."""
    if type(codec) is Pairs:
        return _int_limits(codec.first) and _int_limits(codec.second) and type(codec.max_len) is int
    names = ("lo", "hi", "max_len", "max_cells")
    return all(type(getattr(codec, n)) is int for n in names if hasattr(codec, n))


def _decode_field(codec: Codec, var: str, k: int, ns: dict[str, Any], where: str) -> tuple[list[str], str]:
    """Source lines that check ``var`` (``return None`` when it fails) and the expression
    of its value."""
    t = type(codec) if _int_limits(codec) else Codec
    if t is Int:
        return [f"if not ({_int_test(var, codec)}): return None"], var
    if t is Bool:
        return [f"if type({var}) is not bool: return None"], var
    if t is Float:
        ns["_isfinite"] = math.isfinite
        return [f"if type({var}) is not float or not _isfinite({var}): return None"], var
    if t is Bytes:
        return [f"if type({var}) is not bytes or len({var}) > {codec.max_len}: return None"], var
    if t is Str:
        lines = [f"if type({var}) is not str or len({var}) > {codec.max_len}: return None"]
        if codec.pattern is not None:
            ns[f"_re{k}"] = re.compile(codec.pattern)
            lines.append(f"if _re{k}.fullmatch({var}) is None: return None")
        return lines, var
    if t is Cell:
        a, b = f"{var}[0]", f"{var}[1]"
        return [f"if type({var}) is not list or len({var}) != 2: return None",
                f"if not ({_int_test(a, COORD)} and {_int_test(b, COORD)}): return None"], f"({a}, {b})"
    if t is Pairs and type(codec.first) is Int and type(codec.second) is Int:
        out = f"y{k}"
        return [f"if type({var}) is not list or len({var}) > {codec.max_len}: return None",
                f"{out} = []",
                f"for it in {var}:",
                "    if type(it) is not list or len(it) != 2: return None",
                "    a, b = it",
                f"    if not ({_int_test('a', codec.first)} and {_int_test('b', codec.second)}): return None",
                f"    {out}.append((a, b))"], f"tuple({out})"
    if t is Cells and np.dtype(np.int32) == _WIRE_I4:  # a little-endian host: the bytes are the array
        ns.update(_frombuffer=np.frombuffer, _I4=_WIRE_I4, _MIN=_MIN, _EMPTY_CELLS=_EMPTY_CELLS)
        out = f"y{k}"
        return [f"if type({var}) is not list or len({var}) != 2: return None",
                f"n, raw = {var}",
                f"if type(n) is not int or not 0 <= n <= {codec.max_cells} or type(raw) is not bytes or len(raw) != 8 * n:",
                "    return None",
                "if n:",
                f"    {out} = _frombuffer(raw, _I4).reshape(n, 2)  # read-only: the bytes are",
                f"    if _MIN({out}, axis=None) < 0: return None",
                "else:",
                f"    {out} = _EMPTY_CELLS"], out
    if t is MessageList:
        out, sub = f"y{k}", f"_sub{k}"
        ns[sub] = _fast_decoder(codec.cls)
        return [f"if type({var}) is not list or len({var}) > {codec.max_len}: return None",
                f"{out} = []",
                f"for it in {var}:",
                f"    o = {sub}(it)",
                "    if o is None: return None",
                f"    {out}.append(o)"], f"tuple({out})"
    # any other codec as it is (it raises MessageError, which the caller turns into None)
    ns[f"_c{k}"] = codec.from_wire
    return [], f"_c{k}({var}, {where!r})"


def _fast_decoder(cls: type[Message], envelope: bool = False) -> Any:
    """``f(map) -> message | None`` for ``cls``: the map of its fields (``envelope``: a
    message's own map, which also holds ``v`` and ``t``; decode() has checked them)."""
    fn = _FAST_DECODERS.get((cls, envelope))
    if fn is not None:
        return fn
    ns: dict[str, Any] = {"_new": object.__new__, "_cls": cls}
    keys = len(cls._CODECS) + (2 if envelope else 0)
    body = [f"if type(m) is not dict or len(m) != {keys}: return None", "try:"]
    body += [f"    x{k} = m[{name!r}]" for k, (name, _) in enumerate(cls._CODECS)]
    body += ["except KeyError:", "    return None"]
    values = []
    for k, (name, codec) in enumerate(cls._CODECS):
        lines, expr = _decode_field(codec, f"x{k}", k, ns, f"{cls.TAG}.{name}")
        body += lines
        values.append((name, expr))
    body += ["obj = _new(_cls)", "d = obj.__dict__"]
    body += [f"d[{name!r}] = {expr}" for name, expr in values]
    body.append("return obj")
    src = "def fast(m):\n" + "".join(f"    {line}\n" for line in body)
    exec(compile(src, f"<decoder of {cls.TAG}>", "exec"), ns)
    fn = ns["fast"]
    fn.__doc__ = src  # the source, for a reader and a debugger
    _FAST_DECODERS[(cls, envelope)] = fn
    return fn


def _fast_encoder(cls: type[Message], envelope: bool) -> Any:
    """``f(message) -> map`` for ``cls``, as _to_map (``envelope``: with ``v`` and ``t``
    first, as encode() writes them)."""
    fn = _FAST_ENCODERS.get((cls, envelope))
    if fn is not None:
        return fn
    ns: dict[str, Any] = {}
    items = [f"'v': {PROTOCOL_VERSION}", f"'t': {cls.TAG!r}"] if envelope else []
    for k, (name, codec) in enumerate(cls._CODECS):
        value = f"d[{name!r}]"
        if _identity_codec(codec):
            items.append(f"{name!r}: {value}")
        elif type(codec) is MessageList:  # an item of another type (built with .trusted) as the walk writes it
            ns.update({f"_sub{k}": _fast_encoder(codec.cls, False), f"_cls{k}": codec.cls, "_walk": _to_map})
            items.append(f"{name!r}: [_sub{k}(x) if type(x) is _cls{k} else _walk(x) for x in {value}]")
        else:
            ns[f"_c{k}"] = codec.to_wire
            items.append(f"{name!r}: _c{k}({value})")
    src = "def fast(msg):\n    d = msg.__dict__\n    return {" + ", ".join(items) + "}\n"
    exec(compile(src, f"<encoder of {cls.TAG}>", "exec"), ns)
    fn = ns["fast"]
    fn.__doc__ = src
    _FAST_ENCODERS[(cls, envelope)] = fn
    return fn


def encode(msg: Message, *, max_bytes: int = MAX_MESSAGE_BYTES) -> bytes:
    """The msgpack envelope of ``msg``; :class:`MessageError` when it exceeds ``max_bytes``."""
    cls = type(msg)
    if not isinstance(msg, Message) or _REGISTRY.get(getattr(cls, "TAG", "")) is not cls:
        raise MessageError(f"cannot encode {cls.__name__}: not a registered message type")
    try:
        envelope = _fast_encoder(cls, True)(msg)
    except KeyError:  # a field not in the instance's __dict__ (a class default): the walk's getattr
        envelope = {"v": PROTOCOL_VERSION, "t": msg.TAG, **_to_map(msg)}
    payload = msgpack.packb(envelope, use_bin_type=True)
    if len(payload) > max_bytes:
        raise MessageError(f"{msg.TAG}: encoded size {len(payload)} > limit {max_bytes} bytes")
    return payload


def _no_ext(code: int, data: bytes) -> Any:
    raise ValueError(f"msgpack ext type {code} is not allowed")


def decode(
    payload: bytes | bytearray | memoryview,
    expected: type[M] | tuple[type[Message], ...] | None = None,
    *,
    max_bytes: int = MAX_MESSAGE_BYTES,
) -> Any:
    """Validate and decode one message; :class:`MessageError` (only) when it is not valid.

    ``expected`` restricts the accepted type(s); ``None`` accepts any registered type.
    """
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise MessageError(f"payload must be bytes, got {type(payload).__name__}")
    size = payload.nbytes if isinstance(payload, memoryview) else len(payload)
    if size > max_bytes:
        raise MessageError(f"payload of {size} bytes exceeds the limit of {max_bytes}")
    try:
        obj = msgpack.unpackb(
            payload,
            raw=False,
            use_list=True,
            strict_map_key=True,
            ext_hook=_no_ext,
            max_str_len=MAX_STR_LEN,
            max_bin_len=max_bytes,
            max_array_len=MAX_ARRAY_LEN,
            max_map_len=MAX_MAP_LEN,
            max_ext_len=max_bytes,
        )
    except Exception as exc:  # msgpack raises several types; all mean "not a message"
        raise MessageError(f"not msgpack: {type(exc).__name__}: {exc}"[:200]) from None
    if type(obj) is not dict:
        raise MessageError(f"expected a msgpack map, got {type(obj).__name__}")
    version = obj.get("v")
    if type(version) is not int or version != PROTOCOL_VERSION:
        raise MessageError(f"protocol version {version!r} is not {PROTOCOL_VERSION}")
    tag = obj.get("t")
    cls = _REGISTRY.get(tag) if type(tag) is str else None
    if cls is None:
        raise MessageError(f"unknown message type {str(tag)[:40]!r}")
    if expected is not None:
        allowed = expected if isinstance(expected, tuple) else (expected,)
        if cls not in allowed:
            names = ", ".join(c.TAG for c in allowed)
            raise MessageError(f"expected {names}, got {tag}")
    try:
        msg = _fast_decoder(cls, True)(obj)
    except (MessageError, TypeError, ValueError, OverflowError):
        msg = None  # _from_map says what is wrong
    if msg is not None:
        return msg
    try:
        return _from_map(cls, obj, tag, skip=_RESERVED)
    except MessageError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:  # belt and braces
        raise MessageError(f"{tag}: {type(exc).__name__}: {exc}"[:200]) from None


class Counters:
    """Named int counters (``received``, ``dropped_malformed`` ...); unknown names read 0."""

    __slots__ = ("_c", "_said")

    def __init__(self, *names: str) -> None:
        self._c: dict[str, int] = dict.fromkeys(names, 0)
        self._said: set[str] = set()

    def drop(self, name: str, logger: logging.Logger, text: str, *args: Any) -> None:
        """Count a dropped message under ``name`` and log ``text % args``: the first of each
        ``text`` at WARNING (so it shows at the default level), every later one at DEBUG (a
        flood of them must not flood the log; the counter has them all)."""
        self.inc(name)
        if text in self._said:
            logger.debug(text, *args)
            return
        self._said.add(text)
        logger.warning(text + f"; further ones are counted in {name} and logged at DEBUG", *args)

    def failed(self, name: str, logger: logging.Logger, kind: object, text: str, *args: Any) -> None:
        """Count, under ``name``, a message whose handling raised (call it in the ``except``):
        the first of each ``kind`` is logged at ERROR with its traceback, every later one at
        DEBUG, as :meth:`drop` does for dropped messages."""
        self.inc(name)
        key = f"failed:{kind!r}"
        if key in self._said:
            logger.debug(text, *args, exc_info=True)
            return
        self._said.add(key)
        logger.error(text + f"; further ones are counted in {name} and logged at DEBUG", *args, exc_info=True)

    def inc(self, name: str, n: int = 1) -> int:
        """Add ``n`` to ``name`` and return the new value."""
        value = self._c.get(name, 0) + n
        self._c[name] = value
        return value

    def __getitem__(self, name: str) -> int:
        return self._c.get(name, 0)

    def as_dict(self) -> dict[str, int]:
        return dict(self._c)

    def __repr__(self) -> str:
        return f"Counters({self._c})"


def try_decode(
    payload: bytes | bytearray | memoryview,
    expected: type[M] | tuple[type[Message], ...] | None,
    counters: Counters,
    *,
    key: str = "",
    counter: str = "dropped_malformed",
) -> Any:
    """:func:`decode`, or ``None`` after counting ``counter`` and logging at DEBUG."""
    try:
        return decode(payload, expected)
    except MessageError as exc:
        counters.inc(counter)
        log.debug("dropped malformed message on %s: %s", key or "?", exc)
        return None


# ---------------------------------------------------------------------------------------
# Message types
# ---------------------------------------------------------------------------------------


@register
@dataclass(frozen=True, eq=False)
class Obs(Message):
    """World → robot, once per tick: what the robot's body saw and where it is."""

    TAG: ClassVar[str] = "obs"
    tick: Annotated[int, TICK]
    robot: Annotated[int, ROBOT]
    pose: Annotated[tuple[int, int], CELL]  # (row, col)
    free: Annotated[np.ndarray, CELLS]  # (k, 2) int32 newly sensed free cells
    occupied: Annotated[np.ndarray, CELLS]  # (k, 2) int32 newly sensed occupied cells
    arrived: Annotated[bool, BOOL]  # reached the end of its path this tick
    decide: Annotated[bool, BOOL]  # the world asks this robot to choose a goal now
    blocked: Annotated[bool, BOOL]  # the path is blocked (a newly seen obstacle)


@register
@dataclass(frozen=True, eq=False)
class Cmd(Message):
    """Robot → world: the path to follow (planned on the robot's belief) and its goal."""

    TAG: ClassVar[str] = "cmd"
    tick: Annotated[int, TICK]
    robot: Annotated[int, ROBOT]
    path: Annotated[np.ndarray, CELLS]  # (k, 2) int32, first cell next to the pose
    goal: Annotated[tuple[int, int], CELL]
    seq: Annotated[int, SEQ]  # decision sequence number of this robot


@register
@dataclass(frozen=True, eq=False)
class Datagram(Message):
    """Robot ↔ medium radio datagram; ``body`` is the robot's own (nested msgpack) content.

    The sender leaves ``hops=0, rx_tick=-1`` (on ``tx``, or inside its ``Plan``); the medium
    fills both when it delivers.
    """

    TAG: ClassVar[str] = "dgram"
    src: Annotated[int, ROBOT]
    dst: Annotated[int, DST]  # BROADCAST (-1) or one robot id
    seq: Annotated[int, SEQ]
    tick: Annotated[int, TICK]  # tick at which the sender sent it
    kind: Annotated[str, NAME]  # "state" | "plan" (robots drop any other kind)
    body: Annotated[bytes, BODY]
    hops: Annotated[int, HOPS] = 0
    rx_tick: Annotated[int, OPT_TICK] = -1  # tick at which the medium delivered it

    @property
    def is_broadcast(self) -> bool:
        return self.dst == BROADCAST


@register
@dataclass(frozen=True, eq=False)
class RxBatch(Message):
    """Medium → robot: every datagram delivered to ``robot`` at ``tick`` (possibly none)."""

    TAG: ClassVar[str] = "rx"
    tick: Annotated[int, TICK]
    robot: Annotated[int, ROBOT]
    datagrams: Annotated[tuple[Datagram, ...], MessageList(Datagram)]
    through: Annotated[int, OPT_TICK] = -1
    """Lockstep: every datagram routed to ``robot`` on ticks up to this one is in this batch or
    an earlier one (the answer to a :class:`~swarm.protocol.TxBatch`'s ``want_through``);
    -1: not said."""


@register
@dataclass(frozen=True, eq=False)
class Clock(Message):
    """World → all: the current tick and phase; ``done`` ends the run."""

    TAG: ClassVar[str] = "clock"
    tick: Annotated[int, TICK]
    phase: Annotated[str, NAME]  # e.g. "observe" | "decide" | "move"
    done: Annotated[bool, BOOL]


@register
@dataclass(frozen=True, eq=False)
class Metrics(Message):
    """World → all: live metrics of ``tick``; ``extra`` holds any further named floats."""

    TAG: ClassVar[str] = "metrics"
    tick: Annotated[int, TICK]
    coverage: Annotated[float, FLOAT]  # explored share of free space, in [0, 1]
    connected: Annotated[bool, BOOL]
    n_components: Annotated[int, COUNT]
    extra: Annotated[dict[str, float], FLOAT_DICT] = dataclasses.field(default_factory=dict)


@register
@dataclass(frozen=True, eq=False)
class RobotStatus(Message):
    """Reply of the ``robot/<id>/status`` queryable."""

    TAG: ClassVar[str] = "status"
    robot: Annotated[int, ROBOT]
    policy_kind: Annotated[str, TEXT]  # "torch" | "onnx" | "greedy" | ...
    policy_path: Annotated[str, PATH]
    tick: Annotated[int, OPT_TICK]  # -1 before the first observation
    peers: Annotated[tuple[tuple[int, int], ...], PEERS]
    counters: Annotated[dict[str, int], INT_DICT] = dataclasses.field(default_factory=dict)
    row: Annotated[int, OPT_COORD] = -1
    """Its cell at ``tick`` (-1, -1 before the first observation)."""
    col: Annotated[int, OPT_COORD] = -1
    goal_row: Annotated[int, OPT_COORD] = -1
    """The goal of its last decision (-1, -1 before it has decided)."""
    goal_col: Annotated[int, OPT_COORD] = -1
    path_left: Annotated[int, OPT_TICK] = -1
    """Moves left on its path (0: it has arrived and waits to decide; -1: no path yet)."""


@register
@dataclass(frozen=True, eq=False)
class PolicySwap(Message):
    """Payload of a query on ``robot/<id>/policy``: load the policy at ``path``."""

    TAG: ClassVar[str] = "policy_swap"
    path: Annotated[str, PATH]


@register
@dataclass(frozen=True, eq=False)
class Ack(Message):
    """Generic reply to a request (policy swap, control): ``ok`` and a one-line ``detail``."""

    TAG: ClassVar[str] = "ack"
    ok: Annotated[bool, BOOL]
    detail: Annotated[str, TEXT] = ""


@register
@dataclass(frozen=True, eq=False)
class LeaderGoto(Message):
    """Human → world/leader on ``world/control``: send the leader to cell ``(y, x)``."""

    TAG: ClassVar[str] = "leader_goto"
    x: Annotated[int, COORD]  # column
    y: Annotated[int, COORD]  # row
