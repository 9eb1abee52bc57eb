"""Bad input found by an audit of every command: output paths that cannot be written are
refused before any work (and an existing output is never lost), numbers without an upper
bound, non-ASCII digits, and files that would leave a node nobody can use. Each is one line
on stderr and exit code 2."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

import policy.imitation  # noqa: F401  (binds worldsim.runner.run_episode when first imported: not under a test's patch)
from swarm.cli import main as cli_main
from swarm.transport import loopback_endpoint
from worldsim.config import EpisodeConfig, GoalConfig, SensorConfig
from worldsim.errors import InputError, check_writable, written

pytestmark = pytest.mark.timeout(120)

SMALL = ["--robots", "2", "--map", "random", "--size", "24", "--decider", "greedy-conn"]


def _one_line_error(capsys, code: int, *needles: str) -> str:
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, (n, err)
    return err


# --- check_writable -----------------------------------------------------------------


def test_check_writable_refuses_what_cannot_be_written_and_leaves_nothing(tmp_path: Path) -> None:
    f = tmp_path / "f.txt"
    f.write_text("keep me")
    cases = {
        str(tmp_path): "is a folder",
        str(f / "under.json"): "is not a folder",
        "/proc/swarm-test/x.json": "cannot write",
        "": "empty path",
    }
    for path, why in cases.items():
        with pytest.raises(InputError, match=why):
            check_writable(path, "--json")
    with pytest.raises(InputError, match="is a file"):
        check_writable(f, "--out", folder=True)
    assert check_writable(f, "--json") == f and f.read_text() == "keep me"  # probed, not truncated
    deep = tmp_path / "a" / "b" / "c.json"
    assert check_writable(deep, "--json") == deep
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]  # no probe and no folder left behind


def test_a_pipe_is_not_opened_by_the_probe(tmp_path: Path) -> None:
    import os
    import threading

    fifo = tmp_path / "ff"
    os.mkfifo(fifo)
    got = []

    def read() -> None:
        with open(fifo, "rb") as fh:
            got.append(fh.read())

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    assert check_writable(fifo, "--json") == fifo  # a probe that opened it would end the reader's stream
    reader.join(0.3)
    assert reader.is_alive() and not got
    with open(fifo, "wb") as fh:  # the real write reaches the reader
        fh.write(b"{}")
    reader.join(5)
    assert got == [b"{}"]


def test_beside_also_probes_the_folder_of_an_existing_output(tmp_path: Path, monkeypatch) -> None:
    """An output renamed into place needs its folder to take a new file even when the output
    exists and is writable (a folder that refuses new files, simulated: the tests run as root)."""
    import tempfile

    f = tmp_path / "m.onnx"
    f.write_bytes(b"old")
    real = tempfile.mkdtemp

    def refuse(*a, dir=None, **k):
        if Path(dir) == tmp_path:
            raise PermissionError(13, "Permission denied")
        return real(*a, dir=dir, **k)

    monkeypatch.setattr(tempfile, "mkdtemp", refuse)
    assert check_writable(f, "-o") == f  # written in place: the file is enough
    with pytest.raises(InputError, match=r"cannot write -o .*Permission denied"):
        check_writable(f, "-o", beside=True)
    assert f.read_bytes() == b"old"


def test_written_turns_a_failed_write_into_one_line() -> None:
    match = r"cannot write --json '/dev/full': no space left on the device \(No space left on device\); free some space"
    with pytest.raises(InputError, match=match), written("/dev/full", "--json"), open("/dev/full", "w") as fh:
        fh.write("x" * 100_000)


def test_check_writable_follows_a_dangling_link_and_refuses_a_name_too_long_on_the_way(tmp_path: Path) -> None:
    """A link to nothing in no folder, a loop of links, a folder on the way that is a link to
    nothing, and a folder to be made whose name the file system refuses all passed the probe (it made a scratch entry beside the link, or in
    the nearest folder that exists): ``swarm sim --json`` failed after the episode, ``swarm
    world --tape`` with a traceback, ``swarm launch --save`` lost the merged recording."""
    (tmp_path / "real").mkdir()
    dangling = tmp_path / "nowhere.json"
    dangling.symlink_to(tmp_path / "gone" / "x.json")
    into = tmp_path / "into.json"  # to nothing yet, in a folder that exists: made there, and fine
    into.symlink_to(tmp_path / "real" / "x.json")
    (tmp_path / "loop1").symlink_to(tmp_path / "loop2")
    (tmp_path / "loop2").symlink_to(tmp_path / "loop1")
    long = tmp_path / "new" / ("y" * 300) / "m.json"
    (tmp_path / "gone-dir").symlink_to(tmp_path / "gone")
    cases = [(dangling, {}, "is a symbolic link to .*gone/x.json', which does not exist \\(nor its folder\\)"),
             (into, {"folder": True}, "is a symbolic link to .*real/x.json', which does not exist; fix the link"),
             (tmp_path / "loop1", {}, "Too many levels of symbolic links"),
             (long, {}, "is refused by the file system: File name too long; pass a shorter path"),
             (long.parent, {"folder": True}, "File name too long"),
             (tmp_path / "gone-dir" / "m.json", {}, "gone-dir' is a symbolic link to .*gone', which does not exist")]
    for path, kw, why in cases:
        with pytest.raises(InputError, match=why):
            check_writable(path, "--json", **kw)
    assert check_writable(into, "--json") == into
    assert check_writable(tmp_path / "new" / ("y" * 200) / "m.json", "--json")  # long, not too long
    assert sorted(p.name for p in tmp_path.iterdir()) == ["gone-dir", "into.json", "loop1", "loop2", "nowhere.json", "real"]
    assert list((tmp_path / "real").iterdir()) == []  # the probe left nothing where the link points


def test_a_node_refuses_a_tape_through_a_dangling_link_in_one_line(tmp_path, capsys, monkeypatch) -> None:
    """``swarm world --tape t.tape``, t.tape a link into a folder that is gone: a traceback
    (FileNotFoundError) as the node opened its tape."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "t.tape").symlink_to(tmp_path / "gone" / "t.tape")
    _one_line_error(capsys, cli_main(["world", "--robots", "2", "--run", "r", "--listen", loopback_endpoint(),
                                      "--tape", "t.tape"]), "--tape 't.tape' is a symbolic link")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.tape"]


# --- commands: outputs checked before the work ---------------------------------------


