"""`swarm bench paper` on a tiny configuration: tables match the raw JSON, missing
checkpoints are reported, targets follow from the numbers, the pool does not change results."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from policy.checkpoint import default_feature_spec, save_checkpoint
from policy.network import FollowerNet, NetConfig
from policy.onnx_export import export_onnx
from swarm.commands.bench import load_paper
from worldsim.errors import InputError

pytestmark = pytest.mark.timeout(60)
paper = load_paper()

BEFORE = "# Benchmarks\n\nHand-written intro that must survive.\n"
AFTER = "\n## Other section\n\nkept too\n"


def tiny_config(workers: int):
    ms = paper.MapSet("tiny test maps", "test", 40, 2, 1, 400)
    gen = (paper.MapSet("tiny maze", "maze", 40, 1, 1, 400),)
    return paper.PaperConfig(
        table1=ms,
        table2=ms,
        generalisation=gen,
        n_robots=3,
        table2_robots=(2, 3),
        baselines=("nearest", "greedy-conn"),
        workers=workers,
    )


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> dict:
    tmp = tmp_path_factory.mktemp("paper")
    cfg = NetConfig(hidden=8, heads=2, tf_layers=1)
    torch.manual_seed(0)
    ckpt = save_checkpoint(
        tmp / "tiny.pt", FollowerNet(cfg).eval(), cfg, default_feature_spec(), {}
    )
    export_onnx(ckpt, tmp / "tiny.onnx")
    (tmp / "il.csv").write_text(
        "round,n_samples,loss,eval_return,val_loss\n0,10,1.0,0.2,1.1\n1,20,0.5,0.6,\n2,30,0.3,0.9,0.4\n"
    )
    manifest = tmp / "manifest.toml"
    manifest.write_text(
        '[methods.proposed]\npolicy = "tiny.onnx"\nlabel = "Tiny IL+MCTS"\n\n'
        '[methods.imitation_only]\npolicy = "nowhere/imitation_only.onnx"\n\n'
        '[training]\nimitation = "il.csv"\nmcts = "missing_mcts.csv"\n'
    )
    bench_md = tmp / "BENCHMARKS.md"
    stale = f"{paper.SECTION_BEGIN}\nstale numbers\n{paper.SECTION_END}\n"
    bench_md.write_text(BEFORE + stale + AFTER)
    out = tmp / "reports"
    res = paper.run_paper(
        tiny_config(2), out, manifest, bench_md, "swarm bench paper --tiny", root=tmp
    )
    return {"tmp": tmp, "manifest": manifest, "out": out, "res": res, "bench_md": bench_md}


def _rows(md: str) -> list[list[str]]:
    lines = [ln for ln in md.splitlines() if ln.startswith("| ")]
    return [[c.strip() for c in ln.strip().strip("|").split(" | ")] for ln in lines[1:]]


def _pm(values: list[float], scale: float = 1.0) -> str:
    v = np.asarray(values, float)
    return f"{v.mean() * scale:.1f} ± {v.std() * scale:.1f}"


def _expected_cells(eps: list[dict]) -> list[str]:
    return [
        _pm([e["comm_ratio"] for e in eps], 100),
        _pm([e["ticks"] for e in eps]),
        _pm([e["max_distance"] for e in eps]),
        _pm([e["coverage"] for e in eps], 100),
        f"{sum(e['capped'] for e in eps)}/{len(eps)}",
    ]


def _key(cell: str) -> str:
    return re.search(r"`([^`]+)`\)$", cell).group(1)


def _shield(cell: str) -> bool:
    return cell == "on"


def test_files_written(setup: dict) -> None:
    out = setup["out"]
    for name in (
        "paper_raw.json.gz",
        "paper_table1.md",
        "paper_table1_leader.md",
        "paper_table2.md",
        "paper_generalisation.md",
        "paper_targets.md",
    ):
        text = json.dumps(paper.read_raw(out / name)) if name.endswith(".gz") else (out / name).read_text()
        assert text.strip()
        if name.endswith(".md"):
            header = text.splitlines()[2]
            assert header.startswith("> `swarm bench paper --tiny`") and "commit" in header
            assert "cores" in header and "wall time" in header
    import cv2

    for png in ("paper_coverage.png", "paper_training.png"):
        img = cv2.imread(str(out / png))
        assert img is not None and img.shape[0] > 100 and img.shape[1] > 300
        assert (img < 250).any()  # something was drawn
    md = setup["bench_md"].read_text()
    assert md.startswith(BEFORE) and md.endswith(AFTER) and "stale numbers" not in md
    assert md.count(paper.SECTION_BEGIN) == 1 and "swarm bench paper --tiny" in md
    assert "missing_mcts.csv" in md  # the missing log is named, not silently skipped


def test_tables_equal_raw_aggregates(setup: dict) -> None:
    raw = paper.read_raw(setup["out"] / "paper_raw.json.gz")
    eps = raw["episodes"]
    assert eps and raw["meta"]["command"] == "swarm bench paper --tiny"
    assert len(eps) == len(setup["res"].plan.jobs())
    checked = 0

    def pick(**kw: object) -> list[dict]:
        return [e for e in eps if all(e[k] == v for k, v in kw.items())]

    for fname, pacing in (("paper_table1.md", "all"), ("paper_table1_leader.md", "leader")):
        for row in _rows((setup["out"] / fname).read_text()):
            sel = pick(
                method=_key(row[0]),
                shield=_shield(row[1]),
                pacing=pacing,
                n_robots=3,
                size=40,
                envs="test",
            )
            if "not trained yet" in row[2]:
                assert not sel
                continue
            assert len(sel) == 2 and row[2:] == _expected_cells(sel), row
            checked += 1
    for row in _rows((setup["out"] / "paper_table2.md").read_text()):
        sel = pick(
            method=_key(row[0]),
            shield=_shield(row[1]),
            pacing="all",
            n_robots=int(row[2]),
            envs="test",
        )
        assert len(sel) == 2 and row[3:] == _expected_cells(sel), row
        checked += 1
    for row in _rows((setup["out"] / "paper_generalisation.md").read_text()):
        assert row[0] == "tiny maze"
        sel = pick(method=_key(row[1]), shield=_shield(row[2]), envs="maze", max_ticks=int(row[3]))
        assert len(sel) == 1 and row[4:] == _expected_cells(sel), row
        checked += 1
    # table I: 2 baselines + proposed on/off, twice; table II: 2 methods x 2 sizes; gen: 2
    assert checked == 8 + 4 + 2
    assert {e["seed"] for e in eps} == {0, 1000}  # seed = map index * 1000 + seed index


def test_missing_checkpoint_reported(setup: dict) -> None:
    t1 = (setup["out"] / "paper_table1.md").read_text()
    missing = [r for r in _rows(t1) if _key(r[0]) == "imitation_only"]
    assert len(missing) == 2 and all("not trained yet" in r[2] for r in missing)
    assert "nowhere/imitation_only.onnx" in missing[0][2]
    # no manifest at all: the four expected learned rows, all not trained, no crash
    m = paper.load_manifest(setup["tmp"] / "none.toml", root=setup["tmp"])
    assert [x.name for x in m.methods] == [
        "proposed",
        "no_transformer",
        "no_future_poses",
        "imitation_only",
    ]
    assert all(not x.spec and "not trained yet" in x.missing for x in m.methods)
    bad = setup["tmp"] / "bad.toml"
    bad.write_text('[methods.proposed]\npolicy = "a.onnx"\nlable = "typo"\n')
    with pytest.raises(InputError, match="lable"):
        paper.load_manifest(bad, root=setup["tmp"])


def test_targets_from_numbers(setup: dict) -> None:
    eps = paper.read_raw(setup["out"] / "paper_raw.json.gz")["episodes"]
    t1 = [e for e in eps if e["envs"] == "test" and e["n_robots"] == 3]
    rows = _rows((setup["out"] / "paper_targets.md").read_text())
    assert len(rows) == 2 * 5
    for name, pacing, shield, result, measured, _need, _src in rows:
        mine = [e for e in t1 if e["pacing"] == pacing]
        prop = [e for e in mine if e["method"] == "proposed" and e["shield"] == (shield == "on")]
        if name.startswith("comm ratio"):
            c = float(np.mean([e["comm_ratio"] for e in prop]))
            assert measured == f"{100 * c:.2f} %"
            assert result == ("PASS" if c >= 1.0 - 1e-12 else "FAIL")
        elif "imitation-only" in name:
            assert measured == "not measured" and result == "not measured"
        else:
            g = [e for e in mine if e["method"] == "greedy-conn"]
            ratio = np.mean([e["ticks"] for e in prop]) / np.mean([e["ticks"] for e in g])
            assert measured == f"{ratio:.3f}"
            assert result == ("PASS" if ratio <= 0.9 + 1e-12 else "FAIL")


def test_pool_matches_in_process_and_section_rewritten(setup: dict) -> None:
    out = setup["tmp"] / "reports1"
    res = paper.run_paper(
        tiny_config(1),
        out,
        setup["manifest"],
        setup["bench_md"],
        "swarm bench paper --tiny1",
        root=setup["tmp"],
    )

    def strip(recs: list[dict]) -> list[dict]:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in recs]

    assert len(res.records) == len(setup["res"].records) > 10
    assert strip(res.records) == strip(setup["res"].records)
    md = setup["bench_md"].read_text()
    assert md.count(paper.SECTION_BEGIN) == 1 and md.count(paper.SECTION_END) == 1
    assert "--tiny1" in md and "swarm bench paper --tiny`" not in md
    assert md.startswith(BEFORE) and md.endswith(AFTER)


def test_the_header_names_the_commit_that_ran_and_says_if_head_moved(setup: dict, monkeypatch) -> None:
    shas = iter(["abc1234", "def5678"])  # at the start, at the end of the run
    monkeypatch.setattr(paper, "git_commit", lambda root=None: next(shas))
    out = setup["tmp"] / "reports2"
    paper.run_paper(tiny_config(1), out, setup["manifest"], None, "swarm bench paper --tiny2", root=setup["tmp"])
    header = (out / "paper_table1.md").read_text().splitlines()[2]
    assert "commit abc1234; HEAD moved to def5678 during the run" in header, header


def test_rewrite_section_appends_or_creates(tmp_path: Path) -> None:
    fresh = tmp_path / "new" / "BENCHMARKS.md"
    paper.rewrite_section(fresh, "## A\n1")
    paper.rewrite_section(fresh, "## A\n2")
    text = fresh.read_text()
    assert text.startswith("# Benchmarks") and text.count(paper.SECTION_BEGIN) == 1
    assert "## A\n2" in text and "## A\n1" not in text
    other = tmp_path / "other.md"
    other.write_text("# Mine\n\nbody\n")
    paper.rewrite_section(other, "## B")
    assert other.read_text().startswith("# Mine\n\nbody\n") and "## B" in other.read_text()


def test_a_manifest_of_ones_own_keeps_the_shipped_rows_it_leaves_out(tmp_path: Path) -> None:
    """A manifest naming only ``proposed`` listed imitation-only as "not trained yet": its
    default looked for policy/checkpoints/imitation_only.onnx, the shipped file is imitation.onnx."""
    own = tmp_path / "b.toml"
    own.write_text('[methods.proposed]\npolicy = "mine.onnx"\nlabel = "mine"\n')
    shipped = {m.name: m for m in paper.load_manifest(paper.REPO / "policy" / "checkpoints" / "manifest.toml").methods}
    got = {m.name: m for m in paper.load_manifest(own).methods}
    for name in ("imitation_only", "no_transformer", "no_future_poses"):
        assert got[name].spec == shipped[name].spec and got[name].spec, name
    assert not got["proposed"].spec  # mine.onnx is not there: not trained yet


def test_cli_dry_run(capsys: pytest.CaptureFixture[str]) -> None:
    from swarm.cli import main

    assert main(["bench", "paper", "--quick", "--dry-run"]) == 0
    text = capsys.readouterr().out
    assert "episodes" in text and "estimate" in text
    # a quick run writes beside the full run's tables, not over them
    repo = Path(__file__).resolve().parents[1]
    assert f"writes: {repo / 'reports' / 'quick'}/ and {repo / 'reports' / 'quick' / 'BENCHMARKS.md'}" in text
    assert main(["bench", "paper", "--dry-run"]) == 0
    assert f"writes: {repo / 'reports'}/ and {repo / 'BENCHMARKS.md'}" in capsys.readouterr().out
    assert main(["bench", "paper", "--workers", "0", "--dry-run"]) == 2


def test_cli_paths_are_the_current_folders_and_a_broken_manifest_entry_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A relative --manifest is read from the current folder, as every other command reads
    paths (it was read from the checkout); an entry that the manifest names but that cannot
    be loaded or is not there is refused before the run (it ran minutes and then wrote
    "not trained yet" rows); the built-in entries it leaves out may be missing."""
    from swarm.cli import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "empty.toml").write_text("")
    assert main(["bench", "paper", "--quick", "--dry-run", "--manifest", "empty.toml"]) == 0
    out = capsys.readouterr().out  # the rows it leaves out are the shipped ones, all there
    assert "left out" not in out and "imitation_only" in out, out
    (tmp_path / "garbage.onnx").write_bytes(b"\x00junk" * 40)
    for target, needle in (("garbage.onnx", "cannot be loaded"), ("nosuch.onnx", "missing")):
        (tmp_path / "m.toml").write_text(f'[methods.proposed]\npolicy = "{target}"\n')
        assert main(["bench", "paper", "--quick", "--dry-run", "--manifest", "m.toml"]) == 2
        err = capsys.readouterr().err
        assert needle in err and "[methods.proposed]" in err and str(tmp_path / "m.toml") in err
    assert main(["bench", "paper", "--quick", "--dry-run", "--manifest", "nosuch.toml"]) == 2
    assert str(tmp_path / "nosuch.toml") in capsys.readouterr().err
    (tmp_path / "runs").mkdir()
    assert main(["bench", "paper", "--quick", "--dry-run", "--manifest", "runs"]) == 2
    assert "is a folder; pass the manifest's TOML file" in capsys.readouterr().err
    # a dry run says what the run would refuse (it said rc 0, and the run then rc 2)
    (tmp_path / "keep.json").write_text("{}")
    for flags, needle in ((["--out", "keep.json"], "is a file; pass a folder"),
                          (["--benchmarks", "runs"], "is a folder"), (["--benchmarks", "m.toml"], "not a Markdown file")):
        assert main(["bench", "paper", "--quick", "--dry-run", *flags]) == 2
        assert needle in capsys.readouterr().err
    assert (tmp_path / "keep.json").read_text() == "{}" and sorted(p.name for p in tmp_path.iterdir()) == [
        "empty.toml", "garbage.onnx", "keep.json", "m.toml", "runs"]


