"""TLS links (``tls/HOST:PORT``): the ``--tls-*`` flags, checked before anything opens, and
runs over TLS with and without mutual TLS, on loopback.

The certificates are made for each test session with the ``openssl`` command (a CA, a server
certificate for ``localhost`` and 127.0.0.1, a client certificate), as a user would make them."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import time
from pathlib import Path

import pytest
from runtime_helpers import Procs

from swarm.transport import Router, Tls, client_config, free_port, open_session, router_config
from worldsim.errors import InputError

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")

V3_CA = "basicConstraints=critical,CA:TRUE\nkeyUsage=critical,keyCertSign,cRLSign\n"


def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def _signed(d: Path, name: str, subject: str, ext: str) -> None:
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr",
             "-subj", subject, cwd=d)
    (d / f"{name}.ext").write_text(ext)
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext", cwd=d)


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("pki")
    (d / "ca.ext").write_text(V3_CA)
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
             "-subj", "/CN=swarm-test-ca", "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d)
    _signed(d, "server", "/CN=localhost",
            "subjectAltName=DNS:localhost,IP:127.0.0.1\nextendedKeyUsage=serverAuth\nbasicConstraints=CA:FALSE\n")
    _signed(d, "client", "/CN=robot", "subjectAltName=DNS:robot\nextendedKeyUsage=clientAuth\nbasicConstraints=CA:FALSE\n")
    _signed(d, "elsewhere", "/CN=elsewhere",  # a router certificate for another host
            "subjectAltName=DNS:elsewhere.invalid\nextendedKeyUsage=serverAuth\nbasicConstraints=CA:FALSE\n")
    # a CA of nobody's: what a client trusts by mistake, and a client certificate it signed
    other = d / "other"
    other.mkdir()
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
             "-subj", "/CN=another-ca", "-addext", "basicConstraints=critical,CA:TRUE", cwd=other)
    _signed(other, "client", "/CN=stranger",
            "subjectAltName=DNS:stranger\nextendedKeyUsage=clientAuth\nbasicConstraints=CA:FALSE\n")
    return d


def _server(pki: Path, mutual: bool = True) -> Tls:
    return Tls(ca=str(pki / "ca.pem") if mutual else None, cert=str(pki / "server.pem"), key=str(pki / "server.key"))


def _client(pki: Path, cert: bool = True, ca: Path | None = None) -> Tls:
    return Tls(ca=str(ca or pki / "ca.pem"), cert=str(pki / "client.pem") if cert else None,
               key=str(pki / "client.key") if cert else None)


def _cfg_value(cfg, key: str):
    return json.loads(cfg.get_json(key))


# --- the flags, checked before anything opens ---------------------------------------------


def test_a_tls_router_config_holds_its_files_and_mutual_tls(pki: Path) -> None:
    ep = f"tls/127.0.0.1:{free_port()}"
    cfg = router_config([ep], tls=_server(pki))
    base = "transport/link/tls/"
    assert _cfg_value(cfg, base + "listen_certificate") == str((pki / "server.pem").resolve())
    assert _cfg_value(cfg, base + "listen_private_key") == str((pki / "server.key").resolve())
    assert _cfg_value(cfg, base + "root_ca_certificate") == str((pki / "ca.pem").resolve())
    assert _cfg_value(cfg, base + "enable_mtls") is True
    assert _cfg_value(router_config([ep], tls=_server(pki, mutual=False)), base + "enable_mtls") in (None, False)
    client = client_config([ep], tls=_client(pki))
    assert _cfg_value(client, base + "connect_certificate") == str((pki / "client.pem").resolve())
    assert _cfg_value(client, base + "enable_mtls") is True
    assert _cfg_value(client_config([ep], tls=_client(pki, cert=False)), base + "enable_mtls") in (None, False)


def test_tls_flags_that_cannot_work_are_refused_with_one_line(pki: Path, tmp_path: Path) -> None:
    tls_ep, tcp_ep = f"tls/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    (tmp_path / "text.pem").write_text("not a certificate\n")
    cases = [
        (lambda: router_config([tls_ep]), "needs this host's certificate and key: pass --tls-cert and --tls-key"),
        (lambda: router_config([tcp_ep], tls=_server(pki)), "are for tls/ endpoints, and none is given"),
        (lambda: client_config([tcp_ep], tls=_client(pki)), "are for tls/ endpoints, and none is given"),
        (lambda: router_config([tls_ep], tls=Tls(cert=str(pki / "server.pem"))), "--tls-cert and --tls-key go together"),
        (lambda: client_config([tls_ep], tls=Tls(key=str(pki / "client.key"))), "--tls-cert and --tls-key go together"),
        (lambda: router_config([tls_ep], tls=Tls(cert=str(tmp_path / "nope.pem"), key=str(pki / "server.key"))),
         f"--tls-cert {tmp_path / 'nope.pem'}: no such file"),
        (lambda: router_config([tls_ep], tls=Tls(cert=str(pki / "server.key"), key=str(pki / "server.key"))),
         "holds no PEM certificate"),
        (lambda: router_config([tls_ep], tls=Tls(cert=str(pki / "server.pem"), key=str(pki / "server.pem"))),
         "--tls-key"),
        (lambda: client_config([tls_ep], tls=Tls(ca=str(tmp_path / "text.pem"))), "holds no PEM certificate"),
        (lambda: client_config([tls_ep], tls=Tls(ca=str(tmp_path))), "is a folder"),
        (lambda: client_config([tls_ep], tls=Tls(cert=str(pki / "client.pem"), key=str(pki / "server.key"))),
         "do not go together (the key is not the certificate's); pass the certificate's own private key"),
        (lambda: router_config([tls_ep], tls=Tls(cert=str(pki / "server.pem"), key=str(pki / "client.key"))),
         "do not go together"),
    ]
    for make, needle in cases:
        with pytest.raises(InputError) as e:
            make()
        assert needle in str(e.value) and "\n" not in str(e.value), (needle, str(e.value))


def test_the_commands_refuse_bad_tls_flags_with_exit_2_and_start_nothing(pki: Path, tmp_path: Path) -> None:
    tls_ep = f"tls/127.0.0.1:{free_port()}"
    bad = [
        ["router", "--listen", tls_ep],
        ["router", "--listen", f"tcp/127.0.0.1:{free_port()}", "--tls-cert", str(pki / "server.pem"),
         "--tls-key", str(pki / "server.key")],
        ["world", "--robots", "2", "--listen", tls_ep, "--tls-cert", str(pki / "server.pem")],
        ["world", "--robots", "2", "--connect", tls_ep, "--tls-ca", str(tmp_path / "missing.pem")],
        ["robot", "--id", "1", "--connect", tls_ep, "--tls-ca", str(pki / "client.key")],
        ["status", "--run", "x", "--connect", f"tcp/127.0.0.1:{free_port()}", "--tls-ca", str(pki / "ca.pem")],
    ]
    with Procs(tmp_path) as procs:
        for k, args in enumerate(bad):
            procs.start(f"bad{k}", *args)
        for k, args in enumerate(bad):
            code = procs.wait(f"bad{k}", 60)
            err = procs.log(f"bad{k}").strip()
            assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, (args, code, err)
            assert "--tls" in err, (args, err)


def test_a_robot_without_tls_flags_names_the_handshake_at_once(pki: Path, tmp_path: Path) -> None:
    """A robot dialling a tls/ router with no --tls-* flags (its certificate is then checked
    against this host's trusted roots, which lack the test CA) once skipped the handshake
    check: it waited its whole --join-timeout and then blamed the login. It must say what
    `swarm world` and `swarm status` say, at once."""
    port = free_port()
    with Router([f"tls/127.0.0.1:{port}"], tls=_server(pki, mutual=False)), Procs(tmp_path) as procs:
        procs.start("robot", "robot", "--id", "1", "--run", "x", "--connect", f"tls/127.0.0.1:{port}",
                    "--join-timeout", "60")
        code = procs.wait("robot", 30)  # well before the join timeout
        err = procs.log("robot").strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, (code, err)
    assert "TLS handshake with" in err and "no --tls-ca given" in err, err


@pytest.mark.parametrize("mutual", [False, True])
def test_a_tls_router_dialled_as_tcp_is_named_not_blamed_on_the_login(pki: Path, tmp_path: Path,
                                                                       mutual: bool) -> None:
    """An operator who wrote tcp/ for a tls/ router was told "no zenoh router there, or it
    refused the login" (exit 1 from `swarm status`), and a robot that the router most likely
    refused its login: the port is a TLS router's, and the fix is to dial tls/."""
    from swarm.transport import tls_instead_of_tcp

    port, tcp_port = free_port(), free_port()
    tcp_ep = f"tcp/127.0.0.1:{port}"
    with Router([f"tls/127.0.0.1:{port}"], tls=_server(pki, mutual=mutual)), \
            Router([f"tcp/127.0.0.1:{tcp_port}"]), Procs(tmp_path) as procs:
        assert tls_instead_of_tcp(f"tcp/127.0.0.1:{tcp_port}") is None  # a zenoh tcp/ router
        assert tls_instead_of_tcp(f"tcp/127.0.0.1:{free_port()}") is None  # nothing listens
        assert tls_instead_of_tcp(f"tls/127.0.0.1:{port}") is None  # not tcp/: not this question
        procs.start("status", "status", "--run", "x", "--connect", tcp_ep, "--timeout", "3")
        procs.start("robot", "robot", "--id", "1", "--run", "x", "--connect", tcp_ep, "--join-timeout", "3")
        for name in ("status", "robot"):
            code = procs.wait(name, 60)
            err = procs.log(name).strip()
            assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, (name, code, err)
            assert f"{tcp_ep} serves TLS" in err and f"dial tls/127.0.0.1:{port}" in err, (name, err)


# --- links -------------------------------------------------------------------------------------


def _exchange(router: Router, client_tls: Tls, ep: str) -> list[bytes]:
    got: list[bytes] = []
    sub = router.session.declare_subscriber("t/**", lambda s: got.append(bytes(s.payload)))
    try:
        with open_session(client_config([ep.replace("127.0.0.1", "localhost")], tls=client_tls)) as c:
            deadline = time.monotonic() + 5
            while not got and time.monotonic() < deadline:
                c.put("t/x", b"hello")
                time.sleep(0.05)
    finally:
        sub.undeclare()
    return got


@pytest.mark.parametrize("mutual", [False, True])
def test_a_client_talks_to_a_tls_router_only_with_the_right_files(pki: Path, mutual: bool) -> None:
    ep = f"tls/127.0.0.1:{free_port()}"
    with Router([ep], tls=_server(pki, mutual=mutual)) as router:
        assert _exchange(router, _client(pki, cert=mutual), ep)[:1] == [b"hello"]
        refused = [_client(pki, ca=pki / "other" / "ca.pem")]  # trusts another CA
        if mutual:
            refused.append(_client(pki, cert=False))  # shows no certificate
        for tls in refused:
            with pytest.raises(InputError, match="TLS handshake"):
                _exchange(router, tls, ep)


def test_a_failed_handshake_is_named_before_zenoh_tries(pki: Path) -> None:
    """``probe_tls``: what each client does first, so a refusal says why (zenoh says only that
    it could not connect, and a robot would retry until its join timeout)."""
    from swarm.transport import TLS_UNREACHABLE, probe_tls

    port, tcp_port = free_port(), free_port()
    ep = f"tls/localhost:{port}"
    other = pki / "other"
    with Router([f"tls/127.0.0.1:{port}"], tls=_server(pki)), Router([f"tcp/127.0.0.1:{tcp_port}"]):
        assert probe_tls(ep, _client(pki)) is None
        assert probe_tls(f"tcp/127.0.0.1:{tcp_port}", None) is None  # not tls/: nothing to try
        assert probe_tls(f"tls/localhost:{free_port()}", _client(pki)) == TLS_UNREACHABLE  # no router yet
        cases = [
            (ep, _client(pki, ca=other / "ca.pem"), "the router's certificate is not signed by --tls-ca"),
            (ep, _client(pki, cert=False), "the router wants mutual TLS and this client shows no certificate"),
            (ep, Tls(ca=str(pki / "ca.pem"), cert=str(other / "client.pem"), key=str(other / "client.key")),
             "the router does not trust this client's certificate"),
            (f"tls/localhost:{tcp_port}", _client(pki), "is it a tls/ endpoint?"),
        ]
        for endpoint, tls, needle in cases:
            with pytest.raises(InputError, match=re.escape(needle)):
                probe_tls(endpoint, tls, timeout_s=2.0)
    named = free_port()
    elsewhere = Tls(cert=str(pki / "elsewhere.pem"), key=str(pki / "elsewhere.key"))
    with (Router([f"tls/127.0.0.1:{named}"], tls=elsewhere),
          pytest.raises(InputError, match="the router's certificate does not name 'localhost', the host dialled")):
        probe_tls(f"tls/localhost:{named}", _client(pki, cert=False))


def test_an_expired_a_future_or_a_v1_certificate_is_named_before_anything_starts(pki: Path, tmp_path: Path) -> None:
    """A router listened with an expired certificate, and its clients were told their CA was
    wrong; a client's own expired certificate came back as the router's alert name only."""
    import time

    from swarm.transport import _check_cert, router_config

    cert = str(pki / "server.pem")  # valid for 2 days from the test session's start
    _check_cert(cert)
    with pytest.raises(InputError, match=r"--tls-cert .*server.pem expired on .*: make a new one"):
        _check_cert(cert, now=time.time() + 30 * 86400)
    with pytest.raises(InputError, match=r"is not valid before .*check this host's clock"):
        _check_cert(cert, now=time.time() - 30 * 86400)
    _check_cert(cert, now=time.time() - 120)  # a clock a little behind the CA's takes a fresh one
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "v1.key", "-out", "v1.csr", "-subj", "/CN=localhost",
             cwd=pki)
    _openssl("x509", "-req", "-in", "v1.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out", "v1.pem",
             "-days", "2", cwd=pki)  # no extensions: an X.509 v1 certificate
    with pytest.raises(InputError, match=r"is an X\.509 v1 certificate; TLS here takes v3 only"):
        router_config([f"tls/127.0.0.1:{free_port()}"], tls=Tls(cert=str(pki / "v1.pem"), key=str(pki / "v1.key")))


