"""docs/extending.md's example plugins (examples/extending/): each trains from the command
line a few steps, resumes, and its encoder runs inside an env through FrozenEncoder; the
sampler's draws and the loss's values are checked against independent computations."""

import importlib.util
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from vep_torchrl.cli import main
from vep_torchrl.data import OfflineDataset, make_toy_dataset
from vep_torchrl.data.schema import TASK, VALUE
from vep_torchrl.envs import ToyClimbEnv
from vep_torchrl.models import load_encoder
from vep_torchrl.transforms import encoder_transforms

EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "extending"


def plugin(name: str):
    """The example module, imported as a plugin is (its registrations happen)."""
    spec = importlib.util.spec_from_file_location(f"example_{name}", EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(autouse=True)
def _registries_as_they_were():
    """The examples' methods, encoders and suites stay out of the other tests' registries."""
    from vep_torchrl import suite
    from vep_torchrl.models import ENCODERS
    from vep_torchrl.pretrain import METHODS

    before = dict(METHODS), dict(ENCODERS), dict(suite._SUITES)
    yield
    for registry, saved in zip((METHODS, ENCODERS, suite._SUITES), before, strict=True):
        registry.clear()
        registry.update(saved)


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    path = tmp_path_factory.mktemp("ext") / "toy"
    make_toy_dataset(num_tasks=2, episodes_per_task=8, path=path).add_values(gamma=0.95, reset_on_reward=True)
    return path


def train_resume_and_freeze(toy, run: Path, example: str, *settings: str) -> torch.nn.Module:
    common = ["pretrain", "--plugin", str(EXAMPLES / f"{example}.py"), f"dataset={toy}", f"run_dir={run}", "batch_size=8",
              "checkpoint_every=2", "log_every=2", "encoder.embed_dim=8", *settings]
    assert main([*common, "steps=2"]) == 0
    assert main([*common, "steps=4", "--resume"]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["steps"] == 4
    encoder = load_encoder(run / "encoder")
    env = TransformedEnv(ToyClimbEnv(task=1, size=encoder.image_size), encoder_transforms(run / "encoder"))
    check_env_specs(env)
    assert env.rollout(3)["embedding_stack"].shape == (3, 32)
    return encoder


def test_the_quantile_sampler_draws_what_it_says(toy):
    module = plugin("quantile_sampler")
    data = OfflineDataset.load(toy)
    sampler = module.ValueQuantileSampler(quantiles=4)
    buffer = data.as_replay_buffer(sampler, batch_size=64, generator=torch.Generator().manual_seed(0))
    value, task = buffer.storage.get(slice(None)).get(VALUE).reshape(-1), buffer.storage.get(slice(None)).get(TASK).reshape(-1)
    # the buckets by hand: each task's positive values ranked, cut in 4
    bucket = {}
    for t in task.unique().tolist():
        rows = ((task == t) & (value > 0)).nonzero().squeeze(-1)
        for rank, row in enumerate(rows[value[rows].argsort()].tolist()):
            bucket[row] = rank * 4 // len(rows)
    seen = set()
    for _ in range(50):
        index, info = sampler.sample(buffer.storage, 64)
        assert index.shape == (64, 3) and info["quantile"].shape == (64,)
        for (a, p, n), q in zip(index.tolist(), info["quantile"].tolist(), strict=True):
            assert bucket[a] == bucket[p] == q != bucket[n]  # zero-value rows have no bucket: KeyError
            assert task[a] != task[p]
            seen.add(a)
    assert len(seen) > 0.5 * len(bucket)  # the anchors cover the rewarded frames
    with pytest.raises(ValueError, match=re.escape("sampler.quantiles must be an integer >= 2")):
        module.ValueQuantileSampler(quantiles=1)


def test_the_quantile_sampler_trains_resumes_and_freezes(toy, tmp_path):
    train_resume_and_freeze(toy, tmp_path / "run", "quantile_sampler", "method=vep_quantile", "sampler.quantiles=4")
    recorded = json.loads((tmp_path / "run" / "config.json").read_text())["config"]
    assert recorded["sampler"] == {"quantiles": 4}


def test_the_cosine_loss_is_the_cosine_margin(toy, tmp_path):
    module = plugin("cosine_loss")
    torch.manual_seed(0)
    z = torch.randn(16, 3, 5)
    loss = module.CosineMarginLoss(torch.nn.Identity(), margin=0.3)
    out = loss(TensorDict({"pixels": z}, [16, 3]))
    pos, neg = F.cosine_similarity(z[:, 0], z[:, 1], dim=-1), F.cosine_similarity(z[:, 0], z[:, 2], dim=-1)
    assert torch.allclose(out["loss_cosine"], (0.3 - pos + neg).clamp(min=0).mean())
    assert not out["cos_gap"].requires_grad
    with pytest.raises(ValueError, match=re.escape("loss.margin is a cosine gap")):
        module.CosineMarginLoss(torch.nn.Identity(), margin=3.0)
    train_resume_and_freeze(toy, tmp_path / "run", "cosine_loss", "method=vep_cosine", "loss.margin=0.3")


def test_the_residual_encoder_is_pretrained_saved_and_loaded(toy, tmp_path):
    encoder = train_resume_and_freeze(toy, tmp_path / "run", "residual_encoder", "method=vep",
                                      "encoder.class=ResidualEncoder", "encoder.width=8")
    assert type(encoder).__name__ == "ResidualEncoder" and encoder.config()["width"] == 8


def test_the_climb_suite_collects_pretrains_and_trains(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    suite = ["--plugin", str(EXAMPLES / "climb_suite.py")]
    assert main(["collect", "climb", *suite, "--benchmark", "climb", "--frames", "300"]) == 0
    assert main(["values", "climb", "--gamma", "0.95", "--reset-on-reward"]) == 0
    data = OfflineDataset.load("climb")
    assert data.task_names == ["0", "1"] and data.has_values
    # the goal's reward 1 is the only one, reached by some of the climber's episodes
    rewards = data.as_storage().get(slice(None)).get(("next", "reward")).reshape(-1)
    assert set(np.unique(rewards.numpy()).tolist()) <= {0.0, 1.0} and rewards.sum() > 0
    run = tmp_path / "vep"
    assert main(["pretrain", *suite, "method=vep", "dataset=climb", f"run_dir={run}", "steps=3", "batch_size=8",
                 "encoder.embed_dim=8"]) == 0
    assert main(["train", *suite, "env=climb:2", f"encoder={run / 'encoder'}", "run_dir=ppo", "ppo.total_frames=512",
                 "ppo.frames_per_batch=256", "eval_episodes=1"]) == 0
    metrics = json.loads((tmp_path / "ppo" / "metrics.json").read_text())
    assert metrics["frames"] == 512
    with pytest.raises(ValueError, match=r"climb tasks are \['0', '1', '2'\], got '7'"):
        plugin("climb_suite").task_name("7")


def test_a_sampler_that_breaks_the_contract_is_told_which_part(toy):
    from vep_torchrl.samplers import IndexedSampler

    class Broken(IndexedSampler):
        def __init__(self, out):
            super().__init__()
            self.out = out

        def _build(self, data, storage):
            return len(data)

        def _draw(self, index, batch_size, generator):
            return self.out(batch_size)

    data = OfflineDataset.load(toy)
    rows = lambda b: torch.zeros(b, 3, dtype=torch.long)  # noqa: E731
    for out, error, message in [
        (lambda b: rows(b), TypeError, "Broken._draw (IndexedSampler's contract, docs/extending.md) must return (rows, info)"),
        (lambda b: (rows(b), {}, None), TypeError, "got a tuple of 3"),
        (lambda b: (rows(b).float(), {}), TypeError, "returned rows of dtype torch.float32"),
        (lambda b: (rows(b - 1), {}), ValueError, "returned rows of shape (7, 3) for batch_size 8"),
        (lambda b: (rows(b), {"q": torch.zeros(2)}), ValueError, "returned info['q'] of shape (2,)"),
    ]:
        buffer = data.as_replay_buffer(Broken(out), batch_size=8)
        with pytest.raises(error, match=re.escape(message)):
            buffer.sample()

    class Unfinished(IndexedSampler):
        pass

    with pytest.raises(NotImplementedError, match=re.escape("Unfinished must implement _build(data, storage) -> index")):
        data.as_replay_buffer(Unfinished(), batch_size=8).sample()


def test_a_loss_without_loss_entries_is_told_the_contract(toy, tmp_path):
    from vep_torchrl.losses import EmbeddingLoss
    from vep_torchrl.pretrain import Method, PretrainConfig, Pretrainer, register_method
    from vep_torchrl.samplers import ValueTripletSampler

    class Forgetful(EmbeddingLoss):
        def forward(self, tensordict):
            return TensorDict({"distance": self.embed(tensordict, 3).sum()}, [])

    register_method(Method("forgetful", ValueTripletSampler, Forgetful, {"v_thresh": 0.1}, {}, True), replace=True)
    config = PretrainConfig.from_dict({"method": "forgetful", "dataset": str(toy), "run_dir": str(tmp_path / "run"),
                                       "steps": 2, "batch_size": 8, "encoder": {"embed_dim": 8}})
    with pytest.raises(TypeError, match=re.escape("Forgetful.forward must return a TensorDict whose loss_* entries sum to "
                                                  "the objective (EmbeddingLoss's contract, docs/extending.md); got "
                                                  "entries ['distance']")):
        Pretrainer(config).run()
