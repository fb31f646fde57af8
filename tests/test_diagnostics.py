"""Encoder diagnostics on synthetic embeddings whose answers are known, and ``vep evaluate``."""

import json

import pytest
import torch

from vep_torchrl.cli import main
from vep_torchrl.diagnostics import (
    cross_task_alignment,
    task_identifiability,
    temporal_smoothness,
    value_probe,
)


def _frames(kind: str, tasks: int = 3, episodes: int = 8, length: int = 40, seed: int = 0) -> dict[str, torch.Tensor]:
    """Episodes whose value climbs 0.05 -> 1; embeddings encode only the value, only the
    task, or nothing (noise)."""
    g = torch.Generator().manual_seed(seed)
    value = torch.linspace(0.05, 1.0, length).repeat(tasks * episodes)
    task = torch.arange(tasks).repeat_interleave(episodes * length)
    episode = torch.arange(tasks * episodes).repeat_interleave(length)
    step = torch.arange(length).repeat(tasks * episodes)
    noise = 0.01 * torch.randn(len(value), 8, generator=g)
    if kind == "value":  # a point on a quarter circle: the angle is the value
        z = torch.stack([torch.cos(value * 1.5), torch.sin(value * 1.5)], 1)
        z = torch.cat([z, torch.zeros(len(z), 6)], 1) + noise
    elif kind == "task":
        z = torch.nn.functional.one_hot(task, 8).float() + noise
    else:
        z = torch.randn(len(value), 8, generator=g)
    return {"z": z, "value": value, "task": task, "episode": episode, "step": step}


def test_the_probe_over_episode_splits_is_the_probe_at_each_split_seed():
    f = _frames("value", episodes=4)
    f["z"] = f["z"] + 0.3 * torch.randn(f["z"].shape, generator=torch.Generator().manual_seed(1))
    probe = value_probe(f["z"], f["value"], f["task"], f["episode"], fit_tasks=[0, 1], seed=5, splits=4)
    each = [value_probe(f["z"], f["value"], f["task"], f["episode"], fit_tasks=[0, 1], seed=s)["r2_fit_tasks"] for s in (5, 6, 7, 8)]
    assert probe["r2_fit_tasks_splits"] == pytest.approx(each, abs=1e-12) and probe["r2_fit_tasks"] == each[0]
    assert len(set(round(r, 9) for r in each)) > 1  # the partitions score other episodes
    assert "r2_fit_tasks_splits" not in value_probe(f["z"], f["value"], f["task"], f["episode"], fit_tasks=[0, 1])


def test_value_only_embeddings_probe_align_and_hide_the_task():
    f = _frames("value")
    probe = value_probe(f["z"], f["value"], f["task"], f["episode"], fit_tasks=[0, 1])
    assert probe["r2_fit_tasks"] > 0.98 and probe["r2_unseen_tasks"] > 0.98
    align = cross_task_alignment(f["z"], f["value"], f["task"])
    assert align["mean_ratio"] < 0.1 and len(align["pairs"]) == 6
    ident = task_identifiability(f["z"], f["task"], f["episode"])
    assert ident["accuracy"] < ident["chance"] + 0.25
    assert temporal_smoothness(f["z"], f["episode"], f["step"])["ratio"] < 0.2


def test_task_only_embeddings_give_the_opposite():
    f = _frames("task")
    probe = value_probe(f["z"], f["value"], f["task"], f["episode"], fit_tasks=[0, 1])
    assert probe["r2_fit_tasks"] < 0.1 and probe["r2_unseen_tasks"] < 0.1
    assert cross_task_alignment(f["z"], f["value"], f["task"])["mean_ratio"] > 0.8
    ident = task_identifiability(f["z"], f["task"], f["episode"])
    assert ident["accuracy"] == 1.0 and ident["chance"] < 0.7


def test_noise_embeddings_are_not_smooth_and_alignment_matches_a_hand_computation():
    f = _frames("noise")
    assert temporal_smoothness(f["z"], f["episode"], f["step"])["ratio"] > 0.8
    # two frames per task, placed by hand: task 0's frames sit next to task 1's frame of equal value
    z = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.9, 0.1], [0.1, 0.9]])
    v = torch.tensor([0.2, 0.8, 0.3, 0.6])
    t = torch.tensor([0, 0, 1, 1])
    pair = cross_task_alignment(z, v, t)["pairs"]["0->1"]
    assert pair["nn_value_error"] == pytest.approx((abs(0.2 - 0.3) + abs(0.8 - 0.6)) / 2)


