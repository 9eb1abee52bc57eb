"""The benchmark scripts judge their targets from the measured values, in the right direction,
and their report code runs (a report is written only after minutes of measuring)."""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import bench_lossy_radio
import bench_runtime


def _row(seed: int, done: str = "explored", comm: float = 1.0) -> dict:
    return {"seed": seed, "ticks": 500, "done_reason": done, "comm_ratio": comm, "coverage": 0.991,
            "medium": {"dropped_loss": 10, "delivered": 90}, "splits": int(comm < 1), "deadlock_moves": int(comm < 1),
            "decisions": 120, "late_answers": 3}


def test_lossy_radio_verdict() -> None:
    a = argparse.Namespace(loss=0.2, latency_ms=50.0, rate=20.0, robots=5)
    assert bench_lossy_radio.render([_row(0), _row(1, comm=0.99)], a, "> h")[-1].endswith("met in every seed.")
    for bad in (_row(1, comm=0.989), _row(1, done="tick cap")):
        assert "NOT MET" in bench_lossy_radio.render([_row(0), bad], a, "> h")[-1]


def test_runtime_targets() -> None:
    def summary(ratio: float, rss: float, ready: float, launch: float) -> dict:
        return {5: {"ratio_episode": ratio, "rss_mb_max": rss, "ready_s_max": ready, "ready_launch_s_max": launch}}

    def verdicts(s: dict, policy: str = "x.onnx") -> dict:
        return {t["target"]: (t["measured"], t["result"]) for t in bench_runtime.targets(s, policy)}

    got = verdicts(summary(1.5, 150, 1.5, 1.5))
    assert {r for _, r in got.values()} == {"met"}  # the bounds are inclusive
    got = verdicts(summary(1.51, 151, 1.51, 1.51))
    assert {r for _, r in got.values()} == {"NOT MET"}
    assert len(got) == 4  # ratio, RSS, ready all at once, ready as swarm launch starts them
    # each row judges its own value: one failing at a time, each shown as measured
    rows = {"lockstep / in-process wall time (episode)": (summary(2.55, 79, 1.0, 0.4), "2.55x"),
            "robot RSS, peak": (summary(1.2, 151, 1.0, 0.4), "151 MB"),
            "time to ready, all at once (max)": (summary(1.2, 79, 1.57, 0.4), "1.57 s"),
            "time to ready, as swarm launch starts them (max)": (summary(1.2, 79, 0.4, 1.57), "1.57 s")}
    for failing, (s, shown) in rows.items():
        got = verdicts(s)
        assert [k for k, (_, r) in got.items() if r == "NOT MET"] == [failing]
        assert got[failing][0] == shown
    assert verdicts(summary(1.0, 80, 1.0, 1.0), "greedy-conn")["robot RSS, peak"][1] == "met (not an ONNX policy)"


def test_every_bench_script_takes_a_stem_or_a_folder_for_out(tmp_path: Path) -> None:
    """``--out`` is one thing in every bench script: a file stem, or a folder to write the
    script's own NAME.md/.json into (three of them took only a folder, the rest only a stem)."""
    from paper import out_stem

    from worldsim.errors import InputError

    assert out_stem(tmp_path, "bench_x") == tmp_path / "bench_x"
    assert out_stem(tmp_path / "a" / "b", "bench_x") == tmp_path / "a" / "b"
    assert (tmp_path / "a").is_dir()  # its folder is made
    assert out_stem(tmp_path / "r.md", "bench_x") == tmp_path / "r"
    assert out_stem(str(tmp_path / "r.json"), "bench_x") == tmp_path / "r"
    assert out_stem(f"{tmp_path}/new/", "bench_x") == tmp_path / "new" / "bench_x"  # a slash: a folder
    assert out_stem(tmp_path / "lat_v1.5", "bench_x").name == "lat_v1.5"  # other dots are the stem's
    for bad in (tmp_path / "r.md" / "x", "/proc/nope/x"):  # under a file; where nothing can be made
        (tmp_path / "r.md").write_text("")
        with pytest.raises(InputError, match="--out"):
            out_stem(bad, "bench_x")
    bench = Path(__file__).resolve().parents[1] / "bench"
    for script in sorted(bench.glob("*.py")):
        text = script.read_text()
        if '"--out"' in text and script.name != "paper.py":
            assert "out_stem(" in text, f"{script.name}: its --out does not go through out_stem"
            # defaults are the checkout's files wherever the script runs (paper.checkout)
            assert not re.search(r'default="(reports/|BENCHMARKS)|or f"reports/', text), (
                f"{script.name}: a default output relative to the current folder")


