"""Imitation learning: loss, agreement, the paper's reward, rollouts with recording, a short
DAgger run (loss falls, held-out agreement above chance, torch + ONNX policies run), resume,
and the ``swarm train`` / ``swarm eval`` command lines."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from contextlib import nullcontext
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from runtime_helpers import owned

from policy.checkpoint import load_checkpoint
from policy.decider import PolicyDecider
from policy.features import FEATURE_SPEC
from policy.imitation import (
    LOG_COLUMNS,
    Mixture,
    Recorder,
    RewardTracker,
    TrainConfig,
    agreement,
    collect,
    decision_rewards,
    episode_return,
    evaluate_samples,
    imitation_loss,
    load_dataset,
    save_dataset,
    train_imitation,
)
from policy.onnx_export import export_onnx
from swarm.cli import main as cli_main
from worldsim.baselines import Expert
from worldsim.config import CommConfig, EpisodeConfig
from worldsim.maps import make_map
from worldsim.runner import run_episode

pytestmark = pytest.mark.timeout(120)
REPO = Path(__file__).resolve().parents[1]
EP = EpisodeConfig(comm=CommConfig(rho=15.0))  # a short range: more candidates split the team


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """One torch thread: faster on a shared CI box, and what robots use."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# --- loss, agreement, reward --------------------------------------------------------------


def test_loss_is_kl_to_the_tempered_expert_and_ignores_padding() -> None:
    logits = torch.tensor([[1.0, 0.0, 0.0, -1e9]])
    target = torch.tensor([[0.0, 0.0, -1.0, 0.0]])
    mask = torch.tensor([[1.0, 1.0, 1.0, 0.0]])
    p = np.array([1.0, 1.0, math.exp(-1.0)])
    p /= p.sum()
    q = np.exp([1.0, 0.0, 0.0])
    q /= q.sum()
    want = float((p * np.log(p / q)).sum())
    assert math.isclose(float(imitation_loss(logits, target, mask, 1.0)), want, rel_tol=1e-5)
    unpadded = imitation_loss(logits[:, :3], target[:, :3], mask[:, :3], 1.0)
    assert math.isclose(float(unpadded), want, rel_tol=1e-5)
    # a policy equal to the expert's tempered logits has zero loss; T = 2 halves them
    assert abs(float(imitation_loss(target / 2.0, target, mask, 2.0))) < 1e-6


def test_agreement_and_chance() -> None:
    logits = np.array([[3.0, 1.0, 2.0], [0.0, 5.0, 1.0]])
    target = np.array([[0.0, 0.0, -2.0], [-1.0, -3.0, 0.0]])
    hit, chance = agreement(logits, target, np.ones((2, 3)))
    assert hit.tolist() == [True, False]
    np.testing.assert_allclose(chance, [2 / 3, 1 / 3])
    # padding is never picked and does not count in K
    hit, chance = agreement(np.array([[0.0, 9.0]]), np.array([[0.0, 0.0]]), np.array([[1.0, 0.0]]))
    assert hit.tolist() == [True] and chance.tolist() == [1.0]


def test_decision_rewards_by_hand() -> None:
    connected = np.array([True, True, True, False, True, True])
    new = np.zeros((6, 3))
    new[1, 1], new[2, 1], new[3, 1], new[5, 2], new[1, 2] = 3, 1, 2, 4, 0.5
    decisions = [(0, 0), (0, 1), (0, 2), (2, 1), (4, 2)]  # the leader's is skipped
    r = decision_rewards(decisions, connected, new, sensor_area=10.0)  # scale 0.5 * 10
    # (0,1): ticks 1-2, 4 cells, stays connected; (0,2): ticks 1-4, 0.5 cells, splits at 3;
    # (2,1): ticks 3-5, 2 cells, splits at 3; (4,2): tick 5, 4 cells
    np.testing.assert_allclose(r, [-0.1 + 0.8, -0.1 + 0.1 - 0.5, -0.1 + 0.4 - 0.5, -0.1 + 0.8])
    assert math.isclose(episode_return(r), 0.7)


def test_a_decision_taken_already_split_is_not_charged_the_split() -> None:
    """The -0.5 is for a decision that loses the link: one taken while the team is split
    already (tick 1 of connected = T, F, F, F) pays only its action cost."""
    r = decision_rewards([(1, 1)], np.array([True, False, False, False]), np.zeros((4, 2)), sensor_area=10.0)
    np.testing.assert_array_equal(r, [-0.1])
    r = decision_rewards([(0, 1)], np.array([True, False, False, False]), np.zeros((4, 2)), sensor_area=10.0)
    np.testing.assert_allclose(r, [-0.1 - 0.5])  # taken connected, then split: charged


def test_latest_split_penalty_charges_one_split_once_to_the_last_decision_before_it() -> None:
    """The by-hand case above, where the split at tick 3 cost both (0,2) and (2,1): under
    "latest" it is charged once, to (2,1), decided last before it (tick 2 < 3 <= its segment's
    end); a second split, at tick 6, to (4,2), the only decision whose segment holds it."""
    from policy.imitation import RewardConfig

    connected = np.array([True, True, True, False, True, True, False, True])
    new = np.zeros((8, 3))
    decisions = [(0, 0), (0, 1), (0, 2), (2, 1), (4, 2)]
    each = decision_rewards(decisions, connected, new, sensor_area=10.0)
    latest = decision_rewards(decisions, connected, new, sensor_area=10.0, rc=RewardConfig(split_penalty="latest"))
    np.testing.assert_allclose(each, [-0.1, -0.6, -0.6, -0.6])  # (0,1) ends at 2; (2,1) spans 6 too: once
    np.testing.assert_allclose(latest, [-0.1, -0.1, -0.6, -0.6])


@pytest.mark.parametrize("seed", range(6))
def test_latest_split_penalty_costs_each_split_once_on_random_episodes(seed: int) -> None:
    """Twin of the vectorised rule: count the splits by walking the ticks, and the decisions
    that hold one: "latest" charges exactly that many -0.5 in all ("each" charges a decision
    once however many splits its segment holds, and only one made connected)."""
    from policy.imitation import RewardConfig

    rng = np.random.default_rng(seed)
    t_end, n = 60, 4
    connected = rng.random(t_end + 1) < 0.8
    decisions = sorted({(int(t), int(i)) for t, i in zip(rng.integers(0, t_end, 25), rng.integers(0, n, 25), strict=True)})
    rows = [(t, i) for t, i in decisions if i != 0]
    ends = {}
    for t, i in rows:
        later = [u for u, j in rows if j == i and u > t]
        ends[(t, i)] = min(later) if later else t_end
    splits = [s for s in range(1, t_end + 1) if connected[s - 1] and not connected[s]]
    held = sum(any(t < s <= ends[(t, i)] for t, i in rows) for s in splits)
    new = np.zeros((t_end + 1, n))
    latest = decision_rewards(decisions, connected, new, 10.0, rc=RewardConfig(split_penalty="latest"))
    assert held > 0 and round((latest.sum() + 0.1 * len(rows)) / -0.5) == held