def test_alignment_of_collapsed_or_hub_embeddings_is_chance_not_better():
    # every frame of task 1 but one sits far away: that one frame, of middling value, is the
    # nearest neighbour of all task-0 frames. Against uniformly drawn task-1 frames this
    # "hub" scored about 0.67 (the median beats a random value); the shuffled baseline says 1.
    g = torch.Generator().manual_seed(0)
    v = torch.rand(2000, generator=g)
    t = torch.arange(2).repeat_interleave(1000)
    z = torch.randn(2000, 4, generator=g) * 1e-3 + torch.tensor([1.0, 0, 0, 0])
    z[1000:] += torch.tensor([0.0, 5.0, 0, 0])
    hub = 1000 + int(torch.argmin((v[1000:] - 0.5).abs()))
    z[hub] = torch.tensor([1.0, 0, 0, 0])
    pair = cross_task_alignment(z, v, t)["pairs"]["0->1"]
    assert pair["nn_value_error"] == pytest.approx(float((v[:1000] - v[hub]).abs().mean()))
    assert pair["ratio"] == pytest.approx(1.0, abs=1e-9)  # one neighbour: shuffling changes nothing
    collapsed = cross_task_alignment(torch.ones(2000, 4) + 1e-6 * torch.randn(2000, 4, generator=g), v, t)
    assert 0.9 < collapsed["mean_ratio"] < 1.1


def test_vep_evaluate_writes_diagnostics_and_a_tsne_map(tmp_path, capsys):
    from vep_torchrl import make_toy_dataset
    from vep_torchrl.models import ConvEncoder, save_encoder

    make_toy_dataset(num_tasks=3, episodes_per_task=4, size=36, path=tmp_path / "toy")
    assert main(["values", str(tmp_path / "toy"), "--gamma", "0.95"]) == 0
    torch.manual_seed(0)
    a = save_encoder(ConvEncoder(1, 36, 16), tmp_path / "a")
    b = save_encoder(ConvEncoder(1, 36, 16), tmp_path / "b")
    out = tmp_path / "diag"
    code = main(["evaluate", str(a), str(tmp_path / "toy"), "--compare", str(b), "--fit-tasks", "toy_0", "toy_1",
                 "--frames-per-task", "150", "--out", str(out)])
    assert code == 0
    report = json.loads((out / "diagnostics.json").read_text())
    assert set(report["encoders"]) == {"a", "b"} and report["fit_tasks"] == ["toy_0", "toy_1"]
    assert report["encoders"]["a"]["frames"] == 3 * 150
    assert (out / "tsne.png").read_bytes()[:4] == b"\x89PNG"
    assert "value probe R²" in capsys.readouterr().out
    assert main(["evaluate", str(a), str(tmp_path / "toy"), "--fit-tasks", "nope", "--out", str(out)]) == 2
    assert "unknown task 'nope'" in capsys.readouterr().err


@pytest.mark.parametrize("encoders, grid", [(2, (1, 2)), (5, (2, 4)), (9, (3, 4))])
def test_the_tsne_figure_wraps_many_encoders_into_rows(tmp_path, encoders, grid):
    import struct

    from vep_torchrl.diagnostics import TSNE_COLUMNS, tsne_map

    frames = _frames("value", tasks=2, episodes=2, length=20)
    maps = {f"vep/seed_{i}": {"z": frames["z"], "task": frames["task"], "value": frames["value"]} for i in range(encoders)}
    tsne_map(maps, ["a", "b"], tmp_path / "tsne.png")
    png = (tmp_path / "tsne.png").read_bytes()
    width, height = struct.unpack(">II", png[16:24])  # the IHDR chunk
    rows, cols = grid
    assert cols <= TSNE_COLUMNS
    # 4.6 x 4.2 inches a map at 110 dpi
    assert (width, height) == (round(4.6 * cols * 110), round(4.2 * rows * 110))


# -- triplet accuracy and the state ceiling ---------------------------------------------------
def test_triplet_accuracy_matches_a_hand_count_and_ties_count_half():
    from vep_torchrl.diagnostics import triplet_accuracy

    g = torch.Generator().manual_seed(0)
    z = torch.randn(50, 4, generator=g)
    triplets = torch.randint(0, 50, (400, 3), generator=g)
    got = triplet_accuracy(z, triplets)
    closer = [(z[a] - z[p]).norm() < (z[a] - z[n]).norm() for a, p, n in triplets.tolist()]
    tie = [a == p == n or (p == n) for a, p, n in triplets.tolist()]
    expect = sum(float(c) if not t else 0.5 for c, t in zip(closer, tie, strict=True)) / len(closer)
    assert got["euclidean"] == pytest.approx(expect)
    zn = torch.nn.functional.normalize(z, dim=1)
    closer_cos = [(zn[a] - zn[p]).norm() < (zn[a] - zn[n]).norm() for a, p, n in triplets.tolist()]
    assert got["cosine"] == pytest.approx(sum(float(c) if not t else 0.5 for c, t in zip(closer_cos, tie, strict=True)) / 400)
    collapsed = triplet_accuracy(torch.ones(50, 4), triplets)
    assert collapsed["euclidean"] == collapsed["cosine"] == 0.5 and collapsed["triplets"] == 400