def test_a_secured_run_over_mutual_tls_through_a_separate_router(tmp_path: Path) -> None:
    """The README's multi-host layout with everything on: ``python -m deploy.security --tls``
    writes the logins, the ACL and the certificates; ``swarm router`` checks all three; the
    world and two robots join it as clients, each with its own login and certificate, and
    ``swarm status`` asks over the same link. A robot without a certificate is refused."""
    port = free_port()
    ep, dial = f"tls/127.0.0.1:{port}", f"tls/localhost:{port}"
    sec = tmp_path / "sec"
    made = subprocess.run([*_swarm("deploy.security"), "--run", "tls1", "--robots", "2", "--out", str(sec),
                           "--tls", "localhost,127.0.0.1"], capture_output=True, text=True, timeout=120)
    assert made.returncode == 0, made.stderr
    t = sec / "tls"
    assert (t.stat().st_mode & 0o777) == 0o700 and (t / "ca.key").stat().st_mode & 0o077 == 0

    def mine(who: str) -> list[str]:
        return ["--tls-ca", str(t / "ca.pem"), "--tls-cert", str(t / f"{who}.pem"), "--tls-key", str(t / f"{who}.key")]

    with Procs(tmp_path) as procs:
        procs.start("router", "router", "--listen", ep, "--auth-dictionary", str(sec / "router.dict"),
                    "--acl", str(sec / "acl.json"), "--tls-cert", str(t / "router.pem"),
                    "--tls-key", str(t / "router.key"), "--tls-ca", str(t / "ca.pem"))
        deadline = time.monotonic() + 30
        while "listening on" not in procs.log("router") and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "listening on" in procs.log("router"), procs.log("router")
        procs.start("world", "world", "--run", "tls1", "--robots", "2", "--map", "random", "--size", "40",
                    "--max-ticks", "300", "--decider", "greedy-conn", "--connect", dial, *mine("world"),
                    "--credentials", str(sec / "world.json"), "--json", str(tmp_path / "m.json"),
                    "--ready-timeout", "60")
        nocert = procs.start("nocert", "robot", "--id", "1", "--run", "tls1", "--connect", dial,
                             "--tls-ca", str(t / "ca.pem"), "--credentials", str(sec / "robot-1.json"),
                             "--join-timeout", "2")
        assert nocert.wait(timeout=30) == 2
        assert "TLS handshake" in procs.log("nocert")

        def robot(k: int) -> None:
            procs.start(f"robot-{k}", "robot", "--id", str(k), "--run", "tls1", "--connect", dial,
                        *mine(f"robot-{k}"), "--credentials", str(sec / f"robot-{k}.json"), "--log-level", "INFO")

        # the status while robot 1 is not started yet: the world waits for its team, so the run is
        # there to answer however fast or slow this host is. Asked beside both robots' start, it
        # came after the lockstep episode (0.9 s) had ended on a loaded host ("no robot of run
        # tls1 answered")
        robot(0)
        procs.wait_for_log("robot-0", "robot 0 ready at", 60)
        status = subprocess.run([*_swarm(), "status", "--run", "tls1", "--connect", dial, *mine("operator"),
                                 "--credentials", str(sec / "operator.json"), "--json", "--timeout", "10"],
                                capture_output=True, text=True, timeout=60)
        robot(1)
        assert procs.wait("world", 90) == 0, procs.log("world")[-2000:]
        for k in range(2):
            assert procs.wait(f"robot-{k}", 15) == 0, procs.log(f"robot-{k}")[-2000:]
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["partial"] is False and m["metrics"]["done_reason"] == "explored"
    assert m["counters"]["dropped_malformed"] == 0 and m["counters"]["digest_mismatch"] == 0
    for k in range(2):  # no robot was refused anything it needed
        assert "refused" not in procs.log(f"robot-{k}")
    # the status reached the world (the team size) and robot 0 over TLS; robot 1 was not started yet
    assert status.returncode == 0, status.stderr
    said = json.loads(status.stdout)
    assert said["team"] == 2 and [r["robot"] for r in said["robots"]] == [0] and said["missing"] == [1], said


