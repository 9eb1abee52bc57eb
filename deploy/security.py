"""Per-run credentials and the Zenoh access control that keeps every robot on the radio.

A run with auth on has one principal per process role, each with its own random password:

* ``world``: the world node. When it runs the router in-process its own session is not
  subject to the ACL (measured: the ACL filters the router's transport faces, not its local
  session); when it joins an external router it logs in as ``world`` and may do anything
  under ``swarm/<run>/**``.
* ``robot-K``: robot K may publish only its own ``body/K/cmd`` and ``radio/K/tx``, subscribe
  to (and receive) only its own ``body/K/obs`` (which carries its reachable peers), ``radio/K/rx`` and the
  world clock, hold its liveliness token, watch the world's, serve its own ``status`` and
  ``policy`` queryables, and ask ``world/info``. It cannot reach another robot except
  through the world node, which is the radio medium.
* ``operator``: the CLI clients (``swarm status``, ``policy set``, ``leader goto``, the
  launcher's progress line) may query every robot's ``status`` / ``policy``, put on or
  query ``world/control`` (a leader goto, answered) and read ``world/metrics``.

Everything else is denied (``default_permission: deny``), and the router's usrpwd
dictionary refuses anonymous sessions and wrong passwords.

Files (:func:`make_credentials`), in ``<run>/secrets/`` (mode 0700), each mode 0600::

    router.dict       user:password lines, the router's usrpwd dictionary_file
    acl.json          the access_control section (:func:`acl_rules`)
    world.json        {"user": "world", "password": ...}
    robot-0.json ...  one per robot
    operator.json

How zenoh 1.10.2 matches (measured, see ``tests/test_security.py``): a message passes a
rule when one of the rule's ``key_exprs`` *includes* the message's key expression, so a
robot's egress rules must name the wildcards the world and the operator use
(``radio/*/tx``, ``robot/*/status``). Which flow each message needs, seen from the router:

=====================================  =========  ==========================================
what                                   flow       message (key)
=====================================  =========  ==========================================
robot publishes                        ingress    put (own cmd, tx)
its publisher matches the world's sub  egress     declare_subscriber (``body/*/cmd``, ``radio/*/tx``)
robot subscribes                       ingress    declare_subscriber (own obs, rx, peers; clock)
the world's puts reach it              egress     put (the same keys)
liveliness token                       ingress    liveliness_token (own alive)
is a twin running? (before the token)  ingress    liveliness_query (own alive)
                                       egress     liveliness_token (own alive)
watch the world                        ingress    declare_liveliness_subscriber (world/alive)
                                       egress     liveliness_token (world/alive)
serve status / policy                  ingress    declare_queryable, reply (own keys)
                                       egress     query (own keys and ``robot/*/...``)
ask the world                          ingress    query (world/info)
                                       egress     reply (world/info)
=====================================  =========  ==========================================

``python -m deploy.security --run RUN --robots N --out DIR`` writes the same files for a
run started by hand (e.g. ``swarm router --auth-dictionary DIR/router.dict --acl
DIR/acl.json`` on one host, robots with ``--credentials DIR/robot-K.json`` on others).
With ``--tls HOST[,HOST...]`` it also writes, in ``DIR/tls/``, what ``tls/`` links need
(:func:`make_tls`, made with the ``openssl`` command): a CA, the router's certificate for
those hosts, and one client certificate per principal, for mutual TLS.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import secrets
import shutil
import stat
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarm.keys import ROOT, validate_robot_id, validate_run
from worldsim.errors import InputError

log = logging.getLogger(__name__)

WORLD_USER = "world"
OPERATOR_USER = "operator"
SECRETS_DIR = "secrets"
DICTIONARY_NAME = "router.dict"
ACL_NAME = "acl.json"
ENV_CREDENTIALS = "SWARM_CREDENTIALS"
"""A robot's credentials file when ``--credentials`` is not given (the launcher sets it)."""

