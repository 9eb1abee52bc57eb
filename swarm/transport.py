"""Zenoh plumbing: configs, sessions, an in-process router, and the asyncio bridge.

Facts this module is built on (eclipse-zenoh 1.10.2, see ``shared/research.md``):

* Config keys go in with ``insert_json5``; unknown keys raise. Multicast scouting is always
  off here: endpoints are explicit (``tcp/127.0.0.1:PORT`` in tests).
* ``zenoh.open`` with ``mode="router"`` runs a full router inside Python (no zenohd).
  Clients behind a router work; peers do not relay for other peers. A router or peer
  ``open()`` waits ``scouting/delay`` (500 ms by default) even with multicast off; the
  configs here set it to 0 (open in ~1 ms).
* zenoh-python runs each subscriber's callback on a Python thread of that subscriber's own
  (``handlers.Callback(indirect=True)``, the default), so nothing orders two subscriptions'
  samples: one published after another on a different key may be queued first (a quarter of
  the pairs on a loaded host). Order holds within one subscription only; what must follow
  something else says so in the message (``RxBatch.through``, ``DecideReq.rx_seq``).
* Zenoh callbacks run on those threads and their exceptions are swallowed. A ``put``
  issued from inside a subscriber callback never arrived in a ping-pong test. So the
  callbacks here only copy the key and the payload bytes into a thread-safe bounded queue
  and wake the event loop with ``loop.call_soon_threadsafe``; all decoding, replying and
  publishing happens on the loop (or another thread), never in a callback.
* A queryable must reply on its own concrete key, not on the query's (wildcard) key
  expression, or reply consolidation keeps only one of several robots' replies.
* Liveliness: a SIGKILLed process's token is seen as DELETE within milliseconds (the TCP
  link closes); a hung one only after ``transport/link/tx/lease`` (2000 ms here).

Queue policies of :class:`SampleQueue` (and so of :class:`AsyncSubscriber`):

* ``"fifo"``: bounded FIFO. When full, ``overflow="drop_oldest"`` (default) discards the
  oldest queued item to make room — the freshest data wins, as in Zenoh's ``RingChannel``;
  ``overflow="drop_newest"`` discards the arriving item (tail drop). Either way the drop is
  counted (``counters["dropped_overflow"]``); the callback never blocks Zenoh.
* ``"latest"``: a one-slot queue with drop-oldest: only the most recent item is kept.

The bound holds even while the loop is blocked: items wait in the queue (a ``deque``
under a lock), and at most one wake-up callback is pending on the loop at any time.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import inspect
import json
import logging
import re
import socket
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Self

import zenoh

from worldsim.errors import InputError

log = logging.getLogger(__name__)

DEFAULT_LEASE_MS = 2000
DEFAULT_MAX_PAYLOAD = 1 << 20
Overflow = Literal["drop_oldest", "drop_newest"]
Policy = Literal["fifo", "latest"]

_ENDPOINT_RE = re.compile(
    r"(?P<proto>tcp|udp|tls|quic|ws)/(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(?P<port>\d{1,5})"
    r"(?P<meta>[?#].*)?"
    r"|(?P<other>unixsock-stream|unixpipe|serial|vsock)/.+"
)
_RUST_LOCATION = re.compile(r"\s+at /\S+\.rs:\d+\.?")


# ---------------------------------------------------------------------------------------
# Ports, endpoints, configs
# ---------------------------------------------------------------------------------------


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (bind ``host:0``, read it, close)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def loopback_endpoint(port: int | None = None) -> str:
    """``tcp/127.0.0.1:<port>`` (a fresh :func:`free_port` when ``port`` is None)."""
    return f"tcp/127.0.0.1:{free_port() if port is None else port}"


def endpoint_port(endpoint: str) -> tuple[int, int, int] | None:
    """The port of a ``proto/host:port[?meta]`` endpoint and the span of its digits in the
    text, or None for an endpoint of another form (a unix socket, a serial line)."""
    m = _ENDPOINT_RE.fullmatch(endpoint) if isinstance(endpoint, str) else None
    if m is None or m.group("port") is None:
        return None
    return int(m.group("port")), m.start("port"), m.end("port")


def validate_endpoint(endpoint: str) -> str:
    """Return ``endpoint`` if it looks like a Zenoh locator, else raise :class:`InputError`."""
    m = _ENDPOINT_RE.fullmatch(endpoint) if isinstance(endpoint, str) else None
    if m is None or (m.group("port") is not None and int(m.group("port")) > 65535):
        raise InputError(
            f"bad endpoint {endpoint!r}: use <proto>/<host>:<port>, e.g. tcp/127.0.0.1:7447"
        )
    return endpoint


def _short(exc: BaseException) -> str:
    """One line of a ZError without the Rust source locations."""
    text = _RUST_LOCATION.sub("", str(exc)).replace("\n", " ").strip()
    return text[:300]


def _insert(cfg: zenoh.Config, key: str, value: Any) -> None:
    try:
        cfg.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise InputError(f"bad zenoh config {key}={value!r}: {_short(exc)}") from None


def _endpoints(name: str, endpoints: Sequence[str]) -> list[str]:
    if isinstance(endpoints, str):
        raise InputError(f"{name} must be a list of endpoints, got the str {endpoints!r}")
    return [validate_endpoint(e) for e in endpoints]


@dataclass(frozen=True)
class Tls:
    """PEM files for ``tls/`` endpoints (zenoh's ``transport/link/tls``).

    * A router (what listens): ``cert`` and ``key``, its certificate and private key, which
      must name the host the clients dial (``subjectAltName``). ``ca`` turns on mutual TLS:
      every client must then show a certificate that CA signed.
    * A client: ``ca``, the CA that signed the router's certificate (without it, the host's
      own trusted roots); ``cert`` and ``key`` when the router wants mutual TLS.

    Certificates must be X.509 v3 (rustls refuses v1)."""

    ca: str | None = None
    cert: str | None = None
    key: str | None = None

    def __bool__(self) -> bool:
        return any((self.ca, self.cert, self.key))


def _pem(path: str, flag: str, what: str) -> str:
    p = Path(path)
    try:
        text = p.read_bytes()[:1 << 20]
    except FileNotFoundError:
        raise InputError(f"{flag} {path}: no such file; pass the PEM file of the {what}") from None
    except IsADirectoryError:
        raise InputError(f"{flag} {path} is a folder; pass the PEM file of the {what}") from None
    except OSError as exc:
        raise InputError(f"{flag} {path}: cannot read it ({exc.strerror or exc}); pass a readable PEM file") from None
    marker = b"PRIVATE KEY-----" if flag == "--tls-key" else b"-----BEGIN CERTIFICATE-----"
    if marker not in text:
        kind = "private key" if flag == "--tls-key" else "certificate"
        raise InputError(f"{flag} {path} holds no PEM {kind} (no '{marker.decode().strip('-')}' block); "
                         f"pass the PEM file of the {what}")
    return str(p.resolve())


def _check_pair(cert: str, key: str) -> None:
    """The certificate and the key must be one pair (rustls would say only ``KeyMismatch``)."""
    import ssl

    try:
        ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT).load_cert_chain(cert, key)
    except ssl.SSLError as exc:
        why = "the key is not the certificate's" if "mismatch" in str(exc).lower() else (exc.reason or str(exc))
        raise InputError(f"--tls-cert {cert} and --tls-key {key} do not go together ({why}); pass the "
                         "certificate's own private key") from None


CLOCK_SKEW_S = 300.0
"""How far this host's clock may lag a certificate's start before it is refused as not valid yet."""


def _check_cert(cert: str, flag: str = "--tls-cert", now: float | None = None) -> None:
    """The certificate is X.509 v3 and valid now (a peer would refuse it in the handshake with
    an alert name only, and a router would listen with it regardless). Python's own decoder
    reads it; where that is missing, the handshake says what is wrong."""
    import ssl

    decode = getattr(getattr(ssl, "_ssl", None), "_test_decode_cert", None)
    if decode is None:
        return
    try:
        info = decode(cert)
        start, end = ssl.cert_time_to_seconds(info["notBefore"]), ssl.cert_time_to_seconds(info["notAfter"])
    except (ssl.SSLError, KeyError, ValueError, OSError):
        return  # what it is not is said where it is used
    now = time.time() if now is None else now
    made = "make a new one (python -m deploy.security --tls HOSTS writes a CA and certificates)"
    if info.get("version", 3) < 3:
        raise InputError(f"{flag} {cert} is an X.509 v{info['version']} certificate; TLS here takes v3 only (with "
                         f"subjectAltName): {made}")
    if now > end:
        raise InputError(f"{flag} {cert} expired on {info['notAfter']}: {made}")
    if now < start - CLOCK_SKEW_S:  # a host whose clock lags a little (no real-time clock) still takes a new one
        raise InputError(f"{flag} {cert} is not valid before {info['notBefore']} (check this host's clock, or "
                         f"{made})")


TLS_UNREACHABLE = "unreachable"
"""What :func:`probe_tls` returns when nothing answers on the endpoint's port (yet)."""