def test_checkout_names_a_file_of_this_checkout() -> None:
    from paper import checkout

    assert checkout("reports/x") == str(Path(__file__).resolve().parents[1] / "reports" / "x")


def test_counts_are_checked_when_parsed() -> None:
    import argparse as ap

    from paper import at_least, fraction

    assert at_least(1)("3") == 3 and at_least(0)("0") == 0 and fraction("0.2") == 0.2
    for parse, text in ((at_least(1), "0"), (at_least(1), "-5"), (at_least(2, 64), "65"), (at_least(1), "x"),
                        (fraction, "1"), (fraction, "-0.1"), (fraction, "nan")):
        with pytest.raises(ap.ArgumentTypeError):
            parse(text)


@pytest.mark.timeout(120)
def test_a_bench_script_refuses_bad_input_before_measuring(tmp_path: Path) -> None:
    """An --out that cannot be written, a count of 0, a checkpoint that is not one: one line,
    exit code 2, no traceback, and nothing measured first (bench_sim took its --out only after
    the episodes, and died there with a PermissionError)."""
    import subprocess

    bench = Path(__file__).resolve().parents[1] / "bench"
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    for argv in (["bench_sim.py", "--out", "/proc/nope/x"], ["bench_sim.py", "--episodes", "0"],
                 ["bench_sim.py", "--teams", "5,x"], ["bench_sim.py", "--teams", "0,5"], ["bench_sim.py", "--teams", "65"],
                 ["bench_sim.py", "--team-ticks", "99999999"],
                 ["bench_policy_latency.py", "--runs", "2", "--ckpt", str(junk), "--out", str(tmp_path / "p")]):
        r = subprocess.run([sys.executable, str(bench / argv[0]), *argv[1:]], capture_output=True, text=True,
                           timeout=100, cwd=tmp_path)
        assert r.returncode == 2, (argv, r.stderr)
        assert "Traceback" not in r.stderr and "error:" in r.stderr.strip().splitlines()[-1], r.stderr
        assert r.stdout.strip() == "", (argv, r.stdout)  # refused before any measuring


@pytest.mark.timeout(120)
def test_the_team_size_table_runs_each_size_for_at_most_its_ticks() -> None:
    bench = Path(__file__).resolve().parents[1] / "bench"
    sys.path.insert(0, str(bench))
    try:
        import bench_sim
    finally:
        sys.path.remove(str(bench))
    rows = bench_sim.teams([2, 3], ticks=15, seeds=2)
    assert [r["robots"] for r in rows] == [2, 3]
    for r in rows:
        assert len(r["ticks"]) == 2 and all(0 < t <= 15 for t in r["ticks"])
        assert r["ms_per_tick"] > 0 and r["ms_per_decision"] > 0


def test_a_report_names_a_file_of_the_checkout_from_its_root(tmp_path: Path) -> None:
    """BENCHMARKS.md named the default report by this host's absolute path."""
    from paper import REPO, checkout, shown

    assert shown(checkout("reports/bench_runtime.md")) == "reports/bench_runtime.md"
    assert shown(REPO / "reports" / "x.md") == "reports/x.md"
    assert shown(tmp_path / "r.md") == str(tmp_path / "r.md")  # elsewhere: as given