@pytest.mark.parametrize(
    ("flag", "value", "needle"),
    [
        ("--json", "/proc/swarm-test.json", "cannot write --json"),
        ("--json", "{tmp}", "is a folder"),
        ("--trajectory", "/proc/swarm-test", "cannot write --trajectory '/proc/swarm-test.npz'"),
        ("--json", "", "--json: empty path"),
        ("--trajectory", "", "--trajectory: empty path"),
        ("--trajectory", "{tmp}", "is a folder"),
    ],
)
def test_sim_refuses_an_output_it_cannot_write_before_it_runs(tmp_path, capsys, monkeypatch, flag, value, needle):
    import worldsim.runner

    ran = []
    monkeypatch.setattr(worldsim.runner, "run_episode", lambda *a, **k: ran.append(1))
    code = cli_main(["sim", *SMALL, flag, value.format(tmp=tmp_path)])
    _one_line_error(capsys, code, needle)
    assert not ran  # refused before the episode


def test_eval_refuses_a_json_it_cannot_write_before_the_episodes(tmp_path, capsys, monkeypatch) -> None:
    import worldsim.runner

    monkeypatch.setattr(worldsim.runner, "run_episode", lambda *a, **k: pytest.fail("an episode ran"))
    for bad, needle in ((str(tmp_path), "is a folder"), ("/proc/swarm-test.json", "cannot write --json")):
        _one_line_error(capsys, cli_main(["eval", "--policy", "greedy-conn", "--episodes", "2", "--json", bad]), needle)


def test_a_full_disk_at_the_end_is_one_line_too(capsys) -> None:
    code = cli_main(["sim", *SMALL, "--json", "/dev/full"])
    _one_line_error(capsys, code, "No space left on device")


@pytest.mark.parametrize(
    "argv",
    [
        ["robot", "--id", "1", "--run", "r", "--connect", loopback_endpoint(), "--save", "/proc/x.rrd"],
        ["robot", "--id", "1", "--run", "r", "--connect", loopback_endpoint(), "--save", "out"],
        ["robot", "--id", "1", "--run", "r", "--connect", loopback_endpoint(), "--tape", "/proc/x"],
        ["world", "--robots", "2", "--run", "r", "--tape", "/proc/x"],
        ["world", "--robots", "2", "--run", "r", "--json", "/proc/x.json"],
        ["launch", "--robots", "2", "--save", "/proc/x.rrd"],
        ["launch", "--robots", "2", "--no-record", "--save", "x.rrd"],
    ],
)
def test_nodes_refuse_recording_and_result_paths_before_they_start(tmp_path, capsys, monkeypatch, argv) -> None:
    import subprocess

    def no_popen(*a, **k):  # a refusal that broke would start a real run this test does not own
        raise AssertionError("a process was started")

    monkeypatch.setattr(subprocess, "Popen", no_popen)
    monkeypatch.chdir(tmp_path)
    _one_line_error(capsys, cli_main(argv))
    assert list(tmp_path.iterdir()) == []  # nothing made: no run folder, no part


@pytest.mark.parametrize(
    "argv",
    [
        ["launch", "--robots", "2", "--save", "notes.rrd"],
        ["world", "--robots", "2", "--run", "r", "--save", "notes.rrd"],
        ["robot", "--id", "1", "--run", "r", "--connect", loopback_endpoint(), "--save", "notes.rrd"],
        ["world", "--robots", "2", "--run", "r", "--tape", "notes.rrd"],
        ["robot", "--id", "1", "--run", "r", "--connect", loopback_endpoint(), "--tape", "notes.rrd"],
    ],
)
def test_a_recording_never_replaces_a_file_of_another_kind(tmp_path, capsys, monkeypatch, argv) -> None:
    """``swarm launch --save notes.rrd`` said the file "exists" and replaced a text file with the
    run's recording (``--tape`` truncated it as the node started); a recording or a tape replaces
    only one of its own kind."""
    import subprocess

    def no_popen(*a, **k):
        raise AssertionError("a process was started")

    monkeypatch.setattr(subprocess, "Popen", no_popen)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "notes.rrd").write_text("my notes\n")
    _one_line_error(capsys, cli_main(argv), "'notes.rrd' exists and is not a")
    assert (tmp_path / "notes.rrd").read_text() == "my notes\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.rrd"]


def test_a_recording_replaces_an_earlier_recording_or_tape(tmp_path) -> None:
    import argparse

    from deploy.tape import MAGIC
    from swarm.runargs import check_recording_paths

    (tmp_path / "old.rrd").write_bytes(b"RRF2\0\0an earlier run's recording")
    (tmp_path / "old.tape").write_bytes(MAGIC + b"an earlier tape")
    (tmp_path / "empty.rrd").write_bytes(b"")
    for save, tape in (("old.rrd", "old.tape"), ("empty.rrd", None), ("new.rrd", "new.tape")):
        check_recording_paths(argparse.Namespace(save=str(tmp_path / save), tape=tape and str(tmp_path / tape)))


def test_bench_paper_checks_its_outputs_and_an_explicit_manifest_first(tmp_path, capsys) -> None:
    _one_line_error(capsys, cli_main(["bench", "paper", "--quick", "--out", "/proc/x"]), "--out")
    _one_line_error(capsys, cli_main(["bench", "paper", "--quick", "--benchmarks", str(tmp_path)]), "is a folder")
    _one_line_error(capsys, cli_main(["bench", "paper", "--quick", "--manifest", str(tmp_path / "no.toml")]),
                    "not found")
    manifest = tmp_path / "m.toml"
    manifest.write_text("[methods.proposed]\nlabel = 'mine'\n")
    _one_line_error(capsys, cli_main(["bench", "paper", "--quick", "--manifest", str(manifest), "--benchmarks",
                                      str(manifest)]), "is not a Markdown file")  # the section went into the input
    assert manifest.read_text() == "[methods.proposed]\nlabel = 'mine'\n"