def _shown_cert(tls: Tls) -> str:
    return f"--tls-cert {tls.cert}" if tls.cert else "it shows none: pass --tls-cert and --tls-key"


def probe_tls(endpoint: str, tls: Tls | None, timeout_s: float = 5.0) -> str | None:
    """Try the TLS handshake a ``tls/`` client of ``endpoint`` would make with ``tls``, with
    Python's own TLS, so that a failed one is named (zenoh only says it could not connect,
    and a robot would retry it until its join timeout). None: the handshake works (or the
    endpoint is not ``tls/``); :data:`TLS_UNREACHABLE`: no listener; InputError: why the
    router refused this client or this client the router."""
    import socket
    import ssl

    m = _ENDPOINT_RE.fullmatch(endpoint)
    if m is None or m.group("proto") != "tls":
        return None
    host, port = m.group("host").strip("[]"), int(m.group("port"))
    tls = tls or Tls()
    ctx = ssl.create_default_context(cafile=tls.ca) if tls.ca else ssl.create_default_context()
    if tls.cert:
        ctx.load_cert_chain(tls.cert, tls.key)
    try:
        raw = socket.create_connection((host, port), timeout=timeout_s)
    except OSError:
        return TLS_UNREACHABLE
    try:
        with ctx.wrap_socket(raw, server_hostname=host) as s:
            # TLS 1.3: the router judges the client's certificate after the client's handshake
            # ends, and says so in an alert on the first read
            s.settimeout(min(timeout_s, 0.3))  # (over a slow link it may come later: then zenoh's open fails)
            with contextlib.suppress(TimeoutError, socket.timeout):
                s.recv(1)
        return None
    except ssl.SSLCertVerificationError as exc:
        text = exc.verify_message or str(exc)
        if exc.verify_code in (9, 10):  # X509_V_ERR_CERT_NOT_YET_VALID, X509_V_ERR_CERT_HAS_EXPIRED
            raise InputError(f"TLS handshake with {endpoint} failed: a certificate of the router's chain (its "
                             f"--tls-cert, or the CA that signed it) {text}; make new ones (python -m deploy.security "
                             "--tls HOSTS), or check the clocks") from None
        if "hostname" in text.lower() or "ip address mismatch" in text.lower():
            why = (f"the router's certificate does not name {host!r}, the host dialled; dial a host it names, or "
                   "make its certificate for this one (python -m deploy.security --tls HOSTS)")
        else:
            ca = f"--tls-ca {tls.ca}" if tls.ca else "this host's trusted roots (no --tls-ca given)"
            why = f"the router's certificate is not signed by {ca} ({text}); pass the CA that signed it"
        raise InputError(f"TLS handshake with {endpoint} failed: {why}") from None
    except ssl.SSLError as exc:
        text = (exc.reason or str(exc)).lower()
        if "certificate_required" in text or "certificate required" in text:
            why = "the router wants mutual TLS and this client shows no certificate; pass --tls-cert and --tls-key"
        elif any(a in text for a in ("unknown_ca", "unknown ca", "bad_certificate", "bad certificate",
                                        "decrypt_error", "decrypt error")):
            why = (f"the router does not trust this client's certificate ({_shown_cert(tls)}): it wants one signed "
                   "by its own --tls-ca")
        elif "certificate_expired" in text or "certificate expired" in text:
            why = (f"the router refused this client's certificate ({_shown_cert(tls)}) as expired or not valid yet; "
                   "make a new one (python -m deploy.security --tls HOSTS), or check the clocks")
        elif any(a in text for a in ("certificate_unknown", "certificate unknown", "unsupported_certificate",
                                    "unsupported certificate")):
            why = (f"the router refused this client's certificate ({_shown_cert(tls)}): {exc.reason}; it takes an "
                   "X.509 v3 client certificate (extendedKeyUsage clientAuth) signed by its --tls-ca, as "
                   "python -m deploy.security --tls writes")
        else:
            why = f"{exc.reason or exc}; check the endpoint is a tls/ router's and the --tls-* files"
        raise InputError(f"TLS handshake with {endpoint} failed: {why}") from None
    except OSError as exc:  # it closed the link in the handshake: what a tcp/ router does
        raise InputError(f"TLS handshake with {endpoint} failed ({exc.strerror or exc}): is it a tls/ endpoint? "
                         "A tcp/ router's endpoint is tcp/HOST:PORT") from None


def tls_instead_of_tcp(endpoint: str, timeout_s: float = 1.0) -> str | None:
    """For a ``tcp/`` endpoint that took no session: the error's advice when its port serves
    TLS (a ``tls/`` router dialled as ``tcp/``), else None. zenoh only says it could not
    connect, which reads as a refused login. Asked only after the open failed: a ``tcp/``
    router sent a ClientHello waits for the rest of a frame until ``timeout_s``."""
    import socket
    import ssl

    m = _ENDPOINT_RE.fullmatch(endpoint)
    if m is None or m.group("proto") != "tcp":
        return None
    host, port = m.group("host").strip("[]"), int(m.group("port"))
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_CLIENT)
    ctx.check_hostname, ctx.verify_mode = False, ssl.CERT_NONE  # only whether it speaks TLS at all
    try:
        raw = socket.create_connection((host, port), timeout=timeout_s)
    except OSError:
        return None
    try:
        with ctx.wrap_socket(raw, server_hostname=host):
            pass
    except ssl.SSLError as exc:  # a TLS server's alert (mutual TLS and no certificate) still says it is one
        if "ALERT" not in str(exc.reason or "").upper():
            return None
    except OSError:  # closed, or said nothing in time: not TLS
        return None
    tls_ep = "tls/" + endpoint[len("tcp/"):]
    return (f"{endpoint} serves TLS, not a plain tcp/ link: dial {tls_ep} with --tls-ca (and --tls-cert, "
            "--tls-key if the router wants mutual TLS)")


