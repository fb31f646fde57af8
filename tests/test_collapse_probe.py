"""Collapse detection, the online value probe and the held-out split they rely on.

The pretraining runs use 36x36 synthetic frames and a 16-d ConvEncoder so that each takes a
few seconds on two CPU cores.
"""

from __future__ import annotations

import json
import warnings

import pytest
import torch
from torchrl.data import RandomSampler

from vep_torchrl import OfflineDataset, TimeContrastiveSampler, ValueTripletSampler, make_toy_dataset
from vep_torchrl.pretrain import PretrainConfig, Pretrainer
from vep_torchrl.pretrain.collapse import CollapseMonitor, CollapseWarning, embedding_spread
from vep_torchrl.pretrain.probe import OnlineProbe
from vep_torchrl.samplers import FrameStackSampler
from vep_torchrl.samplers.subset import SubsetSampler

SIZE = 36


def _unrelated_frames(path, tasks: int = 2, episodes: int = 10, length: int = 60, seed: int = 0) -> OfflineDataset:
    """Frames whose content says nothing about their value: a square sweeping across the
    frame at a random phase (temporal structure for TCN), on a per-task background, with
    rewards at random steps (each frame's value is the discounted time to the next one)."""
    g = torch.Generator().manual_seed(seed)
    episodes_ = []
    for t in range(tasks):
        for _ in range(episodes):
            phase = int(torch.randint(0, 24, (1,), generator=g))
            x = 5 + (torch.arange(length) + phase) % 24
            pixels = torch.full((length, 1, SIZE, SIZE), 20 + 160 * t, dtype=torch.uint8)
            for k in range(length):
                pixels[k, 0, 14:20, x[k] - 3 : x[k] + 3] = 230
            reward = (torch.rand(length, generator=g) < 0.15).float()
            reward[-1] = 1.0
            episodes_.append({"pixels": pixels, "reward": reward, "task": t})
    ds = OfflineDataset.from_episodes(episodes_, tasks=[f"t{t}" for t in range(tasks)], path=path)
    return ds.add_values(gamma=0.95, reset_on_reward=True)


def _config(dataset, run_dir, method, **extra) -> PretrainConfig:
    spec = {"dataset": str(dataset), "run_dir": str(run_dir), "method": method, "steps": 300, "batch_size": 32,
            "checkpoint_every": 1000, "threads": 1, "encoder": {"class": "ConvEncoder", "embed_dim": 16}, **extra}
    return PretrainConfig.from_dict({**PretrainConfig().to_dict(), **spec})


@pytest.fixture(scope="module")
def unrelated(tmp_path_factory):
    return _unrelated_frames(tmp_path_factory.mktemp("data") / "unrelated").path


# -- the monitor on embeddings whose spread is known ---------------------------------------
def test_spread_figures_match_a_direct_computation():
    z = torch.tensor([[0.0, 0.0], [3.0, 4.0], [0.0, 2.0]])
    f = embedding_spread(z)
    assert f["pairwise_distance"] == pytest.approx((5.0 + 2.0 + (9 + 4) ** 0.5) / 3)
    assert f["embedding_std"] == pytest.approx(float(z.double().std(0).mean()))
    with pytest.raises(ValueError, match="at least two"):
        embedding_spread(z[:1])


def test_monitor_fires_once_after_patience_consecutive_low_measurements():
    g = torch.Generator().manual_seed(0)
    base = torch.randn(64, 8, generator=g)
    m = CollapseMonitor(min_spread=0.2, patience=3)
    m.set_reference(base)
    scales = [1.0, 0.5, 0.1, 0.1, 1.0, 0.1, 0.1, 0.1, 0.01]  # the streak at steps 30-40 is broken at 50
    steps = [10 * (i + 1) for i in range(len(scales))]
    fired = []
    for step, scale in zip(steps, scales, strict=True):
        before = m.collapsed
        figures = m.update(step, base * scale)
        assert figures["spread_ratio"] == pytest.approx(scale)
        assert figures["direction_ratio"] == pytest.approx(1.0)  # scaling keeps directions
        if m.collapsed and not before:
            fired.append(step)
    assert fired == [80] and m.collapsed_at == 80
    assert "collapsed at step 80" in m.message({"loss": 1.0})
    state = m.state_dict()
    other = CollapseMonitor(0.2, 3)
    other.load_state_dict(json.loads(json.dumps(state)))
    assert other.state_dict() == state