def test_an_unknown_split_penalty_is_named() -> None:
    from policy.imitation import RewardConfig
    from worldsim.errors import InputError

    with pytest.raises(InputError, match="split_penalty 'all': give one of each, latest"):
        decision_rewards([(0, 1)], np.ones(3, bool), np.zeros((3, 2)), 10.0, rc=RewardConfig(split_penalty="all"))


def test_tracker_credits_nothing_for_cells_the_team_knew_already() -> None:
    """Robot 0 scans a patch at tick 1; robot 1, out of range, scans the same patch at tick
    2: new to robot 1, not to the team map, so robot 1 is credited nothing."""
    from types import SimpleNamespace

    team = np.zeros((6, 6), np.uint8)
    team[1:3, 1:3] = 1
    patch = np.array([(i, j, 1) for i in range(1, 3) for j in range(1, 3)])
    tr = RewardTracker(2, 10.0)
    for tick, robot in ((1, 0), (2, 1)):
        seen = np.column_stack([np.full(len(patch), robot), patch])  # (robot, row, col, code)
        tr.on_tick(SimpleNamespace(tick=tick, connected=False, team=team.copy(), new_cells=seen))
    _, new = tr.arrays()
    np.testing.assert_array_equal(new[1], [4.0, 0.0])
    np.testing.assert_array_equal(new[2], [0.0, 0.0])


def test_tracker_credits_every_new_team_cell_once() -> None:
    grid = make_map("random", size=30, seed=4)
    cfg = EpisodeConfig(n_robots=3, max_ticks=80)
    tr = RewardTracker(3, cfg.sensor.area)
    first: list[int] = []

    def on_decision(st, d) -> None:
        if not first:
            first.append(int(np.count_nonzero(st.team)))
        tr.on_decision(st, d)

    res = run_episode(grid, cfg, Expert(), seed=0, on_tick=tr.on_tick, on_decision=on_decision)
    conn, new = tr.arrays()
    assert len(conn) == res.metrics.ticks + 1
    assert math.isclose(new.sum(), np.count_nonzero(res.state.team) - first[0], rel_tol=1e-9)
    r = tr.rewards()
    assert len(r) == sum(1 for _, i in tr.decisions if i != 0) and np.isfinite(r).all()


def test_tracker_splits_a_cell_between_the_robots_that_saw_it_as_a_loop_does() -> None:
    """The tracker's credit per robot and tick against a plain loop over (robot, cell) rows:
    each cell new to the team map is shared 1/m between the m robots that saw it that tick."""
    from collections import defaultdict

    grid = make_map("random", size=30, seed=4)
    cfg = EpisodeConfig(n_robots=3, max_ticks=80)
    tr = RewardTracker(3, cfg.sensor.area)
    slow: dict[int, list[float]] = {}
    prev: list[np.ndarray | None] = [None]
    shared = [0]

    def on_decision(st, d) -> None:
        if prev[0] is None:
            prev[0] = st.team.copy()
        tr.on_decision(st, d)

    def on_tick(st) -> None:
        before = prev[0] if prev[0] is not None else np.zeros_like(st.team)
        seers: dict[tuple[int, int], set[int]] = defaultdict(set)
        for r, i, j, _code in st.new_cells.tolist():  # (robot, row, col, code)
            if before[i, j] == 0 and st.team[i, j] != 0:
                seers[(i, j)].add(r)
        gain = [0.0] * 3
        for robots in seers.values():
            shared[0] += len(robots) > 1
            for r in robots:
                gain[r] += 1.0 / len(robots)
        slow[st.tick] = gain
        prev[0] = st.team.copy()
        tr.on_tick(st)

    run_episode(grid, cfg, Expert(), seed=0, on_tick=on_tick, on_decision=on_decision)
    _, new = tr.arrays()
    assert shared[0] > 0, "no cell was seen by two robots at once: the split is not exercised"
    for t, gain in slow.items():
        np.testing.assert_allclose(new[t], gain, rtol=1e-12, atol=1e-12, err_msg=f"tick {t}")


# --- rollouts and data ------------------------------------------------------------------


def test_recording_does_not_change_the_rollout(tmp_path: Path) -> None:
    grid = make_map("random", size=30, seed=5)
    cfg = replace(EP, n_robots=4, max_ticks=100)
    plain = run_episode(grid, cfg, Expert(), seed=3, record=True)
    rec = Recorder(Expert())
    recorded = run_episode(grid, cfg, rec, seed=3, record=True)
    np.testing.assert_array_equal(plain.trajectory.as_arrays()["pos"], recorded.trajectory.as_arrays()["pos"])
    assert plain.metrics.decisions == recorded.metrics.decisions
    assert rec.contexts > 0 and 0 < len(rec.samples) <= rec.contexts
    assert all(s.k >= 2 and s.x.shape[1] == 4 for s in rec.samples)
    # mixed team sizes in one collection, and the dataset file round trip
    got = collect([grid, grid], [replace(cfg, n_robots=3), cfg], Expert(), [1, 2], episode_ids=[10, 11])
    assert {s.x.shape[1] for s in got.samples} == {3, 4} and {s.episode for s in got.samples} == {10, 11}
    assert len(got.returns) == 2 and len(got.metrics) == 2
    back = load_dataset(save_dataset(tmp_path / "d.npz", got.samples))
    assert len(back) == len(got.samples)
    for a, b in zip(got.samples, back, strict=True):
        for key in ("x", "adj", "alive", "target"):
            np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
        assert (a.episode, a.round, a.held_out) == (b.episode, b.round, b.held_out)


# --- a short training run ---------------------------------------------------------------


SHORT = TrainConfig(
    seed=0, n_robots=(3, 4), map_size=40, episodes=8, dagger_rounds=1, epochs=8, hidden=32,
    max_ticks=200, val_every=0, eval_robots=3, eval_episodes=1, eval_max_ticks=200,
    episode=EP, progress=False,
)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("imitate")
    return train_imitation(replace(SHORT, out=str(out)))