def test_held_out_triplets_are_value_matched_and_stay_inside_the_rows(tmp_path):
    from vep_torchrl import make_toy_dataset
    from vep_torchrl.diagnostics import held_out_triplets

    ds = make_toy_dataset(num_tasks=2, episodes_per_task=6, size=16, path=tmp_path / "toy").add_values(gamma=0.95)
    rows = torch.nonzero(ds.data["episode"] % 3 == 0).squeeze(1)
    triplets = held_out_triplets(ds, rows, 500, v_thresh=0.1, seed=4)
    assert triplets.shape == (500, 3) and torch.isin(triplets, rows).all()
    v = ds.data["mc_value"][triplets]
    # anchor and positive share a window of width 2 v_thresh; the negative is never 0-valued
    assert ((v[:, 0] - v[:, 1]).abs() <= 0.2 + 1e-6).all() and (v > 0).all()
    assert torch.equal(triplets, held_out_triplets(ds, rows, 500, v_thresh=0.1, seed=4))  # seeded


def _stateful(path, *, state_shows_value: bool):
    """Two tasks whose value (gamma 0.9 to the next reward) a float state shows exactly,
    or a state of noise."""
    from vep_torchrl import OfflineDataset, monte_carlo_values

    g = torch.Generator().manual_seed(1)
    episodes = []
    for t in range(2):
        for _ in range(10):
            reward = (torch.rand(60, generator=g) < 0.08).float()
            reward[-1] = 1.0
            v = monte_carlo_values(reward, torch.arange(60) == 59, gamma=0.9, reset_on_reward=True)
            # task b shows the value mirrored: the same state means another value there, so
            # only trees of the task's own read both (as two games' RAM bytes mean different things)
            state = (v if t == 0 else 1 - v)[:, None] if state_shows_value else torch.rand(60, 1, generator=g)
            episodes.append({"pixels": torch.zeros(60, 1, 36, 36, dtype=torch.uint8), "reward": reward, "task": t,
                             "extra": {"state": torch.cat([state, torch.rand(60, 2, generator=g)], 1)}})
    return OfflineDataset.from_episodes(episodes, tasks=["a", "b"], path=path).add_values(gamma=0.9, reset_on_reward=True)


def test_state_ceiling_reads_a_state_that_shows_the_value_and_not_noise(tmp_path):
    from vep_torchrl.diagnostics import state_ceiling, state_features

    good = _stateful(tmp_path / "good", state_shows_value=True)
    bad = _stateful(tmp_path / "bad", state_shows_value=False)
    for ds in (good, bad):
        data = ds.data
        rows = torch.nonzero(data["mc_value"] > 0).squeeze(1)
        held = data["episode"][rows] % 5 == 0
        features = state_features(data, rows[:3])
        previous = torch.where(data["step"][rows[:3]] > 0, rows[:3] - 1, rows[:3])
        assert torch.equal(features, torch.cat([data["state"][rows[:3]], data["state"][previous]], 1))
        ceiling = state_ceiling(data, rows[~held], rows[held], seed=0)
        assert ceiling["available"] and ceiling["frames_scored"] == int(held.sum()) and ceiling["state_width"] == 3
        assert set(ceiling["r2_per_task"]) == {0, 1}
        if ds is good:
            assert ceiling["r2"] > 0.95 and min(ceiling["r2_per_task"].values()) > 0.95
        else:
            assert ceiling["r2"] < 0.3
    assert state_ceiling(good.data, rows[~held], rows[held], seed=0) == state_ceiling(good.data, rows[~held], rows[held], seed=0)


def test_no_state_means_no_ceiling_and_says_why(tmp_path):
    from vep_torchrl import make_toy_dataset
    from vep_torchrl.diagnostics import ceiling_fraction, state_ceiling

    ds = make_toy_dataset(num_tasks=1, episodes_per_task=3, size=16, path=tmp_path / "toy").add_values(gamma=0.95)
    data = ds.data.exclude("state")
    ceiling = state_ceiling(data, torch.arange(10), torch.arange(10, 20))
    assert ceiling == {"available": False, "reason": ceiling["reason"]} and "no simulator state" in ceiling["reason"]
    assert ceiling_fraction(0.3, ceiling) != ceiling_fraction(0.3, ceiling)  # NaN
    assert ceiling_fraction(0.3, {"available": True, "r2": 0.6}) == pytest.approx(0.5)


def test_vep_evaluate_reports_the_ceiling_and_the_triplet_accuracy(tmp_path, capsys):
    from vep_torchrl.models import ConvEncoder, save_encoder

    _stateful(tmp_path / "ds", state_shows_value=True)
    torch.manual_seed(0)
    a = save_encoder(ConvEncoder(1, 36, 4), tmp_path / "a")
    out = tmp_path / "diag"
    assert main(["evaluate", str(a), str(tmp_path / "ds"), "--frames-per-task", "300", "--triplets", "256", "--out", str(out)]) == 0
    report = json.loads((out / "diagnostics.json").read_text())
    assert report["state_ceiling"]["available"] and report["state_ceiling"]["r2"] > 0.9
    enc = report["encoders"]["a"]
    # all-zero frames: every embedding is the same, so the encoder ties on every triplet
    assert enc["triplet_accuracy"]["euclidean"] == 0.5 and enc["triplet_accuracy"]["triplets"] == 256
    assert enc["value_probe"]["r2_of_ceiling"] == pytest.approx(enc["value_probe"]["r2_fit_tasks"] / report["state_ceiling"]["r2"])
    assert "state ceiling" in capsys.readouterr().out