def test_deploy_security_tls_refuses_a_bad_host_and_keeps_what_exists(tmp_path: Path) -> None:
    bad = subprocess.run([*_swarm("deploy.security"), "--run", "r", "--robots", "2", "--out", str(tmp_path / "a"),
                          "--tls", "not a host"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "is not a host name or an IP address" in bad.stderr
    assert not (tmp_path / "a").exists()  # nothing written
    empty = subprocess.run([*_swarm("deploy.security"), "--run", "r", "--robots", "2", "--out", str(tmp_path / "a"),
                            "--tls", ""], capture_output=True, text=True, timeout=60)
    assert empty.returncode == 2 and empty.stderr.startswith("python -m deploy.security: error: --tls needs the hosts")
    assert not (tmp_path / "a").exists()  # nothing written: the right command can use the folder next
    from deploy.security import make_tls

    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "router.key").write_text("mine")
    with pytest.raises(InputError, match="already exists"):
        make_tls(tmp_path / "b", ["localhost"], ["world"])
    assert (tmp_path / "b" / "router.key").read_text() == "mine"
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == ["router.key"]


def _swarm(module: str = "swarm") -> list[str]:
    import sys

    return [sys.executable, "-m", module]


def test_the_world_as_a_tls_router(pki: Path, tmp_path: Path) -> None:
    """``swarm world --listen tls/...`` runs the router itself over TLS (mutual here)."""
    port = free_port()
    mine = ["--tls-ca", str(pki / "ca.pem"), "--tls-cert", str(pki / "client.pem"), "--tls-key", str(pki / "client.key")]
    with Procs(tmp_path) as procs:
        procs.start("world", "world", "--run", "tls2", "--robots", "2", "--map", "random", "--size", "30",
                    "--max-ticks", "200", "--decider", "nearest", "--listen", f"tls/127.0.0.1:{port}",
                    "--tls-cert", str(pki / "server.pem"), "--tls-key", str(pki / "server.key"),
                    "--tls-ca", str(pki / "ca.pem"), "--json", str(tmp_path / "m.json"), "--ready-timeout", "60")
        for k in range(2):
            procs.start(f"robot-{k}", "robot", "--id", str(k), "--run", "tls2", "--connect",
                        f"tls/localhost:{port}", *mine)
        assert procs.wait("world", 90) == 0, procs.log("world")[-2000:]
        for k in range(2):
            assert procs.wait(f"robot-{k}", 15) == 0, procs.log(f"robot-{k}")[-2000:]
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["partial"] is False and m["metrics"]["ticks"] > 0 and m["counters"]["dropped_malformed"] == 0