def test_monitor_sees_directions_collapse_while_norms_spread():
    g = torch.Generator().manual_seed(1)
    m = CollapseMonitor(min_spread=0.2, patience=1)
    m.set_reference(torch.randn(64, 8, generator=g))
    one_way = torch.rand(64, 1, generator=g) * 10 * torch.tensor([1.0] + [0.0] * 7)  # every point on one ray
    figures = m.update(1, one_way + 1e-4 * torch.randn(64, 8, generator=g))
    assert figures["spread_ratio"] > 0.2 and figures["direction_ratio"] < 0.01
    assert m.collapsed


def test_bad_collapse_settings_are_refused(unrelated, tmp_path):
    with pytest.raises(ValueError, match="on_collapse must be 'warn' or 'stop'"):
        _config(unrelated, tmp_path / "r", "vep", on_collapse="halt")
    with pytest.raises(ValueError, match="collapse_spread must lie in"):
        CollapseMonitor(min_spread=1.5)


# -- the monitor inside pretraining --------------------------------------------------------
# Eq. 1 as written (squared Euclidean, margin 1), positives from the other task and
# negatives from the anchor's: the frames show the task but not the value, so the only
# way to pull cross-task positives together is to drop everything (at this learning rate
# within 60 steps). TCN on the same frames and settings learns their temporal structure.
LITERAL = {"sampler": {"positive_task": "other", "negative_task": "same"},
           "optimizer": {"name": "adam", "lr": 1e-2, "betas": [0.5, 0.999]}}


def test_vep_on_frames_unrelated_to_values_collapses_and_is_told(unrelated, tmp_path):
    with pytest.warns(CollapseWarning, match=r"pretraining collapsed at step \d+: .* what they were at step 0"):
        summary = Pretrainer(_config(unrelated, tmp_path / "vep_eq1", "vep_eq1", **LITERAL)).run()
    collapse = summary["collapse"]
    assert collapse["collapsed"] and min(collapse["figures"]["spread_ratio"], collapse["figures"]["direction_ratio"]) < 0.2
    assert summary["steps"] == 300 and summary["stopped"] is None  # warn: the run goes on
    assert json.loads((tmp_path / "vep_eq1" / "summary.json").read_text())["collapse"]["step"] == collapse["step"]

    with pytest.warns(CollapseWarning):
        stopped = Pretrainer(_config(unrelated, tmp_path / "stop", "vep_eq1", on_collapse="stop", **LITERAL)).run()
    assert stopped["stopped"] == "collapse" and stopped["steps"] == collapse["step"]  # the same run, cut short
    weights = (tmp_path / "stop" / "encoder" / "encoder.safetensors").read_bytes()
    # resuming a run that stopped on its collapse does not train it further
    again = Pretrainer(_config(unrelated, tmp_path / "stop", "vep_eq1", on_collapse="stop", **LITERAL), resume=True).run()
    assert again == json.loads(json.dumps(stopped))
    assert (tmp_path / "stop" / "encoder" / "encoder.safetensors").read_bytes() == weights
    with pytest.raises(ValueError, match="--resume: on_collapse was 'stop'"):
        Pretrainer(_config(unrelated, tmp_path / "stop", "vep_eq1", on_collapse="warn", **LITERAL), resume=True)


def test_tcn_on_the_same_frames_is_healthy(unrelated, tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error", CollapseWarning)
        summary = Pretrainer(_config(unrelated, tmp_path / "tcn", "tcn", optimizer=LITERAL["optimizer"])).run()
    assert not summary["collapse"]["collapsed"] and summary["final"]["spread_ratio"] > 1.0


# -- the held-out split -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    ds = make_toy_dataset(num_tasks=2, episodes_per_task=6, max_steps=40, track=8, size=SIZE, seed=0,
                          path=tmp_path_factory.mktemp("data") / "toy")
    return ds.add_values(0.95, reset_on_reward=True)


@pytest.mark.parametrize("make", [lambda: ValueTripletSampler(0.1), lambda: TimeContrastiveSampler(2), RandomSampler,
                                  lambda: FrameStackSampler(TimeContrastiveSampler(2), 3)])