def test_nice_ticks_and_curve() -> None:
    assert paper.nice_ticks(0, 100) == [0, 20, 40, 60, 80, 100]
    recs = [
        {"coverage_curve_step": 10, "coverage_curve": [0.1, 0.5, 0.9], "coverage": 0.99},
        {"coverage_curve_step": 10, "coverage_curve": [0.2, 0.4], "coverage": 0.6},
    ]
    x, y = paper.mean_coverage_curve(recs)
    assert list(x) == [0, 10, 20]
    assert np.allclose(y, [0.15, 0.45, 0.75])  # the short episode held at its final value


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("how", "settle_s"), [("SIGTERM", 2.0), ("SIGTERM to the group", 2.0), ("SIGTERM to the group", 0.5), ("Ctrl-C", 2.0), ("Ctrl-C", 0.0)])
def test_a_stopped_run_ends_its_pool_in_one_line(tmp_path: Path, how: str, settle_s: float) -> None:
    """SIGTERM to the command, or Ctrl-C (SIGINT to the whole process group, workers too, also
    while they start up): the pool is ended, no worker prints a traceback, exit 130, and no
    worker is left."""
    from runtime_helpers import stop_a_pool_command

    text = stop_a_pool_command(["bench", "paper", "--quick", "--out", str(tmp_path / "r"), "--benchmarks",
                                str(tmp_path / "B.md")], tmp_path, how, settle_s=settle_s)
    assert text.rstrip().endswith("swarm bench paper: interrupted"), text[-500:]


def test_running_in_process_leaves_ctrl_c_to_the_command() -> None:
    """``--workers 1`` runs the episodes in the command's own process: Ctrl-C must still stop it
    (only pool workers ignore SIGINT, and leave it to their parent)."""
    import signal

    before = signal.getsignal(signal.SIGINT)
    assert paper.run_jobs([], 1) == []
    assert signal.getsignal(signal.SIGINT) is before