def check_tls_client(connect: Sequence[str], tls: Tls | None) -> None:
    """Before a client starts: its ``--tls-*`` files fit its endpoints (:func:`client_config`'s
    checks), and each ``tls/`` router that answers takes its handshake (:func:`probe_tls`);
    InputError naming what is wrong."""
    client_config(list(connect), tls=tls)
    for ep in connect:
        probe_tls(ep, tls)


def _insert_tls(cfg: zenoh.Config, tls: Tls | None, *, listen: Sequence[str], connect: Sequence[str]) -> None:
    """Check ``tls`` against the endpoints and insert it: a ``tls/`` listen endpoint needs a
    certificate and its key; files given with no ``tls/`` endpoint are a mistake (the link
    would be plain TCP), and so is a certificate without its key."""
    tls = tls or Tls()
    serves = [e for e in listen if e.startswith("tls/")]
    dials = [e for e in connect if e.startswith("tls/")]
    if tls and not (serves or dials):
        raise InputError("--tls-ca/--tls-cert/--tls-key are for tls/ endpoints, and none is given; "
                         "use tls/HOST:PORT (or drop them for a plain tcp/ link)")
    if bool(tls.cert) != bool(tls.key):
        raise InputError("--tls-cert and --tls-key go together (a certificate and its private key); give both")
    if serves and not tls.cert:
        raise InputError(f"listening on {serves[0]} needs this host's certificate and key: pass --tls-cert "
                         "and --tls-key (PEM files)")
    if not tls:
        return
    ca = _pem(tls.ca, "--tls-ca", "CA that signed the certificates") if tls.ca else None
    cert = _pem(tls.cert, "--tls-cert", "certificate") if tls.cert else None
    key = _pem(tls.key, "--tls-key", "certificate's private key") if tls.key else None
    if cert is not None:
        _check_pair(cert, key)
        _check_cert(cert)
    base = "transport/link/tls/"
    if ca is not None:
        _insert(cfg, base + "root_ca_certificate", ca)
    if serves:
        _insert(cfg, base + "listen_certificate", cert)
        _insert(cfg, base + "listen_private_key", key)
        if ca is not None:  # every client must show a certificate the CA signed
            _insert(cfg, base + "enable_mtls", True)
    if dials and cert is not None:  # show ours, to a router that wants mutual TLS
        _insert(cfg, base + "connect_certificate", cert)
        _insert(cfg, base + "connect_private_key", key)
        _insert(cfg, base + "enable_mtls", True)


def _base_config(
    mode: Literal["router", "peer", "client"],
    *,
    listen: Sequence[str] | None,
    connect: Sequence[str],
    lease_ms: int,
    user: str | None,
    password: str | None,
    gossip: bool | None,
    connect_timeout_ms: int | None,
    tls: Tls | None = None,
) -> zenoh.Config:
    if isinstance(lease_ms, bool) or not isinstance(lease_ms, int) or lease_ms < 100:
        raise InputError(f"lease_ms={lease_ms!r}: use an int >= 100 (milliseconds)")
    if (user is None) != (password is None):
        raise InputError("give both a user and a password for usrpwd auth, or neither")
    cfg = zenoh.Config()
    _insert(cfg, "mode", mode)
    _insert(cfg, "scouting/multicast/enabled", False)
    if gossip is not None:
        _insert(cfg, "scouting/gossip/enabled", gossip)
        _insert(cfg, "scouting/gossip/multihop", False)
        # with multicast off there is nothing to wait for: without this a router or peer
        # open() sleeps 500 ms (the default scouting delay)
        _insert(cfg, "scouting/delay", 0)
    if listen is not None:
        _insert(cfg, "listen/endpoints", _endpoints("listen", listen))
    _insert(cfg, "connect/endpoints", _endpoints("connect", connect))
    _insert_tls(cfg, tls, listen=list(listen or ()), connect=list(connect))
    if connect_timeout_ms is not None:
        _insert(cfg, "connect/timeout_ms", connect_timeout_ms)
        # retry every 50 ms, backing off to 250 ms (Zenoh's default starts at 1 s and
        # doubles): a robot started with its router joins at most ~250 ms after it is up
        _insert(
            cfg,
            "connect/retry",
            {"period_init_ms": 50, "period_max_ms": 250, "period_increase_factor": 1.5},
        )
    _insert(cfg, "transport/link/tx/lease", lease_ms)
    # no shared-memory transport: on one host it maps two 16 MB segments into every
    # process (32 MB of a robot's 150 MB budget), and robots are meant for other hosts
    _insert(cfg, "transport/shared_memory/enabled", False)
    if user is not None:
        _insert(cfg, "transport/auth/usrpwd/user", user)
        _insert(cfg, "transport/auth/usrpwd/password", password)
    return cfg


def router_config(
    listen: Sequence[str],
    *,
    connect: Sequence[str] = (),
    lease_ms: int = DEFAULT_LEASE_MS,
    dictionary_file: str | Path | None = None,
    access_control: Mapping[str, Any] | None = None,
    tls: Tls | None = None,
) -> zenoh.Config:
    """A router config: listens on ``listen``, gossip on (peers behind it need it).

    ``dictionary_file`` (lines ``user:password``) turns on usrpwd authentication of
    clients; ``access_control`` is inserted as-is (see :func:`insert_access_control`);
    ``tls`` serves the ``tls/`` endpoints (see :class:`Tls`).
    """
    if not listen:
        raise InputError("a router needs at least one listen endpoint, e.g. tcp/0.0.0.0:7447")
    cfg = _base_config(
        "router",
        listen=listen,
        connect=connect,
        lease_ms=lease_ms,
        user=None,
        password=None,
        gossip=True,
        connect_timeout_ms=None,
        tls=tls,
    )
    if dictionary_file is not None:
        path = Path(dictionary_file)
        if not path.is_file():
            raise InputError(f"auth dictionary {path} does not exist: write 'user:password' lines")
        _insert(cfg, "transport/auth/usrpwd/dictionary_file", str(path))
    if access_control is not None:
        insert_access_control(cfg, access_control)
    return cfg


def client_config(
    connect: Sequence[str],
    *,
    lease_ms: int = DEFAULT_LEASE_MS,
    user: str | None = None,
    password: str | None = None,
    connect_timeout_ms: int | None = None,
    tls: Tls | None = None,
) -> zenoh.Config:
    """A client config that talks only through the router(s) at ``connect``.

    ``connect_timeout_ms`` (-1 = forever) lets a client wait for a router that is still
    starting; by default opening fails at once when no router answers. ``tls``: the files
    for ``tls/`` routers (see :class:`Tls`).
    """
    if not connect:
        raise InputError("a client needs a router to connect to, e.g. tcp/127.0.0.1:7447")
    return _base_config(
        "client",
        listen=None,
        connect=connect,
        lease_ms=lease_ms,
        user=user,
        password=password,
        gossip=None,
        connect_timeout_ms=connect_timeout_ms,
        tls=tls,
    )