def test_subset_sampler_never_draws_held_out_rows(toy, make):
    data = toy.data
    held = torch.isin(data["episode"], torch.unique(data["episode"])[::3])
    rows = (~held).nonzero().squeeze(1)
    inner = make()
    stacked = isinstance(inner, FrameStackSampler)
    sampler = FrameStackSampler(SubsetSampler(inner.sampler, rows), 3) if stacked else SubsetSampler(inner, rows)
    rb = toy.as_replay_buffer(sampler, batch_size=64, generator=torch.Generator().manual_seed(0))
    drawn = torch.cat([rb.sample(return_info=True)[1]["index"].reshape(-1) for _ in range(200)])
    assert not held[drawn].any()
    assert torch.isin(rows, drawn).float().mean() > 0.5  # and the kept rows are drawn
    if isinstance(inner, (ValueTripletSampler, TimeContrastiveSampler)):
        # the wrapped sampler's rules hold in storage rows: TCN's positives within 2 steps, same episode
        batch = rb.sample()
        if isinstance(inner, TimeContrastiveSampler):
            assert (batch["episode"][:, 0] == batch["episode"][:, 1]).all()
            assert ((batch["step"][:, 0] - batch["step"][:, 1]).abs() <= 2).all()
        else:
            g = batch["g"][:, 0]
            assert ((batch["mc_value"][:, :2] - g[:, None]).abs() <= 0.1 + 1e-6).all()
    assert sampler.state_dict() == (inner.sampler if stacked else inner).state_dict()


def test_subset_sampler_rejects_bad_rows():
    with pytest.raises(ValueError, match="at least one row"):
        SubsetSampler(RandomSampler(), [])
    with pytest.raises(ValueError, match="increasing"):
        SubsetSampler(RandomSampler(), [3, 1])


# -- the online probe --------------------------------------------------------------------------
class _Brightness(torch.nn.Module):
    """A fixed "encoder" placing a frame on a quarter circle by its centre's brightness (the
    value, in the frames of ``_value_shown``); it ignores the corner that names the task."""

    in_channels, embed_dim = 1, 2

    def forward(self, pixels):
        angle = pixels[..., 0, 4, 4].float() / 255 * 1.5
        return torch.stack([torch.cos(angle), torch.sin(angle)], -1)


class _Noise(_Brightness):
    def forward(self, pixels):
        g = torch.Generator().manual_seed(int(pixels.sum()) % 10_000)
        return torch.randn(pixels.shape[0], 2, generator=g)


def _value_shown(path, unseen: bool = False) -> OfflineDataset:
    """Episodes whose frames are painted with their value (segment values, gamma 0.9), the
    task marked in a corner pixel."""
    g = torch.Generator().manual_seed(3 if unseen else 2)
    episodes = []
    for t in range(2):
        for _ in range(8):
            reward = (torch.rand(50, generator=g) < 0.1).float()
            reward[-1] = 1.0
            from vep_torchrl import monte_carlo_values

            v = monte_carlo_values(reward, torch.arange(50) == 49, gamma=0.9, reset_on_reward=True)
            pixels = (v * 200 + 20).round().to(torch.uint8)[:, None, None, None].expand(50, 1, 8, 8).contiguous()
            pixels[:, 0, 0, 0] = 255 * t
            episodes.append({"pixels": pixels, "reward": reward, "task": t})
    ds = OfflineDataset.from_episodes(episodes, tasks=["a", "b"] if not unseen else ["c", "d"], path=path)
    return ds.add_values(gamma=0.9, reset_on_reward=True)


def test_online_probe_reads_value_from_an_encoder_that_shows_it(tmp_path):
    ds, unseen = _value_shown(tmp_path / "ds"), _value_shown(tmp_path / "unseen", unseen=True)
    probe = OnlineProbe(ds, held_out=0.5, frames_per_task=200, seed=0, unseen=unseen)
    held = ~torch.isin(torch.arange(len(ds)), probe.train_rows)
    assert torch.isin(probe.rows, held.nonzero().squeeze(1)).all()  # measured on held-out episodes only
    assert (ds.data["mc_value"][probe.rows] > 0).all()
    good, bad = probe(_Brightness()), probe(_Noise())
    assert good["probe_r2"] > 0.95 and good["probe_nn_ratio"] < 0.3 and good["probe_nn_ratio_unseen"] < 0.3
    assert good["probe_r2_unseen"] > 0.95
    assert bad["probe_r2"] < 0.1 and 0.8 < bad["probe_nn_ratio"] < 1.2
    assert probe(_Brightness()) == good  # the same frames every time
    # a probe fit on the unseen tasks' own episodes, scored on their others
    assert good["probe_r2_unseen_own"] > 0.95 and bad["probe_r2_unseen_own"] < 0.1
    assert "probe_state_ceiling_unseen" not in good  # the unseen data records no state