def test_a_bench_scripts_benchmarks_file_is_never_one_of_its_inputs(tmp_path) -> None:
    """``mcts_budget.py mine=log.csv:state.json --benchmarks log.csv`` appended its section to
    the training log it had just read."""
    import subprocess
    import sys

    log, state = tmp_path / "train_log.csv", tmp_path / "state.json"
    log.write_text("iteration,eval_return\n0,1.0\n")
    state.write_text("{}")
    script = Path(__file__).resolve().parents[1] / "bench" / "mcts_budget.py"
    r = subprocess.run([sys.executable, str(script), f"mine={log}:{state}", "--benchmarks", str(log), "--out",
                        str(tmp_path / "r")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "is not a Markdown file" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert log.read_text() == "iteration,eval_return\n0,1.0\n" and not (tmp_path / "r.md").exists()
    state.write_text('{"config": {}}')
    r = subprocess.run([sys.executable, str(script), f"mine={log}:{state}", "--benchmarks", str(tmp_path / "r.md"),
                        "--out", str(tmp_path / "r")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "is also --out" in r.stderr, r.stderr  # the report itself, twice over
    state.write_text("{}")
    r = subprocess.run([sys.executable, str(script), f"mine={log}:{state}", "--benchmarks", str(tmp_path / "b.md"),
                        "--out", str(tmp_path / "r")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "is not a training run's state.json" in r.stderr, r.stderr  # was a KeyError
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "b.md").exists()


# --- export never loses the file it would replace ------------------------------------


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    import torch

    from policy.checkpoint import default_feature_spec, save_checkpoint
    from policy.network import FollowerNet, NetConfig

    cfg = NetConfig(hidden=8, heads=2, tf_layers=1)
    torch.manual_seed(0)
    return save_checkpoint(tmp_path_factory.mktemp("ck") / "tiny.pt", FollowerNet(cfg).eval(), cfg,
                           default_feature_spec(), {})


@pytest.mark.parametrize(
    ("extra", "code", "needle"),
    [
        (["--seed", "-1"], 2, "--seed must be in 0.."),
        (["--tolerance", "-1"], 2, "--tolerance"),
        (["--tolerance", "nan"], 2, "--tolerance"),
        (["--parity-fails"], 1, "was not written"),  # the export runs; its parity check fails
    ],
)
def test_export_keeps_the_existing_output_when_it_fails(ckpt, tmp_path, capsys, monkeypatch, extra, code,
                                                         needle) -> None:
    if extra == ["--parity-fails"]:
        import policy.onnx_export

        monkeypatch.setattr(policy.onnx_export, "parity", lambda *a, **k: 1.0)
        extra = ["--force"]
    out = tmp_path / "p.onnx"
    out.write_bytes(b"the old model")
    got = cli_main(["export", str(ckpt), "-o", str(out), *extra])
    err = capsys.readouterr().err
    assert got == code and needle in err, err
    assert out.read_bytes() == b"the old model"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.onnx"]  # no half-made export left beside it


def test_export_replaces_an_existing_output_only_with_force(ckpt, tmp_path, capsys) -> None:
    """Without -o the output is <ckpt>.onnx: beside policy/checkpoints/default.pt that is the
    shipped default policy, which it replaced without a word."""
    import shutil

    mine = tmp_path / "default.pt"
    shutil.copy(ckpt, mine)
    out = tmp_path / "default.onnx"
    out.write_bytes(b"the shipped model")
    _one_line_error(capsys, cli_main(["export", str(mine)]), "exists; pass --force to replace it, or another -o")
    assert out.read_bytes() == b"the shipped model"
    assert cli_main(["export", str(mine), "--force"]) == 0
    assert out.read_bytes() != b"the shipped model" and out.stat().st_size > 1000
    folder = tmp_path / "x.onnx"
    folder.mkdir()
    for extra in ([], ["--force"]):  # a folder is named as one, with or without --force
        _one_line_error(capsys, cli_main(["export", str(mine), "-o", str(folder), *extra]), "is a folder")
    # a folder not named .onnx too (it was "must end in .onnx"), with the file to pass instead
    _one_line_error(capsys, cli_main(["export", str(mine), "-o", str(tmp_path)]),
                    f"output '{tmp_path}' is a folder; pass a file in it, e.g. -o {tmp_path / (mine.stem + '.onnx')}")


def test_maps_preview_into_a_file_is_named_so(tmp_path, capsys) -> None:
    (tmp_path / "keep.json").write_text("{}")
    _one_line_error(capsys, cli_main(["maps", "--preview", str(tmp_path / "keep.json")]), "is a file, not a folder")
    assert (tmp_path / "keep.json").read_text() == "{}"


def test_export_refuses_an_onnx_input_and_an_unwritable_output(ckpt, tmp_path, capsys) -> None:
    onnx = tmp_path / "m.onnx"
    onnx.write_bytes(b"x")
    _one_line_error(capsys, cli_main(["export", str(onnx)]), "takes a torch checkpoint")
    _one_line_error(capsys, cli_main(["export", str(ckpt), "-o", "/proc/x.onnx"]), "cannot write -o")
    bare = tmp_path / "ckpt"  # a checkpoint without its suffix: refused before anything is written
    bare.write_bytes(ckpt.read_bytes())
    _one_line_error(capsys, cli_main(["export", str(bare)]),
                    f"checkpoint '{bare}' has no suffix; swarm export takes a torch checkpoint named .pt or .pth")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt", "m.onnx"]


# --- numbers with upper bounds ------------------------------------------------------


@pytest.mark.parametrize(
    "cfg",
    [
        EpisodeConfig(sensor=SensorConfig(range=float("inf"))),
        EpisodeConfig(sensor=SensorConfig(range=1e5)),
        EpisodeConfig(max_ticks=2**63 - 1),
        EpisodeConfig(idle_wait=2**63 - 1),
        EpisodeConfig(held_replan=10**7),
        EpisodeConfig(held_replan_every=0),
        EpisodeConfig(held_replan_every=10**7),
        EpisodeConfig(leader_split_wait="forever"),
        EpisodeConfig(goals=GoalConfig(regular_spacing=1e308)),
        EpisodeConfig(goals=GoalConfig(regular_spacing=float("nan"))),
        dataclasses.replace(EpisodeConfig(), comm=dataclasses.replace(EpisodeConfig().comm, rho=float("inf"))),
    ],
)
def test_episode_settings_without_a_sane_bound_are_refused(cfg) -> None:
    with pytest.raises(InputError):
        cfg.validate()


def test_the_bounds_leave_real_settings_alone() -> None:
    EpisodeConfig(max_ticks=1_000_000, sensor=SensorConfig(range=500.0), idle_wait=3).validate()


def test_a_checkpoint_that_asks_for_a_huge_network_is_refused() -> None:
    from policy.network import NetConfig

    for bad in (NetConfig(hidden=10**9), NetConfig(gin_layers=10**4), NetConfig(hidden=1024, gin_layers=8, heads=4)):
        with pytest.raises(InputError, match="net config"):
            bad.validate()
    NetConfig(hidden=1024, gin_layers=4, heads=4).validate()  # 4096 wide: still allowed


def test_training_numbers_are_bounded(capsys) -> None:
    for argv, needle in ((["--lr", "inf"], "--lr"), (["--lr", "1e300"], "--lr"), (["--tolerance", "nan"], "--tolerance"),
                         (["--hidden", "100000"], "hidden"), (["--size", "100000"], "--size"),
                         (["--eval-robots", "100"], "--eval-robots"),
                         # named heads=4, which no flag sets
                         (["--hidden", "6"], "--hidden) must be a multiple of 4 with the Transformer"),
                         (["--hidden", "10"], "pass e.g. --hidden 8, or --no-transformer")):
        _one_line_error(capsys, cli_main(["train", "imitate", "--out", "/nonexistent-never-made", *argv]), needle)
    for argv in (["--size", "5000"], ["--eval-robots", "65"]):
        _one_line_error(capsys, cli_main(["train", "mcts", "--init", "policy/checkpoints/imitation.pt",
                                          "--out", "/nonexistent-never-made", *argv]), argv[0])
    from swarm.commands.train import _robots

    assert _robots("3,4,") == (3, 4)  # a trailing comma is fine
    with pytest.raises(SystemExit) as exc:  # argparse's own error for a malformed list
        cli_main(["train", "imitate", "--robots", "3,,4"])
    _one_line_error(capsys, exc.value.code, "team sizes")
    assert not Path("/nonexistent-never-made").exists()


def test_mcts_workers_are_bounded(capsys) -> None:
    code = cli_main(["train", "mcts", "--init", "policy/checkpoints/imitation.pt", "--workers", "10000",
                     "--out", "/nonexistent-never-made"])
    _one_line_error(capsys, code, "--workers")


# --- digits that are not ASCII ------------------------------------------------------


def test_non_ascii_digits_are_not_robot_ids_or_map_indices(tmp_path, capsys) -> None:
    for spec in ("²=expert", "٣=expert"):
        _one_line_error(capsys, cli_main(["sim", *SMALL, "--policy", spec]), "is no robot id", "K=PATH")
    for rid in ("²", "٣"):
        cfg = tmp_path / "c.toml"
        cfg.write_text(f'[robots."{rid}"]\npolicy = "greedy-conn"\n')
        _one_line_error(capsys, cli_main(["sim", *SMALL, "--config", str(cfg)]), "robot ids are integers")
    _one_line_error(capsys, cli_main(["sim", "--robots", "2", "--map", "train:²"]), "needs an index")


# --- files that would make a node nobody can use -------------------------------------


def test_an_empty_or_malformed_login_dictionary_is_refused(tmp_path) -> None:
    from deploy.security import check_dictionary

    empty, bad, good = tmp_path / "e", tmp_path / "b", tmp_path / "g"
    empty.write_text("\n\n")
    bad.write_text("alice:pw\nbob\n")
    good.write_text("alice:pw\n\nbob:p:w\n")
    spaced = tmp_path / "s"
    spaced.write_text(" alice :pw\n")
    with pytest.raises(InputError, match="spaces around it"):
        check_dictionary(spaced)
    with pytest.raises(InputError, match="is empty"):
        check_dictionary(empty)
    with pytest.raises(InputError, match="line 2"):
        check_dictionary(bad)
    with pytest.raises(InputError, match="no such file"):
        check_dictionary(tmp_path / "none")
    assert check_dictionary(good) == str(good)


def test_a_corrupt_latest_run_record_is_named(tmp_path, capsys) -> None:
    """Bad input (exit 2), not "no live run" (exit 1)."""
    from deploy.runs import resolve_target

    (tmp_path / "latest.json").write_text("garbage")  # tmp_path is the runs root
    with pytest.raises(InputError, match="not a run record"):
        resolve_target(None, None, tmp_path)
    for bad in (json.dumps({"run": "r"}), "[1, 2]", '{"run": 5, "connect": "x"}'):  # JSON, but not a record
        (tmp_path / "latest.json").write_text(bad)
        with pytest.raises(InputError, match="not a run record"):
            resolve_target(None, None, tmp_path)
        _one_line_error(capsys, cli_main(["status", "--runs-dir", str(tmp_path)]), "not a run record")


def test_the_web_viewer_address_is_checked_before_it_starts() -> None:
    import socket

    from swarm.commands.view import check_bind

    for bind, needle in (("999.1.1.1", "not an IP address"), ("", "not an IP address"), ("localhost", "not an IP"),
                         ("8.8.8.8", "cannot listen")):
        with pytest.raises(InputError, match=needle):
            check_bind(bind, 0, 1)
    with pytest.raises(InputError, match="two different ports"):
        check_bind("127.0.0.1", 9999, 9999)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        with pytest.raises(InputError, match="in use"):
            check_bind("127.0.0.1", busy, 0)


# --- a file that exists but cannot be read, a folder where a file goes ----------------


def test_a_file_that_cannot_be_opened_is_said_so_not_called_malformed(ckpt, tmp_path, monkeypatch, capsys) -> None:
    """Permissions (or a failing device) are reported as such by every loader, with the fix,
    rather than as a truncated checkpoint or a bad .npy. (Root reads any file, so the open is
    made to fail here as it would for another user.)"""
    import numpy as np

    import worldsim.errors
    from policy.onnx_export import export_onnx

    npy = tmp_path / "m.npy"
    np.save(npy, np.zeros((20, 20), np.uint8))
    yaml = tmp_path / "m.yaml"
    import cv2

    cv2.imwrite(str(tmp_path / "m.png"), np.full((20, 20), 254, np.uint8))
    yaml.write_text("image: m.png\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 0\noccupied_thresh: 0.65\n"
                    "free_thresh: 0.196\n")
    onnx = export_onnx(ckpt, tmp_path / "tiny.onnx")
    locked = {str(npy), str(tmp_path / "m.png"), str(ckpt), str(onnx)}
    real_open = open

    def deny(path, *a, **k):
        if str(path) in locked:
            raise PermissionError(13, "Permission denied", str(path))
        return real_open(path, *a, **k)

    monkeypatch.setattr(worldsim.errors, "open", deny, raising=False)
    for argv, needle in ((["--map", str(npy)], f"map file '{npy}' cannot be read (Permission denied)"),
                         (["--map", str(yaml)], "image '" + str(tmp_path / "m.png") + "' cannot be read"),
                         (["--decider", str(ckpt)], f"checkpoint '{ckpt}' cannot be read (Permission denied)"),
                         (["--decider", str(onnx)], f"policy '{onnx}' cannot be read (Permission denied)")):
        _one_line_error(capsys, cli_main(["sim", "--robots", "2", "--max-ticks", "5", *argv]), needle)


def test_a_folder_given_for_a_checkpoint_or_policy_is_called_a_folder(tmp_path, capsys) -> None:
    from policy.checkpoint import load_checkpoint
    from policy.inference import load_policy

    with pytest.raises(InputError, match=r"is a folder; pass the \.pt file"):
        load_checkpoint(tmp_path)
    folder = tmp_path / "p.onnx"
    folder.mkdir()
    with pytest.raises(InputError, match=r"is a folder; pass the \.onnx or \.pt file"):
        load_policy(folder)
    _one_line_error(capsys, cli_main(["export", str(tmp_path)]), "is a folder; pass the .pt file")
    _one_line_error(capsys, cli_main(["policy", "set", "--robot", "1", str(folder), "--run", "r", "--connect",
                                      loopback_endpoint()]), "is a folder")
    # eval called it "not found"; sim's --policy called a folder written with a slash "neither a
    # baseline name nor a policy file" where --decider and 2=folder said it was a folder
    _one_line_error(capsys, cli_main(["eval", "--policy", str(folder), "--episodes", "1"]), "is a folder")
    empty = tmp_path / "adir"
    empty.mkdir()
    for argv in (["eval", "--policy", f"{empty}/", "--episodes", "1"], ["sim", "--policy", f"{empty}/"],
                 ["sim", "--decider", f"{empty}/"], ["sim", "--policy", f"2={empty}/"]):
        _one_line_error(capsys, cli_main([*argv, "--robots", "3"]), "is a folder with no .pt or .onnx policy file in it")


def test_an_onnx_file_given_where_a_checkpoint_goes_is_named_so(ckpt, tmp_path) -> None:
    from policy.checkpoint import load_checkpoint
    from policy.onnx_export import export_onnx

    with pytest.raises(InputError, match="is an ONNX export, which holds no trainable weights"):
        load_checkpoint(export_onnx(ckpt, tmp_path / "x.onnx"))


def test_a_robot_id_beyond_what_the_protocol_carries_is_refused_before_joining(capsys) -> None:
    for bad in ("70000", "-1"):
        _one_line_error(capsys, cli_main(["robot", "--id", bad, "--run", "r", "--connect", loopback_endpoint(),
                                          "--join-timeout", "1"]), f"--id must be a robot id in [0, 65535], got {bad}")


def test_a_policy_for_the_leader_is_refused_by_swarm_robot_too(capsys) -> None:
    """swarm launch ([robots.0]) and swarm policy set --robot 0 refused it; swarm robot took it."""
    _one_line_error(capsys, cli_main(["robot", "--id", "0", "--policy", "greedy-conn", "--run", "r", "--connect",
                                      loopback_endpoint(), "--join-timeout", "1"]),
                    "robot 0 is the leader: it explores greedily and runs no policy")


@pytest.mark.parametrize("blank", ["", " "])
def test_a_blank_policy_is_refused_by_swarm_robot_and_swarm_policy_set(capsys, blank) -> None:
    """As a blank --decider is: swarm robot ran the run's decider for '' and the shipped policy
    for ' ', and swarm policy set sent ' ', which the robot took for the shipped policy."""
    with pytest.raises(SystemExit) as got:  # argparse's own error: one line, exit 2
        cli_main(["robot", "--id", "1", "--policy", blank, "--run", "r", "--connect", loopback_endpoint(),
                  "--join-timeout", "1"])
    _one_line_error(capsys, got.value.code, "argument --policy: names no decider")
    from swarm.commands.policy import policy_spec

    with pytest.raises(InputError, match="PATH is empty"):
        policy_spec(blank)


# --- outputs written whole or not at all, and never over an input ----------------------


def test_a_failed_write_leaves_the_old_file_whole_and_no_part_of_the_new(tmp_path: Path) -> None:
    import errno

    from worldsim.errors import write_atomically

    out = tmp_path / "out.json"
    out.write_text('{"old": "precious"}')

    def full_disk(f):
        f.write(b"{" * 4096)
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(InputError, match=r"cannot write --json .*No space left on device"):
        write_atomically(out, "--json", full_disk)
    assert out.read_text() == '{"old": "precious"}'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]  # no temporary file left
    write_atomically(out, "--json", lambda f: f.write(b"{}"))
    assert out.read_text() == "{}" and (out.stat().st_mode & 0o777) != 0o600  # as open() makes it


def test_a_pipe_output_is_written_to_not_replaced(tmp_path: Path) -> None:
    import os
    import stat
    import threading

    from worldsim.errors import write_atomically

    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    got = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()))
    reader.start()
    write_atomically(fifo, "--json", lambda f: f.write(b"through the pipe"))
    reader.join(10)
    assert got == [b"through the pipe"] and stat.S_ISFIFO(fifo.stat().st_mode)


def test_an_output_on_an_input_or_on_another_output_is_refused_before_the_work(tmp_path, capsys, monkeypatch):
    import worldsim.runner

    monkeypatch.setattr(worldsim.runner, "run_episode", lambda *a, **k: pytest.fail("an episode ran"))
    cfg = tmp_path / "run.toml"
    cfg.write_text("[episode]\nn_robots = 3\n")
    _one_line_error(capsys, cli_main(["sim", *SMALL, "--config", str(cfg), "--json", str(cfg)]), "is also --config")
    assert cfg.read_text() == "[episode]\nn_robots = 3\n"
    pol = tmp_path / "p.onnx"
    pol.write_bytes(b"a policy")  # never read: the refusal comes first
    _one_line_error(capsys, cli_main(["eval", "--policy", str(pol), "--episodes", "1", "--json", str(pol)]),
                    "is also --policy")
    _one_line_error(capsys, cli_main(["sim", *SMALL, "--policy", f"1={pol}", "--json", str(pol)]),
                    "is also the policy of robot 1")
    assert pol.read_bytes() == b"a policy"
    monkeypatch.chdir(tmp_path)
    code = cli_main(["world", "--robots", "2", "--run", "r", "--json", "same.rrd", "--save", "same.rrd"])
    _one_line_error(capsys, code, "is also --json")
    assert not (tmp_path / "same.rrd").exists()


def test_a_preview_never_replaces_the_map_it_shows(tmp_path, capsys) -> None:
    import cv2
    import numpy as np

    from worldsim.maps import make_map

    src = tmp_path / "src.png"  # a map image (a preview is none: its start disc is drawn as a wall)
    cv2.imwrite(str(src), np.where(make_map("random", seed=1, size=30).occupied, 0, 255).astype(np.uint8))
    before = src.read_bytes()
    _one_line_error(capsys, cli_main(["maps", "--map", str(src), "--preview", str(tmp_path)]), "would replace the map")
    (tmp_path / "room.yaml").write_text("image: src.png\nresolution: 0.05\noccupied_thresh: 0.65\nfree_thresh: 0.2\n"
                                        "negate: 0\norigin: [0, 0, 0]\n")
    (tmp_path / "room.png").write_bytes(before)
    (tmp_path / "room.yaml").write_text((tmp_path / "room.yaml").read_text().replace("src.png", "room.png"))
    _one_line_error(capsys, cli_main(["maps", "--map", str(tmp_path / "room.yaml"), "--preview", str(tmp_path)]),
                    "would replace the map")
    assert src.read_bytes() == before and (tmp_path / "room.png").read_bytes() == before
    assert np.asarray(make_map(str(src)).occupied).shape == (30, 30)


def test_json_replaces_an_earlier_result_and_no_other_file(tmp_path, capsys, monkeypatch) -> None:
    """``swarm eval --json run/best.pt`` replaced a checkpoint with its JSON, and ``--json
    run/state.json`` a training run's state (it could not be resumed); ``swarm sim --json
    x.onnx`` the same. A results file replaces only an earlier one, an empty file or a device."""
    import worldsim.runner

    monkeypatch.chdir(tmp_path)
    ran = []
    monkeypatch.setattr(worldsim.runner, "run_episode", lambda *a, **k: ran.append(1) or pytest.fail("an episode ran"))
    kept = {
        "best.pt": b"PK\x03\x04 a torch zip",
        "state.json": json.dumps({"config": {"seed": 0}, "round": 3, "history": []}).encode(),
        "notes.json": b"[1, 2, 3]",
        "x.onnx": b"\x08\x07\x12\x07pytorch",
        "broken.json": b"{ not json",
        "report.json": json.dumps({"summary": {"5": {"ratio": 2.5}}, "rows": []}).encode(),  # a benchmark's
    }
    for name, data in kept.items():
        (tmp_path / name).write_bytes(data)
    sim = ["sim", "--robots", "2", "--decider", "greedy-conn", "--map", "random", "--size", "20"]
    for name in kept:
        for argv in ([*sim, "--json", name],
                     ["eval", "--policy", "greedy", "--envs", "random", "--size", "20", "--episodes", "1", "--json", name],
                     ["world", "--robots", "2", "--run", "r", "--listen", loopback_endpoint(), "--json", name]):
            _one_line_error(capsys, cli_main(argv), f"--json '{name}' exists and is not a results file of swarm",
                            "so it is kept")
    assert {n: (tmp_path / n).read_bytes() for n in kept} == kept and not ran
    # an earlier result (either kind), an empty file and /dev/null are written
    from worldsim.metrics import check_json_output

    (tmp_path / "old.json").write_text(json.dumps({"config": {}, "metrics": {"ticks": 3}}))
    (tmp_path / "eval.json").write_text(json.dumps({"decider": "greedy", "episodes": [], "summary": {}}))
    (tmp_path / "empty.json").write_bytes(b"")
    for name in ("old.json", "eval.json", "empty.json", "new.json", "/dev/null"):
        check_json_output(name)  # no refusal
    monkeypatch.setattr(worldsim.runner, "run_episode", lambda *a, **k: ran.append(1) or exit(7))
    with pytest.raises(SystemExit):
        cli_main([*sim, "--json", "old.json"])
    assert ran == [1]  # past every check, into the episode


def test_a_preview_replaces_an_earlier_preview_and_no_other_file(tmp_path, capsys) -> None:
    """``swarm maps --map DIR/ok.npy --preview DIR`` replaced DIR/ok.png, another map's image,
    with its preview: a preview now replaces only a file that swarm maps wrote as one."""
    import cv2
    import numpy as np

    from worldsim.maps import is_preview_png, make_map

    occ = np.zeros((20, 20), bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    np.save(tmp_path / "ok.npy", occ)
    cv2.imwrite(str(tmp_path / "ok.png"), np.where(occ, 0, 255).astype(np.uint8))  # another map, same stem
    before = (tmp_path / "ok.png").read_bytes()
    _one_line_error(capsys, cli_main(["maps", "--map", str(tmp_path / "ok.npy"), "--preview", str(tmp_path)]),
                    "would replace a file that is not a preview of swarm maps")
    assert (tmp_path / "ok.png").read_bytes() == before and not is_preview_png(tmp_path / "ok.png")
    # none of a set is written when one of them would replace such a file
    (tmp_path / "maze-40x40-s0.png").write_bytes(before)
    _one_line_error(capsys, cli_main(["maps", "--size", "40", "--preview", str(tmp_path)]), "not a preview")
    assert not (tmp_path / "random-40x40-s0.png").exists()
    (tmp_path / "maze-40x40-s0.png").unlink()
    # its own previews, it replaces (a second run of the same command), and they are maps still
    assert cli_main(["maps", "--size", "40", "--preview", str(tmp_path)]) == 0
    first = (tmp_path / "random-40x40-s0.png").read_bytes()
    assert is_preview_png(tmp_path / "random-40x40-s0.png")
    assert cli_main(["maps", "--size", "40", "--seed", "0", "--preview", str(tmp_path)]) == 0
    assert (tmp_path / "random-40x40-s0.png").read_bytes() == first
    assert cv2.imread(str(tmp_path / "random-40x40-s0.png")).shape[:2] == (600, 600)
    assert make_map(str(tmp_path / "ok.npy")).occupied.shape == (20, 20)
    capsys.readouterr()


def test_a_preview_is_refused_as_a_map(tmp_path, capsys) -> None:
    """``swarm maps --preview`` draws 15 pixels a cell: passed back as --map, the 40x40 map
    loaded as a 600x600-cell one (the start disc a wall), silently. Its mark says what it is."""
    import cv2
    import numpy as np

    from worldsim.maps import make_map

    assert cli_main(["maps", "--map", "random", "--size", "40", "--preview", str(tmp_path)]) == 0
    capsys.readouterr()
    png = tmp_path / "random-40x40-s0.png"
    for argv in (["maps", "--map", str(png)], ["sim", "--map", str(png), "--robots", "2", "--max-ticks", "5"]):
        _one_line_error(capsys, cli_main(argv), "is a preview that `swarm maps --preview` drew",
                        "--map random --size 40 --seed 0")
    with pytest.raises(InputError, match="is a preview"):
        make_map(str(png))
    # the same picture without the mark (saved again by an image editor) is an image like any other
    cv2.imwrite(str(tmp_path / "edited.png"), cv2.imread(str(png), cv2.IMREAD_GRAYSCALE))
    assert make_map(str(tmp_path / "edited.png")).occupied.shape == (600, 600)
    np.save(tmp_path / "k.npy", make_map("random", size=40).occupied)
    assert make_map(str(tmp_path / "k.npy")).occupied.shape == (40, 40)


def test_empty_paths_and_names_are_refused_as_such(tmp_path, capsys, monkeypatch) -> None:
    """'' is not the default: eval --policy '' ran the shipped policy, eval --json '' said
    "'.' is a folder", launch --save '' recorded to the default place."""
    import subprocess

    import worldsim.runner

    monkeypatch.setattr(worldsim.runner, "run_episode", lambda *a, **k: pytest.fail("an episode ran"))
    monkeypatch.setattr(subprocess, "Popen", lambda *a, **k: pytest.fail("a process was started"))
    monkeypatch.chdir(tmp_path)
    _one_line_error(capsys, cli_main(["eval", "--policy", "", "--episodes", "1"]), "--policy is empty")
    _one_line_error(capsys, cli_main(["eval", "--policy", "greedy-conn", "--episodes", "1", "--json", ""]),
                    "--json: empty path")
    _one_line_error(capsys, cli_main(["launch", "--robots", "2", "--save", ""]), "--save: empty path")
    assert list(tmp_path.iterdir()) == []


def test_the_web_viewer_address_brackets_an_ipv6_host() -> None:
    from swarm.commands.view import web_url

    assert web_url(9090, 9876, "::1").startswith("http://[::1]:9090/?url=rerun%2Bhttp%3A%2F%2F%5B%3A%3A1%5D%3A9876")
    assert web_url(9090, 9876).startswith("http://127.0.0.1:9090/")


def test_view_of_a_parts_folder_or_a_tape_points_to_the_run_folder(tmp_path, capsys) -> None:
    parts = tmp_path / "runs" / "k1" / "parts"
    parts.mkdir(parents=True)
    (parts / "world.tape").write_bytes(b"x")
    _one_line_error(capsys, cli_main(["view", str(parts)]), "is a run's parts folder", f"swarm view {parts.parent}")
    _one_line_error(capsys, cli_main(["view", str(parts / "world.tape")]), "is a node's tape",
                    f"swarm view {parts.parent}")


def test_an_atomic_write_keeps_links_modes_and_the_streams_whole(tmp_path: Path) -> None:
    """Through a symbolic link the target is replaced and the link stays; an existing file
    keeps its mode; a path that goes through /dev or /proc (/dev/stdout -> /proc/self/fd/1
    -> a file stdout is redirected to) is written in place, never renamed over."""
    import os
    import stat

    from worldsim.errors import write_atomically

    (tmp_path / "real").mkdir()
    target = tmp_path / "real" / "target.json"
    target.write_text("old")
    os.chmod(target, 0o640)
    link = tmp_path / "link.json"
    link.symlink_to(target)
    write_atomically(link, "--json", lambda f: f.write(b"new"))
    assert link.is_symlink() and target.read_text() == "new" and stat.S_IMODE(target.stat().st_mode) == 0o640
    redirected = tmp_path / "redirected.txt"
    redirected.write_text("")
    fake_stdout = tmp_path / "stdout"
    with open(redirected, "r+b") as fh:
        fake_stdout.symlink_to(f"/proc/self/fd/{fh.fileno()}")
        write_atomically(fake_stdout, "--json", lambda f: f.write(b"through the stream"))
    assert fake_stdout.is_symlink() and redirected.read_text() == "through the stream"


def test_an_atomic_write_into_a_folder_that_takes_no_new_files_writes_in_place(tmp_path: Path, monkeypatch) -> None:
    """A writable file in a folder that refuses new files (the early check passes it): it was
    a "Permission denied" after the whole run."""
    import tempfile

    from worldsim.errors import write_atomically

    out = tmp_path / "out.json"
    out.write_text("old")

    def refused(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", refused)
    write_atomically(out, "--json", lambda f: f.write(b"new"))
    assert out.read_text() == "new"
    with pytest.raises(InputError, match="Permission denied"):  # no file there to write in place
        write_atomically(tmp_path / "fresh.json", "--json", lambda f: f.write(b"x"))


def test_an_atomic_write_keeps_a_hard_link_to_the_file(tmp_path: Path) -> None:
    """A rename over a hard-linked file left the other name on the old content; it is written
    in place, and a failure while making the new content leaves the file as it was."""
    import errno
    import os

    from worldsim.errors import write_atomically

    out, twin = tmp_path / "out.json", tmp_path / "twin.json"
    out.write_text('{"old": "precious and long"}')
    os.link(out, twin)

    def full_disk(f):
        f.write(b"{" * 4096)
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(InputError, match="No space left on device"):
        write_atomically(out, "--json", full_disk)
    assert twin.read_text() == '{"old": "precious and long"}'
    write_atomically(out, "--json", lambda f: f.write(b"{}"))
    assert out.read_text() == twin.read_text() == "{}"  # shorter than before: truncated
    assert out.stat().st_ino == twin.stat().st_ino
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json", "twin.json"]


def test_a_ros_maps_image_is_an_input_and_a_file_named_like_a_generator_is_not(tmp_path, capsys, monkeypatch):
    """``sim --map room.yaml --json room.png`` replaced the yaml's image; ``--map random
    --json random`` (a generator's name, a file of that name beside it) was refused."""
    import worldsim.runner
    from worldsim.maps import make_map, map_files, save_preview_png

    monkeypatch.chdir(tmp_path)
    save_preview_png(make_map("random", seed=1, size=24), tmp_path / "room.png", scale=1)
    image = (tmp_path / "room.png").read_bytes()
    (tmp_path / "room.yaml").write_text("image: room.png\nresolution: 0.05\noccupied_thresh: 0.65\nfree_thresh: 0.2\n"
                                        "negate: 0\norigin: [0, 0, 0]\n")
    assert map_files("room.yaml") == [(tmp_path / "room.yaml").resolve(), (tmp_path / "room.png").resolve()]
    ran = []
    monkeypatch.setattr(worldsim.runner, "run_episode", lambda *a, **k: ran.append(1) or pytest.fail("an episode ran"))
    args = ["--robots", "2", "--decider", "greedy-conn"]
    _one_line_error(capsys, cli_main(["sim", *args, "--map", "room.yaml", "--json", "room.png"]), "is also --map's image")
    _one_line_error(capsys, cli_main(["world", "--robots", "2", "--run", "r", "--map", "room.yaml", "--json",
                                      str(tmp_path / "room.png")]), "is also --map's image")
    assert (tmp_path / "room.png").read_bytes() == image and not ran
    # eval's map files too (its --json replaced an --envs map file)
    for envs, out, what in (("room.yaml", "room.png", "is also --envs's image"), ("room.png", "room.png", "is also --envs")):
        _one_line_error(capsys, cli_main(["eval", "--policy", "greedy", "--envs", envs, "--episodes", "1", "--json",
                                          out]), what)
    assert (tmp_path / "room.png").read_bytes() == image
    (tmp_path / "random").write_text("not a map: never read")
    assert map_files("random") == [] and map_files("std") == [] and map_files("test:3") == []
    assert map_files("floorplan") and map_files(str(tmp_path / "room.png")) == [(tmp_path / "room.png").resolve()]
    (tmp_path / "broken.yaml").write_text("{{ not yaml")
    assert map_files("broken.yaml") == [(tmp_path / "broken.yaml").resolve()]  # loading it says what is wrong


def test_an_output_that_is_a_hard_link_to_an_input_is_refused(tmp_path, capsys, monkeypatch) -> None:
    """``ln map.png out.json; sim --map map.png --json out.json``: the in-place write that keeps
    hard links wrote the metrics into the map (paths alone do not tell them apart)."""
    import os

    import worldsim.runner
    from worldsim.maps import make_map, save_preview_png

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(worldsim.runner, "run_episode", lambda *a, **k: pytest.fail("an episode ran"))
    save_preview_png(make_map("random", seed=1, size=24), tmp_path / "m.png", scale=1)
    before = (tmp_path / "m.png").read_bytes()
    os.link(tmp_path / "m.png", tmp_path / "out.json")
    _one_line_error(capsys, cli_main(["sim", "--robots", "2", "--decider", "greedy-conn", "--map", "m.png",
                                      "--json", "out.json"]), "is also --map (an input, the same file under another name)")
    assert (tmp_path / "m.png").read_bytes() == before


@pytest.mark.parametrize("argv", [
    ["train", "imitate", "--quick", "--out", ""],
    ["train", "mcts", "--init", "policy/checkpoints/imitation.pt", "--quick", "--out", ""],
    ["maps", "--preview", ""],
    ["bench", "paper", "--quick", "--out", ""],
    ["launch", "--robots", "2", "--out", ""],
    ["export", ""],
    ["view", ""],
    ["status", "--runs-dir", ""],
    ["policy", "set", "--robot", "1", "greedy", "--runs-dir", ""],
    ["robot", "--id", "1", "--credentials", ""],
    ["world", "--credentials", "", "--connect", "tcp/127.0.0.1:9"],
    ["world", "--save", ""],
    ["robot", "--id", "1", "--tape", ""],
])
def test_an_empty_path_is_refused_not_taken_for_the_current_folder(tmp_path, capsys, monkeypatch, argv):
    """``Path('')`` is the current folder: `train imitate --out ''` wrote its run there."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as got:  # argparse's own error: one line, exit 2
        cli_main(argv)
    assert got.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "empty path" in err, err
    assert list(tmp_path.iterdir()) == []


_CKPT = Path(__file__).resolve().parents[1] / "policy" / "checkpoints"


@pytest.mark.parametrize("argv", [
    ["eval", "--policy", "greedy", "--episodes", "1"],
    ["train", "imitate", "--quick"],
    ["train", "mcts", "--init", str(_CKPT / "imitation.pt"), "--quick"],
    ["maps", "--map", "random"],
    ["export", str(_CKPT / "default.pt")],
    ["sim"],
])
def test_every_command_takes_the_seeds_a_run_can_replay(tmp_path, capsys, monkeypatch, argv):
    """eval, train, maps and export took 2**64 (sim and launch refuse it: their seeds travel
    in int64 fields), so eval's episode could not be replayed with swarm sim."""
    monkeypatch.chdir(tmp_path)  # were the check gone, a run would write here
    _one_line_error(capsys, cli_main([*argv, "--seed", str(2**64)]), "--seed must be in 0..")
    if argv[0] == "eval":  # its episode k runs --seed + k
        _one_line_error(capsys, cli_main([*argv[:-1], "3", "--seed", str(2**63 - 2)]), "--seed + 2")


def test_a_full_disk_is_said_only_where_the_full_disk_is_the_error() -> None:
    """disk_full follows what an error was raised from, not an error raised while one was
    handled (a bug in a handler is not a full disk)."""
    import errno

    from worldsim.errors import InputError, disk_full, written

    full = OSError(errno.ENOSPC, "No space left on device", "/tmp/x.bin")
    assert "no space left on the device writing '/tmp/x.bin'" in disk_full(full)
    try:
        try:
            raise full
        except OSError as exc:
            raise RuntimeError("the write failed") from exc
    except RuntimeError as exc:
        assert disk_full(exc) is not None  # raised from it
    try:
        try:
            raise full
        except OSError:
            raise NameError("a bug in the handler")  # noqa: B904
    except NameError as exc:
        assert disk_full(exc) is None
    assert disk_full(OSError(errno.EACCES, "Permission denied")) is None
    with pytest.raises(InputError, match=r"cannot write --json 'o\.json': no space left on the device"), written("o.json", "--json"):
        raise OSError(errno.ENOSPC, "No space left on device")


def test_a_recorder_that_fails_every_hook_says_so_once_without_a_traceback(caplog) -> None:
    """A full disk under a node's recording failed every hook: a traceback a tick in its log."""
    import errno
    import logging

    from deploy.background import BackgroundRecorder

    class Full:
        def tick(self, *a) -> None:
            raise OSError(errno.ENOSPC, "No space left on device")

        def close(self) -> None:
            pass

    rec = BackgroundRecorder(Full())
    with caplog.at_level(logging.WARNING, logger="deploy.background"):
        for _ in range(20):
            rec.tick(None, None)
        rec.close()
    assert rec.failed == 20
    errors = [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert len(errors) == 1 and errors[0].exc_info is None, [r.getMessage() for r in errors]
    assert "the tick hook failed" in errors[0].getMessage() and "No space left" in errors[0].getMessage()


@pytest.mark.parametrize("flag", ["tape", "save"])
def test_a_recording_that_cannot_be_closed_names_its_flag_and_file(flag) -> None:
    import argparse
    import errno

    from swarm.runargs import close_recorder

    class Full:
        def close(self) -> None:
            raise OSError(errno.ENOSPC, "No space left on device")

    args = argparse.Namespace(tape=None, save=None, rerun_url=None)
    setattr(args, flag, "part.x")
    with pytest.raises(InputError, match=f"cannot write --{flag} 'part.x': no space left on the device"):
        close_recorder(Full(), args)