def peer_config(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    *,
    lease_ms: int = DEFAULT_LEASE_MS,
    user: str | None = None,
    password: str | None = None,
) -> zenoh.Config:
    """A peer config (gossip on, no multihop). Peers do not relay for other peers."""
    return _base_config(
        "peer",
        listen=list(listen) if listen else ["tcp/127.0.0.1:0"],
        connect=connect,
        lease_ms=lease_ms,
        user=user,
        password=password,
        gossip=True,
        connect_timeout_ms=None,
    )


def set_open_timeout(cfg: zenoh.Config, seconds: float) -> zenoh.Config:
    """Give up a link's handshake after ``seconds`` (at least 0.1 s; zenoh's default is 10 s)."""
    _insert(cfg, "transport/unicast/open_timeout", max(100, int(seconds * 1000)))
    return cfg


def insert_access_control(cfg: zenoh.Config, access_control: Mapping[str, Any]) -> zenoh.Config:
    """Insert an ``access_control`` section (``enabled``, ``default_permission``, ``rules``,
    ``subjects``, ``policies``) into ``cfg`` and return it; Zenoh validates the content."""
    if not isinstance(access_control, Mapping):
        raise InputError("access_control must be a mapping (the JSON of zenoh's access_control)")
    try:
        cfg.insert_json5("access_control", json.dumps(dict(access_control)))
    except zenoh.ZError as exc:
        m = re.search(r'msg: "(.*?)"', str(exc))
        why = m.group(1).replace("\\`", "`") if m else _short(exc)
        raise InputError(f"bad access_control ({why}); fix the ACL file (zenoh's access_control: enabled, "
                         "default_permission, rules, subjects, policies)") from None
    return cfg


# ---------------------------------------------------------------------------------------
# Sessions and the router
# ---------------------------------------------------------------------------------------


def _open(cfg: zenoh.Config, what: str) -> zenoh.Session:
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        text = _short(exc)
        if "Address already in use" in text:
            raise InputError(
                f"cannot open {what}: address already in use; pick another port "
                f"(--listen {'tls' if 'tls/' in what else 'tcp'}/0.0.0.0:PORT) or stop the process that holds it"
            ) from None
        if "Unable to connect" in text:
            tls = "tls/" in text
            listening = _listening(_connect_endpoints(cfg))
            served_tls = None if tls or not listening else tls_instead_of_tcp(listening[0])
            if served_tls:
                raise InputError(f"cannot open {what}: {served_tls}") from None
            if listening:  # a port that takes TCP now but took no session: most likely a refusal
                user = _config_value(cfg, "transport/auth/usrpwd/user")
                login = (f"this login {user!r}: check its password, or drop the credentials if that router runs "
                         "without --auth-dictionary" if user else
                         "an anonymous session: it wants a login (give --credentials, the run's secrets/NAME.json)")
                raise InputError(
                    f"cannot open {what}: something listens at {listening[0]} but took no session in the time given "
                    f"({text}); if it is a router, it most likely refuses {login}"
                    + ("; or it refuses this TLS handshake (--tls-ca, --tls-cert/--tls-key)" if tls else
                       "; or it serves tls/ (dial tls/HOST:PORT)")
                    + "; or it is no zenoh router of this version, or a forwarder whose router is not up yet"
                ) from None
            raise InputError(
                f"cannot open {what}: nothing listens there ({text}); start a router (`swarm router --listen ...`, "
                "or the world node), or fix the connect endpoint"
            ) from None
        if "Cannot assign requested address" in text or "Can not create a new TCP listener" in text:
            raise InputError(
                f"cannot open {what}: {text}; listen on an address of this host (tcp/0.0.0.0:PORT for "
                "every interface, tcp/127.0.0.1:PORT for this host only)"
            ) from None
        if "lookup address" in text:
            raise InputError(
                f"cannot open {what}: {text}: its host is not a name this host can resolve, nor an IP address; "
                "fix the endpoint's host (e.g. tcp/0.0.0.0:PORT to listen on every interface)"
            ) from None
        raise InputError(f"cannot open {what}: {text}") from None


def _config_value(cfg: zenoh.Config, key: str) -> Any:
    try:
        return json.loads(cfg.get_json(key))
    except (zenoh.ZError, ValueError):
        return None


def _connect_endpoints(cfg: zenoh.Config) -> list[str]:
    eps = _config_value(cfg, "connect/endpoints")
    return [e for e in eps if isinstance(e, str)] if isinstance(eps, list) else []


def _listening(endpoints: Sequence[str], timeout_s: float = 1.0) -> list[str]:
    """Those of ``endpoints`` (tcp/, tls/) whose port takes a TCP connection now."""
    out = []
    for ep in endpoints:
        m = _ENDPOINT_RE.fullmatch(ep)
        if m is None or m.group("proto") not in ("tcp", "tls"):
            continue
        try:
            socket.create_connection((m.group("host").strip("[]"), int(m.group("port"))), timeout=timeout_s).close()
        except OSError:
            continue
        out.append(ep)
    return out


def _describe(cfg: zenoh.Config) -> str:
    mode = json.loads(cfg.get_json("mode")) or "peer"
    eps = json.loads(cfg.get_json("listen/endpoints" if mode == "router" else "connect/endpoints"))
    return f"a zenoh {mode} session ({', '.join(eps) if isinstance(eps, list) else eps})"


@contextlib.contextmanager
def open_session(cfg: zenoh.Config) -> Iterator[zenoh.Session]:
    """Open a session for the ``with`` block and close it after; InputError if it fails."""
    session = _open(cfg, _describe(cfg))
    try:
        yield session
    finally:
        session.close()


@contextlib.asynccontextmanager
async def open_session_async(cfg: zenoh.Config, on_slow: Callable[[], None] | None = None,
                             slow_s: float = 2.0) -> AsyncIterator[zenoh.Session]:
    """:func:`open_session` for a coroutine: the (blocking) open runs on a daemon thread, so
    the loop stays free and a signal (Ctrl-C, SIGTERM) cancels the wait at once instead of
    after the connect timeout. A session that opens after its waiter is gone is closed.
    ``on_slow`` is called once if the open takes longer than ``slow_s`` (to say so)."""
    loop = asyncio.get_running_loop()
    fut: asyncio.Future[zenoh.Session] = loop.create_future()

    def hand_over(session: zenoh.Session | None, exc: BaseException | None) -> None:
        if fut.cancelled():
            if session is not None:
                session.close()
        elif exc is not None:
            fut.set_exception(exc)
        else:
            fut.set_result(session)

    def work() -> None:
        session, error = None, None
        try:
            session = _open(cfg, _describe(cfg))
        except BaseException as exc:  # handed to the waiter, raised there
            error = exc
        try:
            loop.call_soon_threadsafe(hand_over, session, error)
        except RuntimeError:  # the loop is closed: nobody waits any more
            if session is not None:
                session.close()

    log.debug("opening %s", _describe(cfg))
    threading.Thread(target=work, name="zenoh-open", daemon=True).start()
    try:
        if on_slow is not None:
            done, _ = await asyncio.wait({fut}, timeout=slow_s)  # neither cancels nor raises
            if not done:
                on_slow()
        session = await fut
    except asyncio.CancelledError:
        fut.cancel()  # the thread closes the session if it opens after all
        raise
    try:
        yield session
    finally:
        await _close_bounded(session, CLOSE_WAIT_S)