#: every message kind zenoh 1.10's access control knows
ALL_MESSAGES = (
    "put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
    "liveliness_token", "declare_liveliness_subscriber", "liveliness_query",
)
_ROBOT_USER_RE = re.compile(r"robot-(0|[1-9][0-9]{0,4})")


def robot_user(robot: int) -> str:
    """The username of robot ``robot`` (``robot-3``)."""
    return f"robot-{validate_robot_id(robot)}"


def users(n_robots: int) -> list[str]:
    """Every principal of a run: ``world``, ``robot-0`` .. ``robot-{n-1}``, ``operator``."""
    _check_n(n_robots)
    return [WORLD_USER, *(robot_user(k) for k in range(n_robots)), OPERATOR_USER]


def _check_n(n_robots: int) -> None:
    if isinstance(n_robots, bool) or not isinstance(n_robots, int) or not 1 <= n_robots <= 65536:
        raise InputError(f"robot count must be an int in [1, 65536], got {n_robots!r}")


# ---------------------------------------------------------------------------------------
# The access control section
# ---------------------------------------------------------------------------------------


def _rule(rid: str, messages: list[str], flow: str | list[str], keys: list[str]) -> dict[str, Any]:
    flows = [flow] if isinstance(flow, str) else list(flow)
    return {"id": rid, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": keys}


def robot_rules(run: str, robot: int) -> list[dict[str, Any]]:
    """The allow rules of robot ``robot`` (ids ``robot-K-...``); see the module docstring."""
    p = f"{ROOT}/{validate_run(run)}"
    k = validate_robot_id(robot)
    u = robot_user(k)
    own_out = [f"{p}/body/{k}/cmd", f"{p}/radio/{k}/tx"]
    own_in = [f"{p}/body/{k}/obs", f"{p}/radio/{k}/rx", f"{p}/world/clock"]
    served = [f"{p}/robot/{k}/status", f"{p}/robot/{k}/policy"]
    return [
        _rule(f"{u}-publish", ["put"], "ingress", own_out),
        # the world's wildcard subscribers, declared to the robot so its publishers match
        _rule(f"{u}-match", ["declare_subscriber"], "egress",
              [*own_out, f"{p}/body/*/cmd", f"{p}/radio/*/tx"]),
        _rule(f"{u}-subscribe", ["declare_subscriber"], "ingress", own_in),
        _rule(f"{u}-receive", ["put"], "egress", own_in),
        _rule(f"{u}-token", ["liveliness_token"], "ingress", [f"{p}/robot/{k}/alive"]),
        # is a twin already running? (a liveliness query on its own token, answered by a token)
        _rule(f"{u}-ask-own-token", ["liveliness_query"], "ingress", [f"{p}/robot/{k}/alive"]),
        _rule(f"{u}-own-token", ["liveliness_token"], "egress", [f"{p}/robot/{k}/alive"]),
        _rule(f"{u}-watch-world", ["declare_liveliness_subscriber"], "ingress", [f"{p}/world/alive"]),
        _rule(f"{u}-world-token", ["liveliness_token"], "egress", [f"{p}/world/alive"]),
        _rule(f"{u}-serve", ["declare_queryable", "reply"], "ingress", served),
        _rule(f"{u}-queried", ["query"], "egress",
              [*served, f"{p}/robot/*/status", f"{p}/robot/*/policy"]),
        _rule(f"{u}-ask-world", ["query"], "ingress", [f"{p}/world/info"]),
        _rule(f"{u}-world-answer", ["reply"], "egress", [f"{p}/world/info"]),
    ]


def operator_rules(run: str) -> list[dict[str, Any]]:
    """The allow rules of the CLI clients (ids ``operator-...``)."""
    p = f"{ROOT}/{validate_run(run)}"
    asked = [f"{p}/robot/*/status", f"{p}/robot/*/policy", f"{p}/world/info", f"{p}/world/control"]
    return [
        _rule("operator-ask", ["query"], "ingress", asked),
        _rule("operator-answers", ["reply"], "egress", asked),
        _rule("operator-control", ["put"], "ingress", [f"{p}/world/control"]),
        _rule("operator-control-match", ["declare_subscriber"], "egress", [f"{p}/world/control"]),
        _rule("operator-metrics", ["declare_subscriber"], "ingress", [f"{p}/world/metrics"]),
        _rule("operator-metrics-receive", ["put"], "egress", [f"{p}/world/metrics"]),
    ]


def acl_rules(run: str, n_robots: int) -> dict[str, Any]:
    """zenoh's ``access_control`` section for run ``run`` with robots ``0..n_robots-1``:
    default deny, subjects by username (``world``, ``robot-K``, ``operator``)."""
    validate_run(run)
    _check_n(n_robots)
    p = f"{ROOT}/{run}"
    rules = [_rule("world-all", list(ALL_MESSAGES), ["ingress", "egress"], [f"{p}/**"])]
    subjects = [{"id": WORLD_USER, "usernames": [WORLD_USER]}]
    policies = [{"id": WORLD_USER, "rules": ["world-all"], "subjects": [WORLD_USER]}]
    for k in range(n_robots):
        u = robot_user(k)
        rr = robot_rules(run, k)
        rules += rr
        subjects.append({"id": u, "usernames": [u]})
        policies.append({"id": u, "rules": [r["id"] for r in rr], "subjects": [u]})
    orr = operator_rules(run)
    rules += orr
    subjects.append({"id": OPERATOR_USER, "usernames": [OPERATOR_USER]})
    policies.append({"id": OPERATOR_USER, "rules": [r["id"] for r in orr], "subjects": [OPERATOR_USER]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


# ---------------------------------------------------------------------------------------
# Files
# ---------------------------------------------------------------------------------------


def dictionary_path(folder: str | os.PathLike[str]) -> Path:
    return Path(folder) / DICTIONARY_NAME


def acl_path(folder: str | os.PathLike[str]) -> Path:
    return Path(folder) / ACL_NAME


def credentials_path(folder: str | os.PathLike[str], user: str) -> Path:
    """``<folder>/<user>.json``."""
    return Path(folder) / f"{user}.json"


def secrets_dir(run_dir: str | os.PathLike[str]) -> Path:
    """``<run_dir>/secrets``."""
    return Path(run_dir) / SECRETS_DIR


@dataclass(frozen=True)
class Credentials:
    """What :func:`make_credentials` wrote (paths; the passwords stay out of ``repr``)."""

    folder: Path
    run: str
    n_robots: int
    passwords: dict[str, str] = field(repr=False, default_factory=dict)

    @property
    def dictionary(self) -> Path:
        return dictionary_path(self.folder)

    @property
    def acl(self) -> Path:
        return acl_path(self.folder)

    def file(self, user: str) -> Path:
        return credentials_path(self.folder, user)

    @property
    def world(self) -> Path:
        return self.file(WORLD_USER)

    def robot(self, robot: int) -> Path:
        return self.file(robot_user(robot))

    @property
    def operator(self) -> Path:
        return self.file(OPERATOR_USER)

    def login(self, user: str) -> tuple[str, str]:
        """``(user, password)`` for ``client_config``."""
        return user, self.passwords[user]


def _write_private(path: Path, text: str) -> None:
    """Create ``path`` with mode 0600 (never overwrite, never follow a link) and write it."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
    fd = os.open(path, flags, 0o600)
    try:
        os.fchmod(fd, 0o600)  # whatever the umask
        with os.fdopen(fd, "w") as f:
            fd = -1
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
    finally:
        if fd >= 0:
            os.close(fd)


def make_credentials(
    run_dir: str | os.PathLike[str],
    n_robots: int,
    *,
    run: str | None = None,
    folder: str | os.PathLike[str] | None = None,
) -> Credentials:
    """Write a run's dictionary, ACL and one credentials file per principal.

    ``run`` defaults to the name of ``run_dir`` (runs live in ``<root>/<run>/``); ``folder``
    to ``<run_dir>/secrets``. The folder is made mode 0700, every file mode 0600; files
    that exist already are never overwritten (:class:`InputError`).
    """
    run = validate_run(run if run is not None else Path(run_dir).name)
    names = users(n_robots)
    out = Path(folder) if folder is not None else secrets_dir(run_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out} is a file, not a folder: pass a folder for the credentials (a fresh one)")
    files = [dictionary_path(out), acl_path(out), *(credentials_path(out, u) for u in names)]
    taken = [f for f in files if f.exists() or f.is_symlink()]
    if taken:  # said before any is written: a half-written folder would refuse the next try too
        raise InputError(f"credentials file {taken[0]} already exists: use a fresh folder (a new run, or another --out)")
    try:
        out.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(out, 0o700)
        passwords = {u: secrets.token_urlsafe(24) for u in names}  # [A-Za-z0-9_-]: no ':'
        _write_private(dictionary_path(out), "".join(f"{u}:{passwords[u]}\n" for u in names))
        _write_private(acl_path(out), json.dumps(acl_rules(run, n_robots), indent=1) + "\n")
        for u in names:
            _write_private(credentials_path(out, u), json.dumps({"user": u, "password": passwords[u]}) + "\n")
    except FileExistsError as exc:
        raise InputError(f"credentials file {exc.filename} already exists: use a fresh folder (a new run, or "
                         "another --out)") from None
    except OSError as exc:
        raise InputError(f"cannot write credentials in {out}: {exc.strerror}") from None
    return Credentials(out, run, n_robots, passwords)


TLS_DIR = "tls"
TLS_DAYS = 825
"""Validity of the certificates :func:`make_tls` writes (the most some clients accept)."""
_HOST_RE = re.compile(r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*")


def _san(host: str) -> str:
    """``host`` as a subjectAltName entry: ``IP:`` for an address, ``DNS:`` for a name."""
    import ipaddress

    try:
        return f"IP:{ipaddress.ip_address(host.strip('[]'))}"
    except ValueError:
        if not _HOST_RE.fullmatch(host) or len(host) > 253:
            raise InputError(f"--tls {host!r} is not a host name or an IP address; give the names and addresses "
                             "the clients dial, e.g. --tls field-router.local,10.0.0.5") from None
        return f"DNS:{host}"


def check_tls_free(folder: str | os.PathLike[str], principals: list[str]) -> None:
    """InputError if any file :func:`make_tls` would write into ``folder`` exists already."""
    out = Path(folder)
    if out.exists() and not out.is_dir():
        raise InputError(f"{out} is a file, not a folder: use a fresh --out folder")
    for n in ["ca", "router", *principals]:
        for ext in (".pem", ".key"):
            if (out / f"{n}{ext}").exists() or (out / f"{n}{ext}").is_symlink():
                raise InputError(f"TLS file {out / f'{n}{ext}'} already exists: use a fresh --out folder")


def make_tls(folder: str | os.PathLike[str], hosts: list[str], principals: list[str],
             days: int = TLS_DAYS) -> dict[str, Path]:
    """Write a CA, the router's certificate for ``hosts`` and one client certificate per
    principal into ``folder`` (made mode 0700; keys mode 0600, never overwritten), with the
    ``openssl`` command. Returns the paths by name: ``ca``, ``router``, ``router.key``, and
    ``<principal>`` / ``<principal>.key`` (the subject's common name is the principal, which
    an ACL subject's ``cert_common_names`` can match). The CA's key stays in the folder: keep
    it off the robots' hosts."""
    if shutil.which("openssl") is None:
        raise InputError("--tls needs the openssl command to make the certificates; install openssl")
    if not hosts:
        raise InputError("--tls needs the hosts the clients dial, e.g. --tls field-router.local,10.0.0.5")
    sans = ",".join(_san(h) for h in hosts)
    out = Path(folder)
    names = ["ca", "router", *principals]
    check_tls_free(out, principals)
    try:
        out.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(out, 0o700)
        with tempfile.TemporaryDirectory(dir=out) as tmp:
            work = Path(tmp)

            def openssl(*args: str) -> None:
                r = subprocess.run(["openssl", *args], cwd=work, capture_output=True, text=True, timeout=120)
                if r.returncode != 0:
                    last = (r.stderr.strip().splitlines() or ["?"])[-1]
                    raise InputError(f"openssl {args[0]} failed ({last}); check the openssl install")

            openssl("req", "-x509", "-newkey", "rsa:3072", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
                    "-days", str(days), "-subj", "/CN=swarm-ca", "-addext", "basicConstraints=critical,CA:TRUE",
                    "-addext", "keyUsage=critical,keyCertSign,cRLSign")
            leaf = {"router": f"subjectAltName={sans}\nextendedKeyUsage=serverAuth\n"}
            leaf.update({p: f"subjectAltName=DNS:{p}\nextendedKeyUsage=clientAuth\n" for p in principals})
            for name, ext in leaf.items():
                (work / f"{name}.ext").write_text(ext + "basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature,"
                                                  "keyEncipherment\n")
                openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr",
                        "-subj", f"/CN={name}")
                openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                        "-out", f"{name}.pem", "-days", str(days), "-extfile", f"{name}.ext")
            paths: dict[str, Path] = {}
            for name in names:
                for ext, key in ((".pem", name), (".key", f"{name}.key")):
                    _write_private(out / f"{name}{ext}", (work / f"{name}{ext}").read_text())
                    paths[key] = out / f"{name}{ext}"
    except FileExistsError as exc:
        raise InputError(f"TLS file {exc.filename} already exists: use a fresh --out folder") from None
    except OSError as exc:
        raise InputError(f"cannot write the TLS files in {out}: {exc.strerror}") from None
    return paths


def load_credentials(path: str | os.PathLike[str]) -> tuple[str, str]:
    """``(user, password)`` from a credentials file (``{"user": ..., "password": ...}``)."""
    p = Path(path)
    try:
        mode = p.stat().st_mode
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise InputError(f"credentials file {p} not found") from None
    except OSError as exc:
        raise InputError(f"cannot read credentials file {p}: {exc.strerror}") from None
    except ValueError:
        raise InputError(f"credentials file {p} is not JSON: expected {{\"user\": ..., \"password\": ...}}") from None
    if (not isinstance(data, dict) or not isinstance(data.get("user"), str) or not data["user"]
            or not isinstance(data.get("password"), str) or not data["password"]):
        raise InputError(f"credentials file {p} must hold {{\"user\": \"...\", \"password\": \"...\"}}")
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        log.warning("credentials file %s is readable by others (mode %o): chmod 600 it", p, mode & 0o777)
    return data["user"], data["password"]


def check_robot_login(user: str, robot: int) -> None:
    """Refuse a robot credentials file that belongs to another robot or role."""
    if user in (WORLD_USER, OPERATOR_USER) or (_ROBOT_USER_RE.fullmatch(user) and user != robot_user(robot)):
        raise InputError(f"these credentials are the login {user!r}, not robot {robot}'s ({robot_user(robot)!r}): "
                         f"pass --credentials <run>/secrets/{robot_user(robot)}.json")


def check_dictionary(path: str | os.PathLike[str], flag: str = "--auth-dictionary") -> str:
    """A usrpwd dictionary a router can use: readable, one ``user:password`` per line, at
    least one. An empty one would start a router nobody can log in to."""
    p = Path(path)
    try:
        lines = [ln for ln in p.read_text().splitlines() if ln.strip()]
    except FileNotFoundError:
        raise InputError(f"{flag} {p}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read {flag} {p} ({getattr(exc, 'strerror', None) or exc})") from None
    if not lines:
        raise InputError(f"{flag} {p} is empty: nobody could log in; write user:password lines")
    for k, ln in enumerate(lines, 1):
        user, sep, password = ln.partition(":")
        if not sep or not user.strip() or not password:
            raise InputError(f"{flag} {p} line {k}: expected user:password")
        if user != user.strip():
            raise InputError(f"{flag} {p} line {k}: the user name has spaces around it; remove them")
    return str(p)


def load_acl(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``access_control`` JSON object in ``path``."""
    p = Path(path)
    try:
        acl = json.loads(p.read_text())
    except OSError as exc:
        raise InputError(f"cannot read ACL file {p} ({exc.strerror}); pass the acl.json that "
                         "python -m deploy.security (or swarm launch, in runs/<run>/secrets/) wrote") from None
    except ValueError:
        raise InputError(f"ACL file {p} is not JSON: fix it or regenerate it") from None
    if not isinstance(acl, dict):
        raise InputError(f"ACL file {p} must hold a JSON object (zenoh's access_control section)")
    return acl


def acl_needs_logins(acl: Any) -> bool:
    """Whether an ``access_control`` section names its subjects by usernames (as
    :func:`acl_rules` does): then a router needs a dictionary, or every session is refused.
    Subjects by certificate common names or by interfaces, or a default of allow, need none."""
    if not isinstance(acl, dict) or acl.get("enabled") is False or acl.get("default_permission") == "allow":
        return False
    return any(sub.get("usernames") for sub in _dicts(acl.get("subjects")))


def acl_needs_mtls(acl: Any) -> bool:
    """Whether an enforcing ACL names subjects by certificate common names: only a router
    with mutual TLS (its --tls-ca) learns them, so without it every such session is refused."""
    if not isinstance(acl, dict) or acl.get("enabled") is False or acl.get("default_permission") == "allow":
        return False
    return any(sub.get("cert_common_names") for sub in _dicts(acl.get("subjects")))


def _strings(value: Any) -> list[str]:
    return [v for v in value if isinstance(v, str)] if isinstance(value, list) else []


def _dicts(value: Any) -> list[dict]:
    return [v for v in value if isinstance(v, dict)] if isinstance(value, list) else []


def check_acl_usable(acl: Any, dictionary: Any, tls_ca: Any) -> None:
    """InputError when the router given ``acl`` could admit none of its subjects: usernames
    without a ``--auth-dictionary``, certificate names without mutual TLS (``--tls-ca``)."""
    if acl_needs_logins(acl) and not dictionary:
        raise InputError("--acl names its subjects by usernames, and there is no --auth-dictionary: every session "
                         "would be refused; give the dictionary (router.dict beside acl.json)")
    if acl_needs_mtls(acl) and not tls_ca:
        raise InputError("--acl names its subjects by certificate common names, which only mutual TLS shows: "
                         "listen on tls/ with --tls-ca (the CA that signed the clients' certificates)")


def check_fits_run(run: str, n_robots: int, acl: dict[str, Any] | None = None, acl_file: str = "",
                   dictionary: str | None = None) -> None:
    """InputError when an ACL or a dictionary made by :func:`make_credentials` is another
    run's, or lacks a robot of the team: the router would then refuse robots (or the world)
    that the run needs, and each would blame another (no world answered, the robots did not
    come). An ACL written by hand, naming no run of its own, is taken as it is."""
    made = f"python -m deploy.security --run {run} --robots {n_robots} --out DIR"
    if isinstance(acl, dict):  # malformed parts are left to zenoh's own check of the section
        keys = [k for r in _dicts(acl.get("rules")) for k in _strings(r.get("key_exprs"))]
        # only literal run names: a chunk with a wildcard (*, $*) may match this run
        runs = {c for k in keys if k.startswith(f"{ROOT}/") and k.count("/") >= 2
                for c in [k.split("/")[1]] if "*" not in c and "$" not in c}
        # a key with a wildcard in its root or run chunk may match this run's keys
        wild = any("*" in c or "$" in c for k in keys for c in k.split("/")[:2])
        if runs and run not in runs and not wild:
            raise InputError(f"--acl {acl_file} is for run {', '.join(sorted(runs))!r}, not --run {run!r}: the router "
                             f"would refuse this run's every key; pass that run's acl.json, or make one ({made})")
        names = {u for sub in _dicts(acl.get("subjects")) for u in _strings(sub.get("usernames"))}
        robots = {u for u in names if _ROBOT_USER_RE.fullmatch(u)}
        missing = [robot_user(k) for k in range(n_robots) if robot_user(k) not in robots]
        if robots and missing:
            raise InputError(f"--acl {acl_file} has no rules for {missing[0]} (it was made for {len(robots)} robots, the "
                             f"team has {n_robots}): make one for this team ({made})")
    if dictionary is not None:
        users_in = {ln.partition(":")[0] for ln in Path(dictionary).read_text().splitlines() if ln.strip()}
        robots = {u for u in users_in if _ROBOT_USER_RE.fullmatch(u)}
        missing = [robot_user(k) for k in range(n_robots) if robot_user(k) not in robots]
        if robots and missing:
            raise InputError(f"--auth-dictionary {dictionary} has no login {missing[0]} (it holds {len(robots)} robots', "
                             f"the team has {n_robots}): make one for this team ({made})")


def operator_credentials_for(root: str | os.PathLike[str], run: str) -> Path | None:
    """``<root>/<run>/secrets/operator.json`` if that file exists, else None."""
    p = credentials_path(secrets_dir(Path(root) / validate_run(run)), OPERATOR_USER)
    return p if p.is_file() else None


def _team_size(text: str) -> int:
    """``--robots``: plain decimal (``int`` took ``1_0`` as 10)."""
    from worldsim.errors import plain_int, plain_int_error

    v = plain_int(text)
    if v is None:
        raise argparse.ArgumentTypeError(plain_int_error(text))
    return v


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.security",
                                 description="write a run's router dictionary, ACL and credentials files")
    ap.add_argument("--run", required=True, help="run id (the key prefix swarm/<run>/)")
    ap.add_argument("--robots", type=_team_size, required=True, help="team size")
    ap.add_argument("--out", required=True, type=os.path.expanduser, help="folder to create (mode 0700; ~ is the home folder)")
    ap.add_argument("--tls", metavar="HOST[,HOST...]",
                    help="also write OUT/tls/: a CA, the router's certificate for these hosts (the names and "
                         "addresses clients dial) and a client certificate per principal (needs openssl)")
    a = ap.parse_args(argv)
    try:
        hosts = [h.strip() for h in a.tls.split(",") if h.strip()] if a.tls is not None else None
        if hosts is not None:  # what --tls cannot do is said before anything is written
            if not hosts:
                raise InputError("--tls needs the hosts the clients dial, e.g. --tls field-router.local,10.0.0.5")
            for h in hosts:
                _san(h)
            if shutil.which("openssl") is None:
                raise InputError("--tls needs the openssl command to make the certificates; install openssl")
            check_tls_free(Path(a.out) / TLS_DIR, users(a.robots))
        creds = make_credentials(a.out, a.robots, run=a.run, folder=a.out)
        tls = make_tls(Path(a.out) / TLS_DIR, hosts, users(a.robots)) if hosts is not None else None
    except InputError as exc:
        sys.stderr.write(f"python -m deploy.security: error: {exc}\n")
        return 2
    sys.stdout.write(f"wrote {creds.dictionary}, {creds.acl} and {len(creds.passwords)} credentials files "
                     f"in {creds.folder}\n")
    if tls is not None:
        sys.stdout.write(f"wrote a CA, the router's certificate for {', '.join(hosts)} and {len(tls) // 2 - 2} "
                         f"client certificates in {Path(a.out) / TLS_DIR} (keep ca.key off the robots' hosts)\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
