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