CLOSE_WAIT_S = 2.0
"""How long :func:`open_session_async` waits for a session to close. Over a live link it takes
milliseconds; with its router hung (stopped, or cut off without a reset) zenoh's close waits for
the reconnection's pending handshake, up to ``transport/unicast/open_timeout`` (10 s), and a
robot that had already lost its world said so and exited 12 s after the router hung."""


async def _close_bounded(session: zenoh.Session, wait_s: float) -> None:
    """Close ``session`` on a daemon thread and wait for it at most ``wait_s`` seconds: past
    that (a hung router) the process goes on without it, and exiting ends the thread."""
    loop = asyncio.get_running_loop()
    closed: asyncio.Future[None] = loop.create_future()

    def settle() -> None:
        if not closed.done():
            closed.set_result(None)

    def work() -> None:
        try:
            session.close()
        except Exception as exc:  # a close that fails leaves nothing to wait for
            log.debug("closing the zenoh session failed: %s", _short(exc))
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody waits any more
            loop.call_soon_threadsafe(settle)

    threading.Thread(target=work, name="zenoh-close", daemon=True).start()
    with contextlib.suppress(TimeoutError):
        async with asyncio.timeout(wait_s):  # not wait_for: it can swallow a cancel
            await asyncio.shield(closed)
    if not closed.done():
        log.debug("the zenoh session did not close within %g s (its router does not answer); leaving it", wait_s)


class Router:
    """A Zenoh router running inside this process (``mode="router"``).

    ``with Router(["tcp/127.0.0.1:7447"]) as r:`` — ``r.session`` is a full session (the
    world node can publish and subscribe on it directly).
    """

    def __init__(
        self,
        listen: Sequence[str],
        *,
        connect: Sequence[str] = (),
        lease_ms: int = DEFAULT_LEASE_MS,
        dictionary_file: str | Path | None = None,
        access_control: Mapping[str, Any] | None = None,
        tls: Tls | None = None,
    ) -> None:
        self.listen = _endpoints("listen", listen)
        self.config = router_config(
            self.listen,
            connect=connect,
            lease_ms=lease_ms,
            dictionary_file=dictionary_file,
            access_control=access_control,
            tls=tls,
        )
        self._session: zenoh.Session | None = None

    def open(self) -> Self:
        if self._session is None:
            self._session = _open(self.config, f"the zenoh router on {', '.join(self.listen)}")
            log.info("zenoh router listening on %s", ", ".join(self.listen))
        return self

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("Router is not open; use `with Router(...) as r:`")
        return self._session

    def close(self) -> None:
        if self._session is not None:
            session, self._session = self._session, None
            session.close()
            log.info("zenoh router on %s closed", ", ".join(self.listen))

    def __enter__(self) -> Self:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------
# asyncio bridge
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RawSample:
    """What a subscriber callback hands to the loop: key, payload bytes, kind."""

    key: str
    payload: bytes
    kind: Literal["put", "delete"] = "put"
    received_ns: int = field(default=0, compare=False)  # time.monotonic_ns() at arrival


class SampleQueue:
    """A bounded, thread-safe queue filled from any thread and read on one event loop.

    See the module docstring for ``policy`` and ``overflow``. ``counters`` holds
    ``received``, ``dropped_overflow`` and ``dropped_oversize``.
    """

    def __init__(
        self,
        maxsize: int = 1024,
        *,
        policy: Policy = "fifo",
        overflow: Overflow = "drop_oldest",
        loop: asyncio.AbstractEventLoop | None = None,
        max_bytes: int | None = None,
    ) -> None:
        if policy not in ("fifo", "latest"):
            raise InputError(f"queue policy {policy!r}: use 'fifo' or 'latest'")
        if overflow not in ("drop_oldest", "drop_newest"):
            raise InputError(f"overflow {overflow!r}: use 'drop_oldest' or 'drop_newest'")
        if policy == "latest":
            maxsize, overflow = 1, "drop_oldest"
        if isinstance(maxsize, bool) or not isinstance(maxsize, int) or maxsize < 1:
            raise InputError(f"maxsize={maxsize!r}: use an int >= 1")
        self.maxsize = maxsize
        self.policy: Policy = policy
        self.overflow: Overflow = overflow
        self._loop = loop if loop is not None else asyncio.get_running_loop()
        self._lock = threading.Lock()
        self._items: collections.deque[Any] = collections.deque()
        self._wakeup_pending = False
        self._event = asyncio.Event()
        self._counts = {"received": 0, "dropped_overflow": 0, "dropped_oversize": 0}
        self.max_bytes = max_bytes
        """At most this many payload bytes queued (None: no bound but ``maxsize``): a flood of
        1 MB samples into a queue of 65536 took a world to 2.5 GB."""
        self._bytes = 0

    # -- producer side (any thread) -------------------------------------------------------
    def put_threadsafe(self, item: Any) -> None:
        """Enqueue ``item`` from any thread; never blocks, never raises."""
        size = _size(item)
        with self._lock:
            self._counts["received"] += 1
            over_bytes = self.max_bytes is not None and self._bytes + size > self.max_bytes
            if len(self._items) >= self.maxsize or over_bytes:
                if self.overflow == "drop_newest" or (over_bytes and size > self.max_bytes):
                    self._counts["dropped_overflow"] += 1
                    return
                while self._items and (len(self._items) >= self.maxsize or (
                        self.max_bytes is not None and self._bytes + size > self.max_bytes)):
                    self._bytes -= _size(self._items.popleft())
                    self._counts["dropped_overflow"] += 1
            self._items.append(item)
            self._bytes += size
            if self._wakeup_pending:
                return
            self._wakeup_pending = True
        with contextlib.suppress(RuntimeError):  # loop closed: the consumer is gone
            self._loop.call_soon_threadsafe(self._wake)

    def count(self, name: str, n: int = 1) -> None:
        """Add to a counter from any thread."""
        with self._lock:
            self._counts[name] = self._counts.get(name, 0) + n

    def _wake(self) -> None:
        with self._lock:
            self._wakeup_pending = False
        self._event.set()

    # -- consumer side (the loop) ---------------------------------------------------------
    async def get(self) -> Any:
        """The next item, waiting for one. With more behind it, the loop's other tasks run
        first: a consumer that never finds its queue empty would otherwise never give the
        loop back (a realtime robot behind the clock took observations and never decided)."""
        while True:
            with self._lock:
                item = self._take()
                backlog = None if item is None else self._n_left() > 0
                if item is None:
                    self._event.clear()
            if backlog is None:
                await self._event.wait()
                continue
            if backlog:
                try:
                    await asyncio.sleep(0)
                except asyncio.CancelledError:
                    with self._lock:  # not lost to a cancel: the next get() has it first
                        self._put_back(item)
                    raise
            return item

    def _take(self) -> Any | None:
        """The next item, or None (lock held)."""
        if not self._items:
            return None
        item = self._items.popleft()
        self._bytes -= _size(item)
        return item

    def _n_left(self) -> int:
        """Items still queued (lock held)."""
        return len(self._items)

    def _put_back(self, item: Any) -> None:
        """``item`` back in front, as it was before :meth:`_take` (lock held)."""
        self._items.appendleft(item)
        self._bytes += _size(item)

    def get_nowait(self) -> Any | None:
        """The next item, or None when empty."""
        with self._lock:
            if not self._items:
                return None
            item = self._items.popleft()
            self._bytes -= _size(item)
            return item

    def drain(self) -> list[Any]:
        """Every queued item, oldest first."""
        with self._lock:
            items = list(self._items)
            self._items.clear()
            self._bytes = 0
            return items

    def qsize(self) -> int:
        with self._lock:
            return len(self._items)

    @property
    def counters(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)