def test_online_probe_scores_the_unseen_ceiling_on_the_frames_of_its_own_probe(tmp_path, monkeypatch):
    from test_diagnostics import _stateful
    from vep_torchrl.diagnostics import probe_split
    from vep_torchrl.pretrain import probe as probe_module

    calls = []
    real = probe_module.state_ceiling
    monkeypatch.setattr(probe_module, "state_ceiling", lambda data, fit, scored, **kw: calls.append((fit, scored)) or real(data, fit, scored, **kw))
    ds, unseen = _stateful(tmp_path / "ds", state_shows_value=True), _stateful(tmp_path / "unseen", state_shows_value=True)
    probe = OnlineProbe(ds, held_out=0.3, frames_per_task=200, seed=0, unseen=unseen)
    out = probe(_Brightness())
    assert out["probe_state_ceiling_unseen"] > 0.9 and out["probe_state_ceiling"] > 0.9
    assert out["probe_r2_unseen_own_of_ceiling"] == pytest.approx(out["probe_r2_unseen_own"] / out["probe_state_ceiling_unseen"])
    assert len(calls) == 2
    fit, scored = calls[0]  # the unseen ceiling is fitted first, when the unseen frames are measured
    u = unseen.data
    rows = probe.unseen_rows
    _, own_scored = probe_split(u["task"][rows], u["episode"][rows], [0, 1], seed=0)
    assert torch.equal(scored, rows[own_scored])  # the trees score exactly the frames the own-episode probe scores
    assert not torch.isin(u["episode"][fit], u["episode"][scored]).any() and (u["mc_value"][fit] > 0).all()
    OnlineProbe(ds, held_out=0.3, frames_per_task=200, seed=0, unseen=unseen)(_Brightness())
    assert len(calls) == 2  # a second probe on the same frames reuses both fitted ceilings


def test_online_probe_errors(tmp_path):
    plain = make_toy_dataset(num_tasks=1, episodes_per_task=2, max_steps=20, track=8, size=SIZE, path=tmp_path / "p")
    with pytest.raises(ValueError, match="has none: add values"):
        OnlineProbe(plain)
    with pytest.raises(ValueError, match=r"probe.held_out .* in \(0, 1\)"):
        OnlineProbe(plain.add_values(0.95), held_out=1.0)


def test_pretraining_with_the_probe_logs_a_curve_and_never_trains_on_held_out_episodes(toy, tmp_path):
    config = _config(toy.path, tmp_path / "run", "vep", steps=40, log_every=10, optimizer={"lr": 1e-3},
                     probe={"every": 20, "held_out": 0.3})
    for trainer in (Pretrainer(config), Pretrainer(_config(toy.path, tmp_path / "s", "vep", frame_stack=2, probe=config.probe))):
        held = ~torch.isin(torch.arange(len(toy)), trainer.probe.train_rows)
        drawn = torch.cat([trainer.buffer.sample(return_info=True)[1]["index"].reshape(-1) for _ in range(50)])
        assert not held[drawn].any()  # frame stacks too: they never reach into a held-out episode
    summary = Pretrainer(_config(toy.path, tmp_path / "run2", "vep", steps=40, log_every=10, optimizer={"lr": 1e-3},
                                 probe={"every": 20, "held_out": 0.3})).run()
    curve = summary["probe"]["curve"]
    assert [p["step"] for p in curve] == [0, 20, 40]
    assert summary["probe"]["best"] == max(curve, key=lambda p: p["probe_r2"])
    assert summary["probe"]["held_out_episodes"] == 4  # 30% of each task's 6 episodes, rounded: 2 + 2
    with pytest.raises(ValueError, match=r"unknown probe setting\(s\) \['evry'\]"):
        _config(toy.path, tmp_path / "r", "vep", probe={"evry": 5})


# -- real frames -----------------------------------------------------------------------------
def test_default_vep_on_real_atari_frames_does_not_collapse(tmp_path):
    """A regression guard on real frames (the toy task's frames draw their progress, Atari's
    do not): the default method, a short run on a few thousand frames of two shooters."""
    from vep_torchrl.collect import collect_atari

    collect_atari(str(tmp_path / "atari"), ["SpaceInvaders", "DemonAttack"], 2500, num_envs=4, seed=0)
    OfflineDataset.load(tmp_path / "atari").add_values(gamma=0.95, reset_on_reward=True)
    # the shipped optimiser (PretrainConfig's: Adam 1e-3, betas 0.9, 0.999), not one of the test's own
    config = _config(tmp_path / "atari", tmp_path / "run", "vep", steps=200, encoder={"class": "ConvEncoder", "embed_dim": 64},
                     optimizer=PretrainConfig().optimizer)
    with warnings.catch_warnings():
        warnings.simplefilter("error", CollapseWarning)
        summary = Pretrainer(config).run()
    assert not summary["collapse"]["collapsed"]
    assert summary["final"]["direction_ratio"] > 0.2 and summary["final"]["spread_ratio"] > 0.2