def test_short_training_learns_the_expert(trained) -> None:
    h = trained.history
    assert trained.rounds == 2 and [row["round"] for row in h] == [0, 1]
    assert h[-1]["loss"] < 0.5 * h[0]["loss_init"], h  # the loss falls
    # agreement on HELD-OUT states: other maps, other seeds, never trained on
    net, _, spec, meta = load_checkpoint(trained.checkpoint)
    assert spec == FEATURE_SPEC and meta["round"] == 1 and meta["config"]["seed"] == 0
    maps = [make_map("random", size=40, seed=100 + k) for k in range(3)]
    cfgs = [replace(EP, n_robots=n, max_ticks=200) for n in (3, 4, 3)]
    held = collect(maps, cfgs, Expert(), [7, 8, 9]).samples
    score = evaluate_samples(net, held)
    print(f"held-out: {score}; train history: {h}")
    assert score["n"] >= 30
    assert score["agreement"] > score["chance"] + 0.2, score
    assert score["chance"] < 0.8, score  # the states are informative: the expert discriminates
    # the log and the state
    with (trained.out / "train_log.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert tuple(rows[0]) == LOG_COLUMNS and len(rows) == 2
    assert json.loads((trained.out / "state.json").read_text())["round"] == 1
    assert (trained.out / "best.pt").is_file() and (trained.out / "dataset.npz").is_file()


def test_trained_checkpoint_runs_in_torch_and_onnx(trained, tmp_path: Path) -> None:
    onnx = export_onnx(trained.checkpoint, tmp_path / "trained.onnx")
    grid = make_map("random", size=30, seed=9)
    cfg = EpisodeConfig(n_robots=3, max_ticks=80)
    res = {}
    for path in (trained.checkpoint, onnx):
        dec = PolicyDecider(path)
        res[path.suffix] = run_episode(grid, cfg, dec, seed=1, record=True)
        assert res[path.suffix].metrics.decisions > 3 and dec.last_probs.size > 0
    # same policy, same decisions (logits agree to ~1e-6; a near tie could differ)
    a, b = (res[s].trajectory.as_arrays()["decisions"] for s in (".pt", ".onnx"))
    assert len(a) == len(b) and (a == b).mean() > 0.9


# --- resume and the command lines -------------------------------------------------------


TINY = ["--robots", "3", "--size", "30", "--episodes", "2", "--epochs", "2", "--hidden", "16",
        "--eval-episodes", "1", "--eval-robots", "3", "--max-ticks", "80", "--seed", "3"]


def test_a_full_disk_while_training_is_one_line_and_keeps_the_rounds_written(tmp_path: Path, capsys, monkeypatch):
    """np.savez failing on a full disk gave three chained tracebacks; now one line, exit 2,
    and the run resumes from the rounds it wrote."""
    import errno

    out = tmp_path / "r"
    assert cli_main(["train", "imitate", *TINY, "--rounds", "1", "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    capsys.readouterr()
    plain = np.savez

    def full(file, *a, **k):
        plain(file, *a, **k)  # the bytes go out, then the disk is full
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np, "savez", full)
    assert cli_main(["train", "imitate", *TINY, "--rounds", "2", "--resume", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("swarm train imitate: error: no space left on the device"), err
    assert err[0].endswith("run it again with --resume (the rounds written so far are kept)"), err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # round 1 as it was, nothing half-written
    monkeypatch.setattr(np, "savez", plain)
    assert cli_main(["train", "imitate", *TINY, "--rounds", "2", "--resume", "--out", str(out)]) == 0


@pytest.mark.parametrize("where", ["_write_log", "_write_json"])
def test_a_full_disk_after_the_checkpoint_was_written_keeps_the_run_resumable(tmp_path: Path, capsys, monkeypatch,
                                                                            where: str) -> None:
    """The disk filling after policy.pt was replaced but before state.json left a run whose
    --resume the error line promised, and that refused it: 'checkpoint ... is from round 1,
    the state says 0; start a new run'."""
    import errno

    import policy.imitation as imitation

    out, straight = tmp_path / "r", tmp_path / "s"
    assert cli_main(["train", "imitate", *TINY, "--rounds", "0", "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(imitation, where, full)
    assert cli_main(["train", "imitate", *TINY, "--rounds", "1", "--resume", "--out", str(out)]) == 2
    assert "run it again with --resume" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # round 0 as it was, no staged file left
    monkeypatch.undo()
    assert cli_main(["train", "imitate", *TINY, "--rounds", "1", "--resume", "--out", str(out)]) == 0
    assert cli_main(["train", "imitate", *TINY, "--rounds", "1", "--out", str(straight)]) == 0
    a, b = load_checkpoint(out / "policy.pt")[0], load_checkpoint(straight / "policy.pt")[0]
    assert all(torch.equal(v, b.state_dict()[k]) for k, v in a.state_dict().items())


@pytest.mark.parametrize("name", ["train_log.csv", "state.json"])
def test_a_write_that_fails_leaves_no_temporary_file(tmp_path: Path, capsys, monkeypatch, name: str) -> None:
    """A staged log or state whose write failed left its ``.next.tmp`` file in the run folder."""
    import errno
    import os

    out = tmp_path / "r"
    assert cli_main(["train", "imitate", *TINY, "--rounds", "0", "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    real = os.replace

    def full(src, dst, *a, **k):
        if str(dst).endswith(name + ".next"):  # the staged file cannot be put in place
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(src, dst, *a, **k)

    monkeypatch.setattr(os, "replace", full)
    assert cli_main(["train", "imitate", *TINY, "--rounds", "1", "--resume", "--out", str(out)]) == 2
    assert "run it again with --resume" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


@pytest.mark.parametrize("resume", [False, True])
def test_a_folder_with_files_no_run_wrote_is_refused_and_kept(tmp_path: Path, capsys, resume: bool) -> None:
    """best.pt or train_log.csv kept in a folder by hand: a run there would overwrite them."""
    out = tmp_path / "mine"
    out.mkdir()
    (out / "best.pt").write_bytes(b"my own checkpoint")
    (out / "train_log.csv").write_text("keep\n")
    (out / "notes.txt").write_text("keep too\n")
    rc = cli_main(["train", "imitate", *TINY, "--rounds", "0", "--out", str(out), *(["--resume"] if resume else [])])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err == [f"swarm train imitate: error: '{out}' holds best.pt, train_log.csv but no training run (no "
                               "state.json), and a run there would overwrite them; pass an empty or new --out"]
    assert (out / "best.pt").read_bytes() == b"my own checkpoint" and (out / "train_log.csv").read_text() == "keep\n"
    assert sorted(p.name for p in out.iterdir()) == ["best.pt", "notes.txt", "train_log.csv"]


def test_resuming_the_other_trainers_run_names_that_trainer(tmp_path: Path) -> None:
    from policy.imitation import read_training_state
    from worldsim.errors import InputError

    (tmp_path / "state.json").write_text(json.dumps({"config": {}, "iteration": 2, "history": []}))
    with pytest.raises(InputError, match=r"holds a `swarm train mcts` run; resume it with `swarm train mcts --out \S+ --resume`"):
        read_training_state(tmp_path, {}, "round", frozenset())
    (tmp_path / "state.json").write_text(json.dumps({"config": {}, "round": 2, "history": []}))
    with pytest.raises(InputError, match=r"holds a `swarm train imitate` run; resume it with"):
        read_training_state(tmp_path, {}, "iteration", frozenset())


def test_a_resume_compares_the_init_file_not_its_spelling(tmp_path: Path, monkeypatch) -> None:
    """`train mcts --resume` refused ./runs/il/best.pt for a run started with runs/il/best.pt
    (or from another folder with its absolute path): the same file."""
    from policy.imitation import read_training_state
    from worldsim.errors import InputError

    (tmp_path / "runs" / "il").mkdir(parents=True)
    ckpt = tmp_path / "runs" / "il" / "best.pt"
    ckpt.write_bytes(b"x")
    out = tmp_path / "out"
    out.mkdir()
    monkeypatch.chdir(tmp_path)
    for recorded in ("runs/il/best.pt", str(ckpt)):  # a relative record (older runs) or an absolute one
        (out / "state.json").write_text(json.dumps({"config": {"init": recorded, "seed": 0}, "iteration": 1,
                                                    "history": []}))
        for given in ("./runs/il/best.pt", str(ckpt), "runs/il/../il/best.pt"):
            assert read_training_state(out, {"init": given, "seed": 0}, "iteration", frozenset()) is not None
        with pytest.raises(InputError, match=r"other settings \(init: it had '.*best.pt'\)"):
            read_training_state(out, {"init": "runs/il/policy.pt", "seed": 0}, "iteration", frozenset())


def test_a_refused_resume_says_what_the_run_had(tmp_path: Path) -> None:
    """`--resume` of a `--quick --episodes 2` run without them said only "episodes (--episodes)":
    the value to pass again, --quick's or a default, was on no command line the user could see."""
    from policy.imitation import read_training_state
    from policy.mcts import MCTS_FLAGS
    from worldsim.errors import InputError

    (tmp_path / "state.json").write_text(json.dumps({"config": {"episodes": 2, "n_robots": [3, 4], "lr": 3e-4},
                                                     "iteration": 1, "history": []}))
    with pytest.raises(InputError, match=r"other settings \(episodes \(--episodes\): it had 2, lr \(--lr\): it had "
                                         r"0.0003, n_robots \(--robots\): it had 3,4\)"):
        read_training_state(tmp_path, {"episodes": 10, "n_robots": [3, 4, 5], "lr": 1e-3}, "iteration", frozenset(),
                            MCTS_FLAGS)


def test_a_run_that_recorded_no_split_penalty_resumes_as_each_and_no_other(tmp_path: Path) -> None:
    """MCTS runs before `--split-penalty` recorded a reward table without it: they had "each",
    so they resume with it, and refuse "latest" naming the flag."""
    from policy.imitation import read_training_state
    from policy.mcts import MCTS_FLAGS
    from worldsim.errors import InputError

    old = {"disconnect": -0.5, "action": -0.1, "area_scale": 0.5}
    (tmp_path / "state.json").write_text(json.dumps({"config": {"reward": old}, "iteration": 1, "history": []}))
    now = {"reward": {**old, "split_penalty": "each"}}
    assert read_training_state(tmp_path, now, "iteration", frozenset(), MCTS_FLAGS) is not None
    with pytest.raises(InputError, match=r"other settings \(reward \(--split-penalty\)\)"):
        read_training_state(tmp_path, {"reward": {**old, "split_penalty": "latest"}}, "iteration", frozenset(), MCTS_FLAGS)


def test_a_run_from_before_the_lidar_and_los_settings_resumes_with_the_sampled_ones_and_no_other(
        tmp_path: Path) -> None:
    """Runs begun before --lidar and --los recorded an episode table without sensor.rays and
    comm.los: their lidar and line of sight were the sampled ones, so they resume with those
    (they were refused as run "with other settings (episode)"), and not with the exact ones."""
    import copy

    from policy.imitation import IMITATE_FLAGS, RESUME_FREE, TrainConfig, read_training_state
    from worldsim.config import EpisodeConfig, SensorConfig
    from worldsim.errors import InputError

    now = TrainConfig().as_dict()
    old = copy.deepcopy(now)
    del old["episode"]["sensor"]["rays"], old["episode"]["comm"]["los"]
    (tmp_path / "state.json").write_text(json.dumps({"config": old, "round": 0, "history": []}))
    assert read_training_state(tmp_path, now, "round", RESUME_FREE, IMITATE_FLAGS) is not None
    exact = TrainConfig(episode=EpisodeConfig(sensor=SensorConfig(rays="exact"))).as_dict()
    with pytest.raises(InputError, match=r"other settings \(episode\)"):
        read_training_state(tmp_path, exact, "round", RESUME_FREE, IMITATE_FLAGS)


def test_resume_continues_and_matches_a_straight_run(tmp_path: Path, capsys) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    assert cli_main(["train", "imitate", *TINY, "--rounds", "0", "--out", str(a)]) == 0
    # a second run into the same folder must say --resume
    assert cli_main(["train", "imitate", *TINY, "--rounds", "0", "--out", str(a)]) == 2
    assert "--resume" in capsys.readouterr().err
    # other settings cannot resume, the thread count among them (it changes the sums' order)
    assert cli_main(["train", "imitate", *TINY, "--epochs", "3", "--rounds", "1", "--resume", "--out", str(a)]) == 2
    assert cli_main(["train", "imitate", *TINY, "--threads", "2", "--rounds", "1", "--resume", "--out", str(a)]) == 2
    assert "threads (--threads)" in capsys.readouterr().err
    assert json.loads((a / "state.json").read_text())["config"]["threads"] == 1  # the default, recorded
    assert cli_main(["train", "imitate", *TINY, "--rounds", "1", "--resume", "--out", str(a)]) == 0
    out = capsys.readouterr().out
    assert "resuming" in out and "round 1:" in out and "round 0:" not in out
    with (a / "train_log.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["round"] for r in rows] == ["0", "1"]
    # resuming a finished run trains nothing, and says so
    before = (a / "policy.pt").read_bytes()
    assert cli_main(["train", "imitate", *TINY, "--rounds", "0", "--resume", "--out", str(a)]) == 0
    assert (f"nothing to train: '{a}' holds rounds 0..1 and --rounds 0 asks for no more; raise --rounds to go on"
            in capsys.readouterr().out)
    assert (a / "policy.pt").read_bytes() == before
    assert cli_main(["train", "imitate", *TINY, "--rounds", "1", "--out", str(b)]) == 0
    net_a, *_ = load_checkpoint(a / "policy.pt")
    net_b, *_ = load_checkpoint(b / "policy.pt")
    for (ka, va), (kb, vb) in zip(net_a.state_dict().items(), net_b.state_dict().items(), strict=True):
        assert ka == kb and torch.equal(va, vb), ka
    with (b / "train_log.csv").open() as fh:
        rows_b = list(csv.DictReader(fh))
    for ra, rb in zip(rows, rows_b, strict=True):
        assert {k: v for k, v in ra.items() if k != "wall_s"} == {k: v for k, v in rb.items() if k != "wall_s"}


def test_a_dagger_round_labels_the_states_the_last_rounds_policy_visits(tmp_path: Path) -> None:
    """Round 1's states are those of round 0's policy rolled out on round 1's episodes, each
    labelled by the expert (not the expert's own states)."""
    from policy.imitation import _round_rng, _train_episodes

    out = tmp_path / "d"
    argv = ["train", "imitate", *TINY, "--episodes", "3", "--out", str(out)]
    assert cli_main([*argv, "--rounds", "0"]) == 0
    (tmp_path / "round0.pt").write_bytes((out / "policy.pt").read_bytes())
    assert cli_main([*argv, "--rounds", "1", "--resume"]) == 0
    got = [s for s in load_dataset(out / "dataset.npz") if s.round == 1]
    saved = json.loads((out / "state.json").read_text())["config"]
    cfg = TrainConfig(**{**saved, "n_robots": tuple(saved["n_robots"]), "episode": EpisodeConfig()})
    eps = _train_episodes(cfg, 1)

    def rollout(decider):
        return collect([e[1] for e in eps], [e[2] for e in eps], decider, [e[3] for e in eps],
                       max_samples_per_episode=cfg.max_samples_per_episode, episode_ids=[e[0] for e in eps],
                       rng=_round_rng(cfg.seed, 1, 0)).samples

    want = rollout(PolicyDecider(tmp_path / "round0.pt"))
    assert len(got) == len(want) > 0
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a.x, b.x)
        np.testing.assert_array_equal(a.target, b.target)  # the expert's logits of the policy's state
    expert = rollout(Expert())
    assert len(expert) != len(got) or any(not np.array_equal(a.x, b.x) for a, b in zip(got, expert, strict=True))


def test_a_run_that_recorded_no_thread_count_resumes() -> None:
    """Runs before --threads was recorded resume as they are (at whatever count is given);
    one that recorded it, only at that count."""
    import tempfile

    from policy.imitation import RESUME_FREE, TrainConfig, read_training_state
    from worldsim.errors import InputError

    now = TrainConfig().as_dict()
    old = {k: v for k, v in now.items() if k != "threads"}

    with tempfile.TemporaryDirectory() as d:
        state = {"config": old, "round": 0, "history": [], "best_return": None, "converged": False}
        (Path(d) / "state.json").write_text(json.dumps(state))
        assert read_training_state(Path(d), now, "round", RESUME_FREE) is not None
        (Path(d) / "state.json").write_text(json.dumps({**state, "config": {**old, "threads": 2}}))
        with pytest.raises(InputError, match="threads"):
            read_training_state(Path(d), now, "round", RESUME_FREE)


def test_ablations_and_convergence_stop(tmp_path: Path, capsys) -> None:
    out = tmp_path / "abl"
    args = ["train", "imitate", *TINY, "--rounds", "3", "--tolerance", "1e9", "--no-future-poses",
            "--no-transformer", "--out", str(out)]
    assert cli_main(args) == 0
    assert "converged" in capsys.readouterr().out
    with (out / "train_log.csv").open() as fh:
        assert [r["round"] for r in csv.DictReader(fh)] == ["0", "1"]  # stopped before round 2
    net, cfg, spec, _ = load_checkpoint(out / "policy.pt")
    assert spec["future_poses"] is False and cfg.use_transformer is False and len(net.encoder) == 0
    dec = PolicyDecider(out / "policy.pt")
    assert dec.future_poses is False
    res = run_episode(make_map("random", size=30, seed=1), EpisodeConfig(n_robots=3, max_ticks=40), dec)
    assert res.metrics.decisions > 0


def test_mixture_draws_its_own_stream() -> None:
    class Const:
        def __init__(self, v: float) -> None:
            self.name, self.v = f"c{v}", v

        def scores(self, ctx) -> np.ndarray:
            return np.array([self.v])

    rng = np.random.default_rng(0)
    always = Mixture(Const(1.0), Const(2.0), 1.0, rng)
    never = Mixture(Const(1.0), Const(2.0), 0.0, rng)
    half = Mixture(Const(1.0), Const(2.0), 0.5, np.random.default_rng(1))
    assert always.scores(None)[0] == 2.0 and never.scores(None)[0] == 1.0
    picks = [half.scores(None)[0] for _ in range(400)]
    assert 0.4 < np.mean(np.array(picks) == 2.0) < 0.6


def test_eval_command(trained, tmp_path: Path, capsys) -> None:
    js = tmp_path / "e.json"
    args = ["eval", "--policy", str(trained.checkpoint), "--envs", "random", "--size", "30",
            "--robots", "3", "--episodes", "2", "--max-ticks", "80", "--shield", "--json", str(js)]
    assert cli_main(args) == 0
    text = capsys.readouterr().out
    assert "comm ratio" in text and "mean" in text and "std" in text
    data = json.loads(js.read_text())
    assert data["decider"].endswith(":shield") and len(data["episodes"]) == 2
    assert set(data["summary"]["mean"]) >= {"ticks", "comm_ratio", "coverage", "max_distance", "decisions", "return"}
    assert cli_main(["eval", "--policy", "greedy-conn", "--envs", "test", "--size", "30", "--robots", "3",
                     "--episodes", "1", "--max-ticks", "60"]) == 0
    capsys.readouterr()
    for bad in (["eval", "--policy", "nosuch-baseline"], ["eval", "--policy", "expert", "--episodes", "0"],
                ["eval", "--policy", "expert", "--robots", "1"],  # no follower: the policy never decides
                ["train", "imitate", "--robots", "a,b"], ["train"]):
        with pytest.raises(SystemExit) if bad[-1] == "a,b" else nullcontext():
            assert cli_main(bad) == 2
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1, (bad, err)
    assert cli_main(["eval", "--policy", "expert", "--robots", "65"]) == 2  # it said [1, 64], and 1 is refused
    assert "--robots 65: must be in [2, 64]" in capsys.readouterr().err


def test_eval_takes_the_episode_rules_and_records_them(tmp_path: Path, capsys) -> None:
    js = tmp_path / "e.json"
    assert cli_main(["eval", "--policy", "greedy-conn", "--envs", "test", "--size", "30", "--robots", "3",
                     "--episodes", "1", "--max-ticks", "60", "--pacing", "leader", "--reconnect", "straight",
                     "--json", str(js)]) == 0
    capsys.readouterr()
    ep = json.loads(js.read_text())["episode"]
    assert (ep["pacing"], ep["reconnect"], ep["n_robots"], ep["max_ticks"]) == ("leader", "straight", 3, 60)
    assert cli_main(["eval", "--policy", "greedy-conn", "--episodes", "1", "--json", str(js)]) == 0
    capsys.readouterr()
    ep = json.loads(js.read_text())["episode"]
    assert (ep["pacing"], ep["reconnect"]) == ("all", "walk")


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("envs", "sim_map"), [("random", "random"), ("test", "test:{k}")], ids=["generator", "set"])
def test_every_eval_episode_is_the_sim_run_its_seed_names(tmp_path: Path, capsys, envs, sim_map) -> None:
    """Episode K of `swarm eval --seed S` is `swarm sim --seed S+K` on the same map (map K of a
    set, the generator's map of seed S+K): a reader can replay any row."""
    js = tmp_path / "e.json"
    common = ["--size", "30", "--robots", "3", "--max-ticks", "120"]
    assert cli_main(["eval", "--policy", "greedy-conn", "--envs", envs, "--episodes", "2", "--seed", "7",
                     *common, "--json", str(js)]) == 0
    rows = json.loads(js.read_text())["episodes"]
    for k, row in enumerate(rows):
        out = tmp_path / f"sim{k}.json"
        assert cli_main(["sim", "--map", sim_map.format(k=k), "--seed", str(row["seed"]), "--decider", "greedy-conn",
                         *common, "--json", str(out)]) == 0
        sim = json.loads(out.read_text())["metrics"]
        assert row["seed"] == 7 + k and sim["map"] == row["map"]
        assert (sim["ticks"], sim["decisions"], sim["max_distance"]) == (row["ticks"], row["decisions"], row["max_distance"])
    if envs == "random":
        assert [r["map"] for r in rows] == ["random-30x30-s7", "random-30x30-s8"]
    capsys.readouterr()


def _swarm(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "swarm", *args], cwd=REPO, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def test_cli_help_and_bad_input_subprocess(tmp_path: Path) -> None:
    cases = {
        ("train", "imitate", "--help"): 0,
        ("eval", "--help"): 0,
        ("train", "imitate", "--robots", "0", "--out", str(tmp_path / "x")): 2,
        ("train", "mcts"): 2,
        ("eval", "--policy", str(tmp_path / "missing.pt")): 2,
    }
    procs = {args: _swarm(*args) for args in cases}
    with owned(*procs.values()):
        for args, proc in procs.items():
            out, err = proc.communicate(timeout=60)
            assert proc.returncode == cases[args], (args, out, err)
            if cases[args] == 2:
                assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, (args, err)
            else:
                assert "usage:" in out, args


def test_training_picks_its_best_round_on_validation_maps_never_test_maps() -> None:
    from policy.imitation import TrainConfig, _eval_set

    maps, _, _ = _eval_set(TrainConfig(eval_episodes=3, map_size=30))
    assert [g.name for g in maps] == ["val-000", "val-001", "val-002"]


@pytest.mark.parametrize("robots", [(3, 4, 5, 6, 8), (3, 4), (3,), (3, 4, 5, 6, 8, 10), tuple(range(2, 12))])
def test_every_team_size_is_both_trained_on_and_held_out(robots) -> None:
    """Team sizes cycle over episodes and every 5th episode is held out: with the default
    --robots 3,4,5,6,8 every team of 8 was held out, so imitation never trained on one."""
    from collections import Counter

    from policy.imitation import _train_episodes

    cfg = TrainConfig(n_robots=robots, map_size=16, episodes=len(robots) * 5)
    eps = [e for r in range(2) for e in _train_episodes(cfg, r)]
    trained = Counter(ep.n_robots for _, _, ep, _, held in eps if not held)
    held = Counter(ep.n_robots for _, _, ep, _, held in eps if held)
    assert set(trained) == set(held) == set(robots), (trained, held)
    assert sum(held.values()) * cfg.val_every == len(eps)  # still every 5th episode
    assert set(held.values()) == {2} and set(trained.values()) == {8}  # of each size alike
    if len(robots) % cfg.val_every:  # the rule as it was where it spread over the sizes already
        assert [e[4] for e in eps] == [g % 5 == 4 for g in range(len(eps))]


def test_a_run_begun_before_the_held_out_fix_goes_on_with_its_own_rule(tmp_path: Path, capsys) -> None:
    """A run whose state.json names no held_out_rule was begun holding out every 5th episode
    (every team of 8 here): resumed, it switched silently to today's rule, so its agreement
    column mixed two splits. It keeps its rule and says so; a new run records today's."""
    import json

    from policy.imitation import load_dataset

    five = [*TINY, "--robots", "3,4,5,6,8", "--episodes", "5"]  # the later flag wins
    old, new = tmp_path / "old", tmp_path / "new"
    for out in (old, new):
        assert cli_main(["train", "imitate", *five, "--rounds", "0", "--out", str(out)]) == 0
    state = json.loads((old / "state.json").read_text())
    assert state.pop("held_out_rule") == "per-size"
    (old / "state.json").write_text(json.dumps(state))
    capsys.readouterr()
    assert cli_main(["train", "imitate", *five, "--rounds", "1", "--resume", "--out", str(old)]) == 0
    said = "".join(capsys.readouterr())
    assert "goes on holding out every 5th episode, which is every team of 8, as it began" in said, said
    assert cli_main(["train", "imitate", *five, "--rounds", "1", "--resume", "--out", str(new)]) == 0
    assert "as it began" not in "".join(capsys.readouterr())

    def held(out: Path) -> set[int]:
        return {s.episode for s in load_dataset(out / "dataset.npz") if s.held_out and s.round == 1}

    assert held(old) == {9} and held(new) == {8}  # team of 8 (9 % 5 == 4), and of 6 in turn
    assert json.loads((old / "state.json").read_text())["held_out_rule"] == "every-nth"
    assert json.loads((new / "state.json").read_text())["held_out_rule"] == "per-size"


@pytest.mark.parametrize("state", [
    [], {"config": [], "round": 0, "history": []}, {"config": {}, "round": 0},
    {"config": {}, "round": 0, "history": 5}, {"config": {}, "round": "0", "history": []},
    {"config": {}, "round": True, "history": []}, {"config": {}, "round": 0, "history": [1]},
    {"config": {}, "round": 0, "history": [], "best_return": "high"},
], ids=["list", "config-list", "no-history", "history-int", "round-str", "round-bool", "history-row-int",
        "best-return-str"])
def test_a_damaged_training_state_is_one_line_error(tmp_path: Path, state) -> None:
    from policy.imitation import read_training_state
    from worldsim.errors import InputError

    (tmp_path / "state.json").write_text(json.dumps(state))
    with pytest.raises(InputError, match="unreadable or damaged; start a new run"):
        read_training_state(tmp_path, {}, "round", frozenset())


def test_a_dataset_with_its_tag_and_a_damaged_body_is_one_line_error(tmp_path: Path) -> None:
    from worldsim.errors import InputError

    grid = make_map("random", seed=1, size=30)
    got = collect([grid], [EpisodeConfig(n_robots=3, max_ticks=60)], Expert(), [1], episode_ids=[0])
    path = save_dataset(tmp_path / "d.npz", got.samples)
    with np.load(path) as z:
        d = {k: z[k] for k in z.files}
    for key, bad in (("x", d["x"][:4]), ("k", d["k"] + 1000), ("alive", d["alive"][:1]), ("n", -d["n"])):
        np.savez(tmp_path / "bad.npz", **{**d, key: bad})
        with pytest.raises(InputError, match="is damaged"):
            load_dataset(tmp_path / "bad.npz")
    whole = path.read_bytes()
    for cut in (1000, len(whole) // 2, len(whole) - 10):  # a cut file (a full disk, a copy cut short)
        (tmp_path / "cut.npz").write_bytes(whole[:cut])
        with pytest.raises(InputError, match=r"is not readable|is damaged"):
            load_dataset(tmp_path / "cut.npz")
    with open(tmp_path / "array.npz", "wb") as f:  # one array, no archive (np.save's .npy under that name)
        np.save(f, d["x"])
    with pytest.raises(InputError, match="is not readable"):
        load_dataset(tmp_path / "array.npz")


@pytest.mark.parametrize(("argv", "says"), [
    (["imitate", "--size", "5"], "swarm train imitate: error: train config map_size (--size) must be >= 16, got 5"),
    (["imitate", "--episodes", "0"], "swarm train imitate: error: train config episodes (--episodes) must be in [1, 100000], got 0"),
    # a list of that many episodes was made at once: 350 MB in 30 s and growing, for a typo
    (["imitate", "--episodes", "100000000000"],
     "swarm train imitate: error: train config episodes (--episodes) must be in [1, 100000], got 100000000000"),
    (["imitate", "--eval-episodes", "20000"],
     "swarm train imitate: error: train config eval_episodes (--eval-episodes) must be in [0, 10000], got 20000"),
    (["mcts", "--init", "policy/checkpoints/imitation.pt", "--iterations", "1000000"],
     "swarm train mcts: error: mcts config iterations (--iterations) must be in [0, 10000], got 1000000"),
    (["mcts", "--init", "policy/checkpoints/imitation.pt", "--c-puct", "-1"],
     "swarm train mcts: error: mcts config c_puct (--c-puct) must be finite and >= 0, got -1.0"),
    (["mcts", "--init", "policy/checkpoints/imitation.pt", "--gamma", "2"],
     "swarm train mcts: error: mcts config gamma (--gamma) must be in [0, 1], got 2.0"),
])
def test_a_bad_training_setting_names_its_flag(tmp_path: Path, capsys, monkeypatch, argv, says) -> None:
    monkeypatch.chdir(Path(__file__).resolve().parents[1])
    assert cli_main(["train", *argv, "--out", str(tmp_path / "o")]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [says]
    assert not (tmp_path / "o").exists()


def test_an_out_that_is_a_file_or_a_folder_given_as_a_policy_is_named_so(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    Path("notes.txt").write_text("mine\n")
    assert cli_main(["train", "imitate", *TINY, "--out", "notes.txt"]) == 2
    assert capsys.readouterr().err.strip() == ("swarm train imitate: error: --out 'notes.txt' is a file, not a folder; "
                                               "pass a folder for the run")
    assert Path("notes.txt").read_text() == "mine\n"
    Path("il").mkdir()
    Path("nearest").mkdir()  # a folder named as a baseline does not hide the baseline
    assert cli_main(["sim", "--robots", "2", "--map", "random", "--size", "30", "--decider", "nearest"]) == 0
    capsys.readouterr()
    for spec in ("il", "./il", str(tmp_path / "il")):  # an empty folder: no file to name
        assert cli_main(["eval", "--policy", spec, "--envs", "test", "--robots", "3", "--episodes", "1"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"'{spec}' is a folder with no .pt or .onnx policy file in it" in err[0], err
    (tmp_path / "il" / "policy.pt").write_bytes(b"x")
    (tmp_path / "il" / "notes.txt").write_bytes(b"x")
    for names, pick in ((("policy.pt",), "policy.pt"), (("policy.pt", "best.pt"), "best.pt")):  # best.pt first
        for name in names:
            (tmp_path / "il" / name).write_bytes(b"x")
        assert cli_main(["eval", "--policy", "./il", "--envs", "test", "--robots", "3", "--episodes", "1"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"swarm eval: error: './il' is a folder; pass the .pt or .onnx policy file in it, e.g. il/{pick}"]


def test_eval_interrupted_keeps_the_episodes_it_finished(tmp_path: Path, capsys, monkeypatch) -> None:
    """Ctrl-C during the third episode: the table and --json hold the two done (partial),
    and the command ends with 130."""
    import worldsim.runner as runner

    real, calls = runner.run_episode, [0]

    def third_interrupted(*a, **k):
        calls[0] += 1
        if calls[0] == 3:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(runner, "run_episode", third_interrupted)
    out = tmp_path / "e.json"
    rc = cli_main(["eval", "--policy", "greedy-conn", "--envs", "test", "--size", "30", "--robots", "3",
                   "--episodes", "4", "--max-ticks", "150", "--json", str(out)])
    std = capsys.readouterr()
    assert rc == 130 and std.err.strip().splitlines()[-1] == "swarm eval: interrupted"
    assert "interrupted after 2 of 4" in std.out
    d = json.loads(out.read_text())
    assert d["partial"] is True and len(d["episodes"]) == 2


def test_a_round_of_one_training_state_is_refused_not_logged_as_a_perfect_fit(tmp_path: Path, capsys) -> None:
    """fit leaves a lone state out of its batches, so a round of one state trained nothing
    and logged loss 0 for every epoch (the untrained net's loss was 2e-4 there): a perfect
    imitation it never made. Now fit says NaN for such an epoch and the round is refused."""
    from policy.imitation import Sample, fit
    from policy.network import FollowerNet, NetConfig

    one = Sample(np.zeros((2, 2, 5), np.float32), np.zeros((2, 2, 2), np.uint8), np.ones(2, np.uint8),
                 np.array([0.0, -3.0], np.float32))
    torch.manual_seed(0)
    net = FollowerNet(NetConfig(hidden=8))
    before = {k: v.clone() for k, v in net.state_dict().items()}
    losses = fit(net, [one], epochs=2, batch_size=32, lr=1e-3, rng=np.random.default_rng(0))
    assert len(losses) == 2 and all(math.isnan(v) for v in losses)
    assert all(torch.equal(before[k], v) for k, v in net.state_dict().items())  # nothing was trained
    # one episode of one tick with a team of 2 gives a single labelled state
    out = tmp_path / "one"
    argv = ["train", "imitate", "--robots", "2", "--size", "30", "--episodes", "1", "--max-ticks", "1",
            "--rounds", "0", "--eval-episodes", "0", "--hidden", "16", "--out", str(out)]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["swarm train imitate: error: round 0 collected only 1 training state (episodes too short?); "
                   "raise --episodes or max ticks"], err
    assert not (out / "state.json").exists()


def test_the_last_line_says_when_best_pt_is_the_last_round_for_want_of_an_evaluation(tmp_path: Path) -> None:
    """--eval-episodes 0: the trainers make best.pt the last round's policy; the summary said
    "best: .../best.pt" as if one had been picked."""
    from swarm.commands.train import _best

    assert _best(tmp_path) == "no best.pt: no round was evaluated (--eval-episodes 0)"
    (tmp_path / "best.pt").write_bytes(b"x")
    assert _best(tmp_path) == f"best: {tmp_path / 'best.pt'}"
    assert _best(tmp_path, evaluated=False) == (f"best: {tmp_path / 'best.pt'}, the last one: nothing was evaluated "
                                                "(--eval-episodes 0)")


def test_a_ctrl_c_during_a_rounds_commit_waits_for_it_and_the_run_resumes(tmp_path: Path, capsys, monkeypatch) -> None:
    """A Ctrl-C that landed after policy.pt and before state.json left a folder --resume
    refused for good ("policy.pt is from round 1, the state says 0"). Now the commit holds it."""
    import os
    import signal

    import policy.imitation as im

    write_log = im._write_log

    def interrupted(path, history):  # the signal comes in the middle of round 1's files
        if len(history) == 2:
            os.kill(os.getpid(), signal.SIGINT)
        return write_log(path, history)

    monkeypatch.setattr(im, "_write_log", interrupted)
    out = tmp_path / "run"
    assert cli_main(["train", "imitate", *TINY, "--rounds", "2", "--out", str(out)]) == 130
    said = capsys.readouterr()
    assert "interrupted" in said.err and "round 1:" in said.out  # the round it kept is named
    state = json.loads((out / "state.json").read_text())
    assert state["round"] == 1 and load_checkpoint(out / "policy.pt")[3]["round"] == 1  # round 1 whole
    monkeypatch.setattr(im, "_write_log", write_log)
    assert cli_main(["train", "imitate", *TINY, "--rounds", "2", "--resume", "--out", str(out)]) == 0
    assert "round 2:" in capsys.readouterr().out


def test_a_second_stop_while_a_pool_is_ended_does_not_stop_its_end() -> None:
    """timeout(1) sends SIGTERM to the command and to its group: the second came inside
    Pool.terminate, which it left with the task queue's lock taken, and the join then
    waited for good (swarm bench paper). end_pool holds it until the pool is ended."""
    import os
    import signal

    from worldsim.pools import end_pool, restore_sigterm, sigterm_as_ctrl_c, spawn_pool

    pool = spawn_pool(2)
    before = sigterm_as_ctrl_c()
    real = pool.terminate

    def terminate():
        os.kill(os.getpid(), signal.SIGTERM)  # the second stop, as the pool is being ended
        real()

    pool.terminate = terminate
    try:
        with pytest.raises(KeyboardInterrupt):
            try:  # many small tasks: the pool's task thread waits on a full pipe, as in the bench
                for k, _ in enumerate(pool.imap_unordered(abs, range(200_000), chunksize=1)):
                    if k == 100:
                        os.kill(os.getpid(), signal.SIGTERM)  # the first
            except BaseException:
                end_pool(pool, stopped=True)
                raise
        assert pool._pool and all(p.exitcode is not None for p in pool._pool)  # every worker ended
    finally:
        restore_sigterm(before)


def test_interrupts_held_acts_on_the_signal_after_the_block() -> None:
    import os
    import signal

    from worldsim.pools import interrupts_held

    done = []
    with pytest.raises(KeyboardInterrupt), interrupts_held():
        os.kill(os.getpid(), signal.SIGINT)
        done.append("the rest of the block ran")
    assert done == ["the rest of the block ran"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back
    with interrupts_held():
        pass  # no signal: nothing raised
    # the block fails after a Ctrl-C (a full disk): the stop asked for wins, from the error
    with pytest.raises(KeyboardInterrupt) as got, interrupts_held():
        os.kill(os.getpid(), signal.SIGINT)
        raise OSError(28, "No space left on device")
    assert isinstance(got.value.__cause__, OSError)
    # SIGTERM with its own handler (sigterm_as_ctrl_c, as train mcts sets it) is acted on by it
    from worldsim.pools import restore_sigterm, sigterm_as_ctrl_c

    before = sigterm_as_ctrl_c()
    try:
        with pytest.raises(KeyboardInterrupt), interrupts_held():
            os.kill(os.getpid(), signal.SIGTERM)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        # the stop is under way: a second SIGTERM is let go, not raised again
        assert signal.getsignal(signal.SIGTERM) is not None and signal.getsignal(signal.SIGTERM).__name__ == "_stop_under_way"
        os.kill(os.getpid(), signal.SIGTERM)
    finally:
        restore_sigterm(before)
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_second_sigterm_before_the_pool_is_ended_is_let_go() -> None:
    """The window end_pool cannot close: a second SIGTERM after the first KeyboardInterrupt and
    before end_pool holds signals. It used to raise again there, and the pool was left."""
    import os
    import signal

    from worldsim.pools import end_pool, restore_sigterm, sigterm_as_ctrl_c, spawn_pool

    pool = spawn_pool(2)
    before = sigterm_as_ctrl_c()
    try:
        with pytest.raises(KeyboardInterrupt):
            try:
                for k, _ in enumerate(pool.imap_unordered(abs, range(200_000), chunksize=1)):
                    if k == 100:
                        os.kill(os.getpid(), signal.SIGTERM)
            except BaseException:
                os.kill(os.getpid(), signal.SIGTERM)  # the second, before end_pool
                end_pool(pool, stopped=True)
                raise
        assert pool._pool and all(p.exitcode is not None for p in pool._pool)
    finally:
        restore_sigterm(before)


def test_a_commands_own_pool_handler_does_not_undo_a_stop_under_way() -> None:
    """cli.main takes SIGTERM as Ctrl-C, and bench paper and train mcts ask for it again around
    their pools: their restore put back the raising handler after the first SIGTERM had been
    acted on, so a second one raised again while the stop unwound."""
    import os
    import signal

    from worldsim.pools import interrupts_held, restore_sigterm, sigterm_as_ctrl_c

    outer = sigterm_as_ctrl_c()
    try:
        inner = sigterm_as_ctrl_c()
        assert inner is None  # nothing replaced: nothing to put back
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
        restore_sigterm(inner)
        assert signal.getsignal(signal.SIGTERM).__name__ == "_stop_under_way"
        os.kill(os.getpid(), signal.SIGTERM)  # let go
    finally:
        restore_sigterm(outer)
    # a block that fails with a SIGTERM held: the stop is under way after it too
    outer = sigterm_as_ctrl_c()
    try:
        with pytest.raises(KeyboardInterrupt), interrupts_held():
            os.kill(os.getpid(), signal.SIGTERM)
            raise OSError(28, "No space left on device")
        assert signal.getsignal(signal.SIGTERM).__name__ == "_stop_under_way"
    finally:
        restore_sigterm(outer)


def test_a_sigterm_while_a_pool_starts_is_held_until_it_is_up_then_ends_it(monkeypatch) -> None:
    """SIGTERM taken as Ctrl-C, raised inside Pool() as it started its workers, left a
    half-built pool (a worker printed "EOFError: Ran out of input"); SIGINT was held already."""
    import os
    import signal

    import worldsim.pools as pools

    made = []
    real = pools._QuietSpawn.Pool

    def pool(self, *a, **k):
        os.kill(os.getpid(), signal.SIGTERM)  # while the workers start
        made.append(real(self, *a, **k))
        return made[-1]

    monkeypatch.setattr(pools._QuietSpawn, "Pool", pool)
    outer = pools.sigterm_as_ctrl_c()
    try:
        with pytest.raises(KeyboardInterrupt):
            pools.spawn_pool(2)
        (p,) = made
        assert p._pool and all(w.exitcode is not None for w in p._pool)  # built whole, then ended
        assert signal.getsignal(signal.SIGTERM).__name__ == "_stop_under_way"
    finally:
        pools.restore_sigterm(outer)


def test_threads_beyond_the_host_are_refused(tmp_path: Path, capsys) -> None:
    """``--threads 100000`` crashed (OpenCV could not start its threads: a segfault, 139)."""
    for n in ("0", "100000"):
        assert cli_main(["train", "imitate", *TINY, "--threads", n, "--out", str(tmp_path / "t")]) == 2
        err = capsys.readouterr().err
        assert "(--threads) must be in [1, " in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "t").exists()