class FairSampleQueue(SampleQueue):
    """A :class:`SampleQueue` that keeps one FIFO per key and drops a flooder's items, not
    its neighbours': one sender's samples (its key: ``radio/<id>/tx``) can no longer push
    the others' out, nor queue ahead of them.

    * Each key holds at most ``key_maxsize`` items and ``key_max_bytes`` payload bytes; past
      that, that key's oldest item goes (``drop_oldest``) or the arriving one
      (``drop_newest``); an item bigger than ``key_max_bytes`` is dropped as it arrives.
    * The whole queue still holds at most ``maxsize`` items and ``max_bytes`` bytes; past
      that, the oldest item of the key holding the most bytes (then items) goes: a longest
      queue drop, so a key that stays within its share of the bound loses nothing.
    * :meth:`get` and :meth:`drain` take the keys in turn (round robin, one item each),
      each key's items in the order they came.

    Measured (bench/bench_flood.py): one robot's batches of valid datagrams, as fast as it
    could send them, pushed 1.5 million samples out of the world's shared FIFO of 65536, the
    team's among them; a lockstep run then waited for a state that had been dropped and failed.
    """

    def __init__(self, maxsize: int = 65536, *, key_maxsize: int = 1024, key_max_bytes: int | None = None,
                 bucket: Callable[[str], Any] | None = None, overflow: Overflow = "drop_oldest",
                 loop: asyncio.AbstractEventLoop | None = None, max_bytes: int | None = None) -> None:
        super().__init__(maxsize, overflow=overflow, loop=loop, max_bytes=max_bytes)
        self._bucket = bucket if bucket is not None else (lambda key: key)
        """Key -> the FIFO it goes in (the key itself by default). Under a wildcard anyone may
        publish on keys without end (``radio/123456/tx``): the world maps every key that names
        no robot of its team to one FIFO, so there are at most team + 1 (the longest-queue
        drop looks at each)."""
        if isinstance(key_maxsize, bool) or not isinstance(key_maxsize, int) or key_maxsize < 1:
            raise InputError(f"key_maxsize={key_maxsize!r}: use an int >= 1")
        self.key_maxsize = key_maxsize
        self.key_max_bytes = key_max_bytes
        self._keys: dict[Any, collections.deque[Any]] = {}  # bucket -> its items; the buckets in turn order
        self._key_bytes: dict[Any, int] = {}
        self._n = 0

    def _pop_key(self, key: Any, left: bool = True) -> Any:
        q = self._keys[key]
        item = q.popleft() if left else q.pop()
        size = _size(item)
        self._key_bytes[key] -= size
        self._bytes -= size
        self._n -= 1
        if not q:
            del self._keys[key], self._key_bytes[key]
        return item

    def _key_full(self, key: Any, size: int) -> bool:
        q = self._keys.get(key)
        if not q:
            return False
        return len(q) >= self.key_maxsize or (self.key_max_bytes is not None
                                               and self._key_bytes[key] + size > self.key_max_bytes)

    def put_threadsafe(self, item: Any) -> None:
        size, key = _size(item), self._bucket(getattr(item, "key", ""))
        with self._lock:
            self._counts["received"] += 1
            if self.key_max_bytes is not None and size > self.key_max_bytes:  # no key may hold it, an empty one neither
                self._counts["dropped_overflow"] += 1
                return
            if self._key_full(key, size):
                if self.overflow == "drop_newest":
                    self._counts["dropped_overflow"] += 1
                    return
                while self._key_full(key, size):  # this key's own oldest make room
                    self._pop_key(key)
                    self._counts["dropped_overflow"] += 1
            if self.max_bytes is not None and size > self.max_bytes:
                self._counts["dropped_overflow"] += 1
                return
            while self._n and (self._n >= self.maxsize
                               or (self.max_bytes is not None and self._bytes + size > self.max_bytes)):
                fat = max(self._keys, key=lambda k: (self._key_bytes[k], len(self._keys[k])))
                if fat == key and self.overflow == "drop_newest":
                    self._counts["dropped_overflow"] += 1
                    return
                self._pop_key(fat)
                self._counts["dropped_overflow"] += 1
            if key not in self._keys:
                self._keys[key] = collections.deque()
                self._key_bytes[key] = 0
            self._keys[key].append(item)
            self._key_bytes[key] += size
            self._bytes += size
            self._n += 1
            if self._wakeup_pending:
                return
            self._wakeup_pending = True
        with contextlib.suppress(RuntimeError):  # loop closed: the consumer is gone
            self._loop.call_soon_threadsafe(self._wake)

    def _next(self) -> Any | None:
        """The next key's oldest item, that key then going to the back of the turn (lock held)."""
        if not self._keys:
            return None
        key = next(iter(self._keys))
        item = self._pop_key(key)
        if key in self._keys:  # its turn is over: to the back
            self._keys[key] = self._keys.pop(key)
            self._key_bytes[key] = self._key_bytes.pop(key)
        return item

    _take = _next  # SampleQueue.get takes the keys in turn through it

    def _n_left(self) -> int:
        return self._n

    def _put_back(self, item: Any) -> None:
        """``item`` back at the front of its key's FIFO, its key first in turn (lock held)."""
        key = self._bucket(getattr(item, "key", ""))
        old = self._keys.pop(key, collections.deque())
        self._keys = {key: collections.deque([item, *old]), **self._keys}
        self._key_bytes = {key: self._key_bytes.pop(key, 0) + _size(item), **self._key_bytes}
        self._bytes += _size(item)
        self._n += 1

    def get_nowait(self) -> Any | None:
        with self._lock:
            return self._next()

    def drain(self) -> list[Any]:
        """Every queued item, the keys in turn (round robin), each key's oldest first."""
        with self._lock:
            out = []
            while self._keys:
                out.append(self._next())
            return out

    def qsize(self) -> int:
        with self._lock:
            return self._n


def _size(item: Any) -> int:
    """Payload bytes of a queued item (a :class:`RawSample`'s; 0 for anything else)."""
    payload = getattr(item, "payload", None)
    return len(payload) if isinstance(payload, bytes | bytearray | memoryview) else 0


class AsyncSubscriber:
    """A Zenoh subscriber (or liveliness subscriber) read with ``await sub.get()``.

    Create it on the event loop's thread. The Zenoh callback only copies ``key`` and
    payload bytes into a :class:`SampleQueue`; decode on the loop with
    :func:`swarm.messages.decode`. Payloads above ``max_payload`` bytes are dropped in the
    callback without copying (``counters["dropped_oversize"]``).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key_expr: str,
        *,
        maxsize: int = 1024,
        policy: Policy = "fifo",
        overflow: Overflow = "drop_oldest",
        liveliness: bool = False,
        history: bool = False,
        max_payload: int = DEFAULT_MAX_PAYLOAD,
        loop: asyncio.AbstractEventLoop | None = None,
        max_bytes: int | None = None,
        fair: dict[str, Any] | None = None,
    ) -> None:
        self.key_expr = key_expr
        if fair is not None:  # one FIFO per key (per sender under a wildcard): FairSampleQueue's arguments
            if policy != "fifo":
                raise InputError("a fair queue is a FIFO per key: use policy='fifo'")
            self.queue: SampleQueue = FairSampleQueue(maxsize, overflow=overflow, loop=loop, max_bytes=max_bytes,
                                                      **fair)
        else:
            self.queue = SampleQueue(maxsize, policy=policy, overflow=overflow, loop=loop, max_bytes=max_bytes)
        self._max_payload = max_payload
        if liveliness:
            self._sub = session.liveliness().declare_subscriber(
                key_expr, self._on_sample, history=history
            )
        else:
            if history:
                raise InputError("history=True is for liveliness subscribers only")
            self._sub = session.declare_subscriber(key_expr, self._on_sample)
        self._closed = False

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # Runs on a Zenoh thread: copy, enqueue, return. No decoding, no Zenoh calls.
        try:
            payload = sample.payload
            if len(payload) > self._max_payload:
                self.queue.count("dropped_oversize")
                return
            kind = "delete" if sample.kind == zenoh.SampleKind.DELETE else "put"
            item = RawSample(str(sample.key_expr), payload.to_bytes(), kind, time.monotonic_ns())
            self.queue.put_threadsafe(item)
        except Exception:  # Zenoh would swallow it; keep a trace instead
            log.exception("subscriber callback on %s failed", self.key_expr)

    async def get(self) -> RawSample:
        return await self.queue.get()

    def get_nowait(self) -> RawSample | None:
        return self.queue.get_nowait()

    def drain(self) -> list[RawSample]:
        return self.queue.drain()

    @property
    def counters(self) -> dict[str, int]:
        return self.queue.counters

    def __aiter__(self) -> AsyncIterator[RawSample]:
        return self._iter()

    async def _iter(self) -> AsyncIterator[RawSample]:
        while True:
            yield await self.queue.get()

    def close(self) -> None:
        """Undeclare the subscriber (idempotent; a no-op once the session is closed)."""
        if not self._closed:
            self._closed = True
            with contextlib.suppress(zenoh.ZError):
                self._sub.undeclare()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def queue_drops(subs) -> dict[str, int]:
    """What the subscribers ``subs`` dropped before their node saw it (too big a payload, a
    full queue), summed: a node adds it to its own counters."""
    out = {"dropped_oversize": 0, "dropped_overflow": 0}
    for sub in subs:
        c = sub.counters
        for name in out:
            out[name] += int(c.get(name, 0))
    return out


def subscribe(
    session: zenoh.Session,
    key_expr: str,
    *,
    maxsize: int = 1024,
    policy: Policy = "fifo",
    overflow: Overflow = "drop_oldest",
    max_bytes: int | None = None,
    fair: dict[str, Any] | None = None,
) -> AsyncSubscriber:
    """:class:`AsyncSubscriber` on ``key_expr`` (call on the loop's thread); with ``fair``
    (``{"key_maxsize": ..., "key_max_bytes": ...}``), one FIFO per key (:class:`FairSampleQueue`)."""
    return AsyncSubscriber(session, key_expr, maxsize=maxsize, policy=policy, overflow=overflow, max_bytes=max_bytes,
                           fair=fair)


def subscribe_liveliness(
    session: zenoh.Session, key_expr: str, *, history: bool = True, maxsize: int = 4096
) -> AsyncSubscriber:
    """Liveliness changes on ``key_expr`` as :class:`RawSample` (``kind`` put/delete).

    ``history=True`` first reports the tokens alive now. The FIFO is large and
    drop-newest: a liveliness change is never silently replaced by a later one.
    """
    return AsyncSubscriber(
        session,
        key_expr,
        maxsize=maxsize,
        overflow="drop_newest",
        liveliness=True,
        history=history,
    )


def declare_token(session: zenoh.Session, key: str) -> zenoh.LivelinessToken:
    """Declare a liveliness token on the concrete ``key`` (undeclare it, or close the session)."""
    _require_concrete(key)
    return session.liveliness().declare_token(key)


def on_link_closed(session: zenoh.Session, callback: Callable[[], None],
                   opened: Callable[[], None] | None = None) -> zenoh.TransportEventsListener:
    """Call ``callback()`` when a transport of ``session`` (a client's: the one to its router)
    closes, on Zenoh's thread and before it reconnects (which declares the session's tokens
    again, a few milliseconds on), and ``opened()`` when one opens after that (the first, at the
    session's open, is not told); undeclare what it returns to stop."""

    def event(e: zenoh.TransportEvent) -> None:
        if e.kind == zenoh.SampleKind.DELETE:
            callback()
        elif e.kind == zenoh.SampleKind.PUT and opened is not None:
            opened()

    return session.info.declare_transport_events_listener(event, history=False)


class StandStill:
    """Whether this process stood still long enough with no CPU (SIGSTOP, a host that gave it
    none) for its router to drop it, though the router is fine. ``run`` beats on the event loop
    every ``period_s``; a beat late by more than :meth:`enough_s`, with the process given under
    a quarter of that time on the CPU, is noted in ``away`` (a long
    computation also holds the loop, but the process works meanwhile and Zenoh's own threads
    keep the link). Alone it proves nothing (a put blocked on a congested link also holds the
    loop without CPU): it is taken for the cause only of a link lost meanwhile. The clocks are
    arguments so that a test can hold them."""

    NOTED_S = 10.0
    """How long after it a stand-still is taken for the cause of a lost link."""

    def __init__(self, lease_ms: int, monotonic: Callable[[], float] = time.monotonic,
                 process_time: Callable[[], float] = time.process_time):
        self.lease_s = lease_ms / 1000.0
        self._monotonic, self._process_time = monotonic, process_time
        self.away: tuple[float, float] | None = None
        """(when, seconds): the last stand-still past the lease, and how long it was."""
        self._beat: tuple[float, float, float] | None = None  # (monotonic, process_time, period_s)

    KEEP_ALIVES_PER_LEASE = 4
    """Zenoh's ``transport/link/tx/keep_alive`` (its default, which this project keeps): a link
    with nothing else to send sends a keep-alive every lease / 4."""

    def enough_s(self, period_s: float) -> float:
        """The shortest lateness of a beat that can have cost the link. The router drops a link
        silent for a lease; a process that stops just before its next keep-alive was already
        silent a quarter lease, and a beat's lateness misses up to ``period_s`` of a stop that
        began inside its sleep. So a stop of 0.8 s could end a 1.0 s lease, and show as a beat
        0.55 s late (the old rule, later than the whole lease, missed stops of about one lease)."""
        return self.lease_s * (1 - 1 / self.KEEP_ALIVES_PER_LEASE) - period_s

    def beat(self, period_s: float) -> None:
        self._beat = (self._monotonic(), self._process_time(), period_s)

    async def run(self, period_s: float = 0.25) -> None:
        self.beat(period_s)
        while True:
            await asyncio.sleep(period_s)
            self.stood_still()
            self.beat(period_s)

    def stood_still(self) -> bool:
        """Whether the process stood still past the lease since the last beat (noted in
        ``away``), or did within ``NOTED_S``. Zenoh's thread may ask too: woken from a SIGSTOP,
        it can see the link closed before the loop has beaten again, and the gap since the
        last beat tells it as well."""
        beat = self._beat
        if beat is None:
            return self.away is not None
        last, cpu_last, period_s = beat
        now = self._monotonic()
        gap = now - last - period_s
        if gap > max(self.enough_s(period_s), 0.0) and self._process_time() - cpu_last < gap / 4:
            self.away = (now, gap)
        return self.away is not None and now - self.away[0] < self.NOTED_S

    def recent_s(self) -> float | None:
        """How long the process stood still, where it did within ``NOTED_S``; else None."""
        if self.away is not None and self._monotonic() - self.away[0] < self.NOTED_S:
            return self.away[1]
        return None

    def line(self) -> str:
        """What the stand-still in ``recent_s`` did, in words (where there was one)."""
        return (f"this process stood still for at least {self.recent_s():.1f} s (stopped, or starved of CPU), with its link's "
                f"keep-alives {self.lease_s / self.KEEP_ALIVES_PER_LEASE:.2f} s apart enough to outlast the lease of "
                f"{self.lease_s:.1f} s, so the router dropped it")


def declare_publisher(
    session: zenoh.Session,
    key: str,
    *,
    congestion: Literal["block", "drop"] = "block",
    express: bool = False,
    priority: zenoh.Priority | None = None,
) -> zenoh.Publisher:
    """A publisher on the concrete ``key``; ``congestion="block"`` by default.

    Zenoh's default for ``put`` is DROP, which discards a message when the link's queue
    (2 batches per priority) stays full for ``wait_before_drop`` (1 ms): on two busy cores
    the radio bench lost bursts of 6 datagrams that way. BLOCK waits instead (the link is
    closed after 5 s). Use ``"drop"`` for telemetry that may be lost.
    """
    _require_concrete(key)
    if congestion not in ("block", "drop"):
        raise InputError(f"congestion {congestion!r}: use 'block' or 'drop'")
    cc = zenoh.CongestionControl.BLOCK if congestion == "block" else zenoh.CongestionControl.DROP
    kwargs: dict[str, Any] = {"congestion_control": cc, "express": express}
    if priority is not None:
        kwargs["priority"] = priority
    return session.declare_publisher(key, **kwargs)


async def wait_matching(publisher: zenoh.Publisher, timeout_s: float = 5.0) -> bool:
    """Wait until ``publisher`` has a matching subscriber; False after ``timeout_s``.

    Note: in zenoh 1.10.2 ``Publisher.matching_status`` returns a ``MatchingStatus``
    object (always truthy), not the ``bool`` its stub promises; read ``.matching``.
    """
    deadline = time.monotonic() + timeout_s
    while not is_matching(publisher):
        if time.monotonic() >= deadline:
            return False
        await asyncio.sleep(0.005)
    return True


def is_matching(publisher: zenoh.Publisher) -> bool:
    """Whether ``publisher`` has a matching subscriber right now."""
    status: Any = publisher.matching_status
    return bool(getattr(status, "matching", status))


# ---------------------------------------------------------------------------------------
# Queryables and queries
# ---------------------------------------------------------------------------------------


def _require_concrete(key: str) -> None:
    if not isinstance(key, str) or not key or "*" in key or "$" in key:
        raise InputError(f"key {key!r} must be concrete (no '*' or '$'): replies use it as is")


class PendingQuery:
    """A query handed to the loop. Reply with :meth:`reply` (on the queryable's own key)."""

    __slots__ = ("_done", "_query", "key", "parameters", "payload", "selector")

    def __init__(self, key: str, query: zenoh.Query) -> None:
        self.key = key
        self.selector = str(query.key_expr)
        self.parameters = str(query.parameters)
        self.payload = b"" if query.payload is None else query.payload.to_bytes()
        self._query = query
        self._done = False

    def reply(self, payload: bytes, *, final: bool = True) -> None:
        """Reply on the concrete key; ``final`` ends the query (no more replies)."""
        self._query.reply(self.key, payload)
        if final:
            self.finish()

    def reply_err(self, message: str) -> None:
        """Reply with an error and end the query."""
        self._query.reply_err(message.encode())
        self.finish()

    def finish(self) -> None:
        """End the query (the querier stops waiting for this queryable)."""
        if not self._done:
            self._done = True
            self._query.drop()


Handler = Callable[[PendingQuery], bytes | Awaitable[bytes]]


class AsyncQueryable:
    """A queryable on a concrete key whose queries are answered on the event loop.

    ``await q.serve(handler)`` answers each query with ``handler(query) -> bytes`` (sync or
    async); a raising handler sends ``reply_err`` with one line and the loop goes on.
    Or read :meth:`get` yourself and call :meth:`PendingQuery.reply`.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        *,
        maxsize: int = 64,
        loop: asyncio.AbstractEventLoop | None = None,
    ) -> None:
        _require_concrete(key)
        self.key = key
        self.queue = SampleQueue(maxsize, overflow="drop_newest", loop=loop)
        self._q = session.declare_queryable(key, self._on_query)
        self._closed = False

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            self.queue.put_threadsafe(PendingQuery(self.key, query))
        except Exception:
            log.exception("queryable callback on %s failed", self.key)

    async def get(self) -> PendingQuery:
        return await self.queue.get()

    async def serve(self, handler: Handler) -> None:
        """Answer queries forever (until cancelled)."""
        while True:
            query = await self.queue.get()
            try:
                result = handler(query)
                if inspect.isawaitable(result):
                    result = await result
                query.reply(bytes(result))  # type: ignore[arg-type]
            except Exception as exc:
                log.warning("query on %s failed: %s", self.key, exc)
                with contextlib.suppress(zenoh.ZError):
                    query.reply_err(f"{type(exc).__name__}: {exc}".splitlines()[0][:300])
            finally:
                with contextlib.suppress(zenoh.ZError):
                    query.finish()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            with contextlib.suppress(zenoh.ZError):
                self._q.undeclare()
            for pending in self.queue.drain():
                with contextlib.suppress(zenoh.ZError):
                    pending.finish()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True, slots=True)
class RawReply:
    """One reply of :func:`query`: ``key`` and ``payload``; ``error`` True for reply_err."""

    key: str
    payload: bytes
    error: bool = False


def query(
    session: zenoh.Session,
    selector: str,
    payload: bytes | None = None,
    *,
    timeout_s: float = 2.0,
) -> list[RawReply]:
    """Send a query and collect every reply (blocking: use ``asyncio.to_thread`` on a loop)."""
    replies = session.get(selector, payload=payload, timeout=timeout_s)
    out: list[RawReply] = []
    for reply in replies:
        ok = reply.ok
        if ok is not None:
            out.append(RawReply(str(ok.key_expr), ok.payload.to_bytes()))
        elif reply.err is not None:
            out.append(RawReply("", reply.err.payload.to_bytes(), error=True))
    return out


def world_runs(session: zenoh.Session, *, timeout_s: float = 1.0) -> list[str]:
    """The runs whose world nodes answer on this router now (their info queryables; blocking)."""
    from swarm.keys import ROOT, is_run_id

    named = {r.key.split("/")[1] for r in query(session, f"{ROOT}/*/world/info", timeout_s=timeout_s)
             if not r.error and r.key.count("/") >= 3}
    return sorted(r for r in named if is_run_id(r))  # a reply on the query's wildcard names none


def alive_tokens(session: zenoh.Session, key_expr: str, *, timeout_s: float = 1.0) -> list[str]:
    """The keys of the liveliness tokens alive now on ``key_expr`` (blocking)."""
    return sorted({str(r.ok.key_expr) for r in session.liveliness().get(key_expr, timeout=timeout_s) if r.ok is not None})
