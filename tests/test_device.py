"""Devices, mixed precision, checkpoints across devices and experiment trackers (docs/devices.md).

Everything but the ``gpu`` tests runs on the CPU in a few seconds (36x36 toy frames, a
handful of steps). The ``gpu`` tests run where torch sees a CUDA GPU and are skipped
elsewhere (``pytest -m gpu`` selects them).
"""

from __future__ import annotations

import importlib.util
import json
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from vep_torchrl import make_toy_dataset
from vep_torchrl.cli import main
from vep_torchrl.collect.policies import BehaviourPolicy, _Agent, make_policy
from vep_torchrl.devices import (
    DEVICE_FORMS,
    cuda_rng_state,
    resolve_amp,
    resolve_device,
    restore_cuda_rng_state,
)
from vep_torchrl.models import save_encoder
from vep_torchrl.models.checkpoint import load_encoder
from vep_torchrl.models.encoders import ConvEncoder
from vep_torchrl.pretrain import PretrainConfig, Pretrainer
from vep_torchrl.pretrain.collapse import embedding_spread
from vep_torchrl.rl import PPO, PPOConfig, TrainConfig
from vep_torchrl.runs import flat_settings, load_state, make_logger

SIZE = 36
cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "toy"
    ds = make_toy_dataset(num_tasks=2, episodes_per_task=4, max_steps=40, track=8, size=SIZE, seed=0, path=path)
    ds.add_values(0.95, reset_on_reward=True)
    return path


def _pretrain(toy: Path, run_dir: Path, *extra: str, steps: int = 4) -> list[str]:
    return ["pretrain", f"dataset={toy}", f"run_dir={run_dir}", f"steps={steps}", "checkpoint_every=2", "log_every=1",
            "batch_size=8", "threads=1", "seed=3", *extra]


def _no_cuda(monkeypatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


def _as_if_written_on_cuda(file: Path) -> None:
    """Rewrite a ``torch.save`` file so that its tensors say they were saved from ``cuda:0``,
    as a GPU run's checkpoint does (the storages' location tag in the pickle)."""
    with zipfile.ZipFile(file) as z:
        entries = {name: z.read(name) for name in z.namelist()}
    pickle_name = next(name for name in entries if name.endswith("data.pkl"))
    tagged = entries[pickle_name].replace(b"X\x03\x00\x00\x00cpu", b"X\x06\x00\x00\x00cuda:0")
    assert tagged != entries[pickle_name], "no CPU storage found to retag"
    entries[pickle_name] = tagged
    with zipfile.ZipFile(file, "w", zipfile.ZIP_STORED) as z:
        for name, data in entries.items():
            z.writestr(name, data)


class _NoFloat64(torch.Tensor):
    """A tensor on a device without float64, as MPS is: converting it to float64 there raises
    MPS's error; moving it to the CPU (``.cpu()``, ``.to("cpu", ...)``) gives a plain tensor."""

    @classmethod
    def __torch_function__(cls, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        values = [*args[1:], *kwargs.values()]
        to_cpu = func is torch.Tensor.cpu or (func is torch.Tensor.to and any(str(v) == "cpu" for v in values))
        if func is torch.Tensor.double or (func is torch.Tensor.to and torch.float64 in values and not to_cpu):
            raise TypeError("Cannot convert a MPS Tensor to float64 dtype as the MPS framework doesn't support float64.")
        out = super().__torch_function__(func, types, args, kwargs)
        return out.as_subclass(torch.Tensor) if to_cpu else out


# -- resolution -------------------------------------------------------------------------------
def test_auto_is_cuda_when_present_else_cpu_and_cuda_means_the_local_gpu(monkeypatch):
    _no_cuda(monkeypatch)
    assert resolve_device("auto") == torch.device("cpu") and resolve_device("cpu") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert resolve_device("auto") == torch.device("cuda", 0)
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    monkeypatch.setenv("LOCAL_RANK", "1")  # torchrun's second process on the node
    assert resolve_device("cuda") == torch.device("cuda", 1)
    with pytest.raises(ValueError, match=re.escape("device=cuda:2 names GPU 2, and this machine has 2 (cuda:0 to cuda:1).")):
        resolve_device("cuda:2")


@pytest.mark.parametrize("spec", ["gpu", "CUDA", "cuda:", "cuda:x", "cuda0", "", 0, None])
def test_a_bad_device_names_the_key_and_the_allowed_forms(spec):
    with pytest.raises(ValueError, match=re.escape(f"device must be one of {DEVICE_FORMS}, got {spec!r}.")):
        resolve_device(spec)


def test_a_device_the_machine_lacks_is_an_error_not_a_fallback(monkeypatch):
    _no_cuda(monkeypatch)
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: False)
    with pytest.raises(ValueError, match=r"^device=cuda:0, and torch sees no CUDA GPU here .*: use device=cpu or device=auto"):
        resolve_device("cuda:0")
    with pytest.raises(ValueError, match=r"^--device=mps, and this machine has no usable MPS device"):
        resolve_device("mps", "--device")


def test_amp_settings():
    cpu = torch.device("cpu")
    assert resolve_amp("off", cpu) is None and resolve_amp("bf16", cpu) is torch.bfloat16
    assert resolve_amp(False, cpu) is None  # YAML's bare `amp: off`
    with pytest.raises(ValueError, match=re.escape("amp must be one of off, bf16, fp16 (mixed precision), got True.")):
        resolve_amp(True, cpu)
    with pytest.raises(ValueError, match=re.escape("amp=fp16 (float16 with a gradient scaler) runs on CUDA GPUs only, and the "
                                                   "device is cpu: use amp=bf16 or amp=off there.")):
        resolve_amp("fp16", cpu)
    with pytest.raises(ValueError, match=re.escape("amp must be one of off, bf16, fp16 (mixed precision), got 'fp32'.")):
        resolve_amp("fp32", cpu)


# -- the config keys --------------------------------------------------------------------------
@pytest.mark.parametrize("cls", [PretrainConfig, TrainConfig])
def test_device_and_amp_are_config_keys(cls):
    extra = ["env=toy:2"] if cls is TrainConfig else []
    config = cls.load(None, [*extra, "device=cpu", "amp=bf16"])
    assert (config.device, config.amp) == ("cpu", "bf16")
    assert (cls().device, cls().amp) == ("auto", "off")
    assert cls.load(None, [*extra, "amp=off"]).amp is False  # YAML 1.1's off, which means off
    with pytest.raises(ValueError, match=re.escape(f"device must be one of {DEVICE_FORMS}, got 'gpu'.")):
        cls.load(None, [*extra, "device=gpu"])
    with pytest.raises(ValueError, match=re.escape("amp must be one of off, bf16, fp16")):
        cls.load(None, [*extra, "amp=half"])


def test_commands_refuse_a_missing_device_before_running(toy, tmp_path, monkeypatch, capsys):
    _no_cuda(monkeypatch)
    run_dir = tmp_path / "run"
    assert main(_pretrain(toy, run_dir, "device=cuda")) == 2
    assert "device=cuda, and torch sees no CUDA GPU here" in capsys.readouterr().err
    assert not run_dir.exists()
    assert main(_pretrain(toy, run_dir, "device=cpu", "amp=fp16")) == 2
    assert "amp=fp16 (float16 with a gradient scaler) runs on CUDA GPUs only" in capsys.readouterr().err
    assert main(["evaluate", str(tmp_path / "enc"), str(toy), "--device", "gpu"]) == 2
    assert f"--device must be one of {DEVICE_FORMS}, got 'gpu'." in capsys.readouterr().err
    with pytest.raises(ValueError, match=re.escape(f"a trained agent's device must be one of {DEVICE_FORMS}, got 'gpu'.")):
        make_policy({"kind": "epsilon_greedy", "run": str(tmp_path / "agent"), "device": "gpu"}, 1, np.random.default_rng(0))


@pytest.mark.parametrize(("device", "message"), [
    ("mps", "device=mps under torchrun (2 processes): torch.distributed has no backend for MPS tensors"),
    ("cuda:1", "device=cuda:1 under torchrun puts the 2 processes of this node on one GPU, which NCCL refuses: use device=cuda"),
])
def test_ddp_refuses_a_device_its_process_group_cannot_reduce_on(toy, tmp_path, monkeypatch, device, message):
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    for key, value in {"WORLD_SIZE": "2", "LOCAL_WORLD_SIZE": "2", "RANK": "0", "LOCAL_RANK": "0"}.items():
        monkeypatch.setenv(key, value)
    with pytest.raises(ValueError, match=re.escape(message)):
        Pretrainer(PretrainConfig.load(None, _pretrain(toy, tmp_path / "run", f"device={device}")[1:]))
    assert not (tmp_path / "run").exists()


def test_worker_processes_are_refused_with_a_gpu():
    config = PPOConfig(num_envs=2, frames_per_batch=32, collector_workers=2)
    with pytest.raises(ValueError, match=re.escape("ppo.collector_workers=2 acts in worker processes on the CPU, and the device "
                                                   "is cuda: use ppo.collector_workers=0")):
        PPO(lambda n: None, ConvEncoder(1, SIZE, 8), config, device="cuda")


# -- pretraining on the CPU with bf16, exact resume, checkpoints across devices ------------------
def test_bf16_pretraining_is_finite_resumes_exactly_and_loads_a_gpu_checkpoint(toy, tmp_path):
    bf16 = ("device=cpu", "amp=bf16")
    assert main(_pretrain(toy, tmp_path / "whole", *bf16)) == 0
    summary = json.loads((tmp_path / "whole" / "summary.json").read_text())
    assert summary["steps"] == 4 and np.isfinite(summary["final"]["loss"])
    # autocast is in effect: full precision gives other losses
    assert main(_pretrain(toy, tmp_path / "fp32", "device=cpu", "amp=off")) == 0
    assert json.loads((tmp_path / "fp32" / "summary.json").read_text())["final"]["loss"] != summary["final"]["loss"]

    # interrupted at step 2, its checkpoint as a GPU machine writes it, resumed on the CPU
    assert main(_pretrain(toy, tmp_path / "resumed", *bf16, steps=2)) == 0
    state = tmp_path / "resumed" / "checkpoints" / "step_00000002" / "trainer_rank0.pt"
    _as_if_written_on_cuda(state)
    if not torch.cuda.is_available():  # what torch.load alone does with it here
        with pytest.raises(RuntimeError, match=re.escape("on a CUDA device but torch.cuda.is_available() is False")):
            torch.load(state, weights_only=True)
    assert load_state(state)["model"]
    assert main([*_pretrain(toy, tmp_path / "resumed", *bf16), "--resume"]) == 0
    whole = load_file(str(tmp_path / "whole" / "encoder" / "encoder.safetensors"))
    resumed = load_file(str(tmp_path / "resumed" / "encoder" / "encoder.safetensors"))
    assert whole.keys() == resumed.keys() and all(torch.equal(whole[k], resumed[k]) for k in whole)
    loss = [(tmp_path / run / "logs" / "scalars" / "loss.csv").read_text().splitlines() for run in ("whole", "resumed")]
    assert loss[0] == loss[1][-4:]  # steps 1-4, the resumed run's 3 and 4 after its first 1 and 2

    # the run's settings attached to its CSV log, one dotted key each
    hparams = (tmp_path / "whole" / "logs" / "texts" / "hparams0.txt").read_text().splitlines()
    for line in ("amp: bf16", "device: cpu", "optimizer.lr: 0.001", "optimizer.betas: [0.9, 0.999]", "steps: 4",
                 "encoder.class: ConvEncoder", "sampler: {}"):
        assert line in hparams


def test_an_encoder_loads_onto_the_device_asked_for(tmp_path):
    torch.manual_seed(0)
    saved = ConvEncoder(1, SIZE, 8)
    path = save_encoder(saved, tmp_path / "enc")
    on_meta = load_encoder(path, map_location="meta")  # a device other than the one it was saved from
    assert {p.device for p in on_meta.parameters()} == {torch.device("meta")}
    back = load_encoder(path, map_location=torch.device("cpu"))
    assert all(torch.equal(a, b) for a, b in zip(saved.state_dict().values(), back.state_dict().values(), strict=True))


def test_a_gpu_trained_agent_resumes_and_acts_on_the_cpu(tmp_path, capsys):
    run = tmp_path / "run"
    argv = ["train", "env=toy:2", f"run_dir={run}", "encoder=e2e", "encoder_arch.embed_dim=8", "ppo.num_envs=2",
            "ppo.frames_per_batch=32", "ppo.minibatch=32", "ppo.epochs=1", "eval_episodes=0", "device=cpu", "amp=bf16",
            "threads=1"]
    assert main([*argv, "ppo.total_frames=32"]) == 0
    _as_if_written_on_cuda(run / "checkpoints" / "step_00000032" / "state.pt")
    assert main([*argv, "ppo.total_frames=64", "--resume"]) == 0
    metrics = json.loads((run / "metrics.json").read_text())
    assert [c["frames"] for c in metrics["curve"]] == [32, 64]
    assert all(np.isfinite(c["loss_objective"]) for c in metrics["curve"])


def test_the_collapse_figures_are_measured_in_float64_on_the_cpu_for_a_device_without_it():
    torch.manual_seed(0)
    z = torch.randn(12, 4)
    assert embedding_spread(z.as_subclass(_NoFloat64)) == embedding_spread(z)  # on MPS: no float64 error


def test_a_trained_agent_draws_its_actions_from_logits_moved_to_the_cpu_first():
    agent = object.__new__(_Agent)  # the acting part alone: a stand-in encoder and head on a device without float64
    BehaviourPolicy.__init__(agent, 2, np.random.default_rng(0))
    agent.encoder, agent.device, agent.num_frames, agent.stack = torch.nn.Identity(), torch.device("cpu"), 2, None
    agent.head = lambda x: x.as_subclass(_NoFloat64)  # [2 envs, 2 frames x 3] logits of the six actions
    agent.fresh, agent.epsilon, agent.temperature = np.ones(2, dtype=bool), 0.0, None
    pixels = torch.tensor([[0.0, 2.0, 1.0], [3.0, 0.0, 1.0]])
    assert agent.act(pixels).tolist() == [1, 0]  # the greedy action: the first of the two equal maxima (one frame, twice)


def test_the_cuda_generator_state_goes_through_to_torch_cuda_and_nowhere_else(monkeypatch):
    state, calls = torch.arange(4, dtype=torch.uint8), []
    monkeypatch.setattr(torch.cuda, "get_rng_state", lambda device: calls.append(("get", device)) or state)
    monkeypatch.setattr(torch.cuda, "set_rng_state", lambda new, device: calls.append(("set", new, device)))
    gpu = torch.device("cuda", 1)
    assert cuda_rng_state(gpu) is state and cuda_rng_state(torch.device("cpu")) is None
    restore_cuda_rng_state(state, gpu)
    restore_cuda_rng_state(None, gpu)  # a checkpoint written on another device
    restore_cuda_rng_state(state, torch.device("cpu"))
    assert calls == [("get", gpu), ("set", state, gpu)]


def test_vep_train_checkpoints_the_gpu_generator_and_resume_restores_it(tmp_path, monkeypatch):
    """The policy samples its actions on the device, so an exact resume on a GPU needs the
    GPU's generator in PPO's state.pt (stand-ins for torch.cuda's, which this machine lacks)."""
    from vep_torchrl.rl import train

    state, restored = torch.arange(8, dtype=torch.uint8), []
    monkeypatch.setattr(train, "cuda_rng_state", lambda device: state.clone())
    monkeypatch.setattr(train, "restore_cuda_rng_state", lambda saved, device: restored.append((saved, device)))
    run = tmp_path / "run"
    argv = ["train", "env=toy:2", f"run_dir={run}", "encoder=random", "encoder_arch.embed_dim=8", "ppo.num_envs=2",
            "ppo.frames_per_batch=32", "ppo.minibatch=32", "ppo.epochs=1", "eval_episodes=0", "device=cpu", "threads=1"]
    assert main([*argv, "ppo.total_frames=32"]) == 0
    assert torch.equal(load_state(run / "checkpoints" / "step_00000032" / "state.pt")["cuda_rng"], state)
    assert main([*argv, "ppo.total_frames=64", "--resume"]) == 0
    assert len(restored) == 1 and torch.equal(restored[0][0], state) and restored[0][1] == torch.device("cpu")


def test_a_trained_agent_loads_to_act_whatever_amp_and_worker_processes_it_trained_with(tmp_path, monkeypatch):
    from vep_torchrl.rl import train

    run = tmp_path / "run"
    assert main(["train", "env=toy:2", f"run_dir={run}", "encoder=random", "encoder_arch.embed_dim=8", "ppo.num_envs=2",
                 "ppo.frames_per_batch=32", "ppo.minibatch=32", "ppo.epochs=1", "ppo.total_frames=32", "eval_episodes=0",
                 "device=cpu", "threads=1"]) == 0
    written = json.loads((run / "config.json").read_text())

    def rewrite(**settings) -> None:
        config = {**written["config"], **settings}
        (run / "config.json").write_text(json.dumps({**written, "config": config}))

    rewrite(device="cuda", amp="fp16")  # as a GPU run with float16 updates writes it
    ppo, config = train.load_trained(run, device="cpu")  # fp16 is refused on the CPU, and acting has no updates
    assert (ppo.device, ppo.amp, config.device) == (torch.device("cpu"), None, "cpu")
    assert ppo.evaluate(2, max_steps=5)["episodes"] == 2

    # tracked with W&B on a machine that has it, loaded where it is absent: acting logs nothing
    rewrite(logger="wandb")
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(ValueError, match="logger=wandb needs the wandb package"):
        TrainConfig.from_dict({**written["config"], "logger": "wandb"})  # training with it is still refused
    ppo, config = train.load_trained(run)
    assert (config.logger, ppo.evaluate(1, max_steps=5)["episodes"]) == ("wandb", 1)
    monkeypatch.setattr(importlib.util, "find_spec", real)

    # a CPU run with worker processes asked for, loaded on a GPU (a stand-in: the PPO it is built into)
    rewrite(ppo={**written["config"]["ppo"], "collector_workers": 2})
    monkeypatch.setattr(train, "resolve_device", lambda spec, key="device": torch.device("cuda", 0))
    built = []

    def recording_ppo(make_env, encoder, config, **kwargs):
        built.append((config.collector_workers, kwargs["device"]))
        raise RuntimeError("built")

    monkeypatch.setattr(train, "PPO", recording_ppo)
    with pytest.raises(RuntimeError, match="built"):
        train.load_trained(run, device="cuda")
    assert built == [(0, torch.device("cuda", 0))]  # acting alone: no worker processes to refuse


# -- trackers -----------------------------------------------------------------------------------
def test_flat_settings_are_dotted_scalars():
    assert flat_settings({"a": 1, "b": {"c": [1, 2], "d": {"e": None}}, "f": {}, "g": "x", "h": True}) == {
        "a": 1, "b.c": "[1, 2]", "b.d.e": "null", "f": "{}", "g": "x", "h": True}


@pytest.mark.parametrize(("kind", "packages"), [("wandb", "the wandb package"), ("mlflow", "the mlflow package"),
                                                ("tensorboard", "the tensorboard package")])
def test_a_tracker_without_its_package_names_the_extra(kind, packages, monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name in ("wandb", "mlflow",
                                                                                        "tensorboard") else real(name, *a))
    message = f"logger={kind} needs {packages}: pip install 'vep-torchrl[{kind}]', or use logger=csv."
    with pytest.raises(ValueError, match=re.escape(message)):
        PretrainConfig.load(None, [f"logger={kind}"])
    with pytest.raises(ValueError, match=re.escape(message)):
        TrainConfig.load(None, ["env=toy:2", f"logger={kind}"])


SETTINGS = {"steps": 4, "optimizer": {"lr": 1e-4}}


def _killed_after_its_checkpoint(run_dir: Path, step: int) -> None:
    """Leave ``run_dir`` as a run killed after its complete checkpoint at ``step``: the
    checkpoint that a ``--resume`` goes on from."""
    path = run_dir / "checkpoints" / f"step_{step:08d}"
    path.mkdir(parents=True)
    (path / "COMPLETE").write_text(str(step))


def _mlflow_runs(store: str) -> list:
    from mlflow.tracking import MlflowClient

    client = MlflowClient(store)
    return [run for experiment in client.search_experiments() for run in client.search_runs([experiment.experiment_id])]


def test_csv_resume_appends_to_the_scalars_and_keeps_the_settings_of_each_start(tmp_path):
    from vep_torchrl.runs import close_logger

    logger = make_logger("csv", tmp_path, SETTINGS)
    for step in (1, 2, 3):
        logger.log_scalar("loss", step / 10, step=step)
        logger.log_scalar("train/return", step, step=step)  # scalars/train/return.csv
    close_logger(logger)
    scalars, texts = tmp_path / "logs" / "scalars", tmp_path / "logs" / "texts"
    with open(scalars / "loss.csv", "a") as f:
        f.write("4,0.")  # the kill cut this row short
    _killed_after_its_checkpoint(tmp_path, 2)
    logger = make_logger("csv", tmp_path, SETTINGS)  # --resume
    logger.log_scalar("loss", 0.3, step=3)  # a step after the checkpoint is done again
    close_logger(logger)
    assert (scalars / "loss.csv").read_text() == "1,0.1\n2,0.2\n3,0.3\n3,0.3\n"
    assert (scalars / "train" / "return.csv").read_text() == "1,1.0\n2,2.0\n3,3.0\n"
    assert [p.name for p in texts.iterdir()] == ["hparams0.txt"]  # the same settings: not written again
    assert (texts / "hparams0.txt").read_text() == "optimizer.lr: 0.0001\nsteps: 4"
    close_logger(make_logger("csv", tmp_path, {**SETTINGS, "steps": 8}))  # --resume with more steps
    assert sorted(p.name for p in texts.iterdir()) == ["hparams0.txt", "hparams1.txt"]
    assert (texts / "hparams0.txt").read_text().endswith("steps: 4") and (texts / "hparams1.txt").read_text().endswith("steps: 8")


def test_tensorboard_resume_goes_on_in_the_same_run_without_the_points_after_its_checkpoint(tmp_path):
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_multiplexer import EventMultiplexer
    from tensorboard.plugins.hparams import plugin_data_pb2

    from vep_torchrl.runs import close_logger

    logger = make_logger("tensorboard", tmp_path, SETTINGS)
    for step in (1, 2, 3, 4):
        logger.log_scalar("loss", step / 10, step=step)
    close_logger(logger)
    _killed_after_its_checkpoint(tmp_path, 2)
    logger = make_logger("tensorboard", tmp_path, {**SETTINGS, "steps": 8})  # --resume with more steps
    for step in (3, 4, 5):
        logger.log_scalar("loss", step, step=step)
    close_logger(logger)
    assert len(list((tmp_path / "logs").glob("events.out.tfevents.*"))) == 2  # one file per start
    runs = EventMultiplexer().AddRunsFromDirectory(str(tmp_path / "logs"))
    runs.Reload()
    assert [(e.step, e.value) for e in runs.Scalars(".", "loss")] == [(1, pytest.approx(0.1)), (2, pytest.approx(0.2)),
                                                                        (3, 3), (4, 4), (5, 5)]
    # each start's settings are an HParams session of its own (a folder named after its start time)
    sessions = [plugin_data_pb2.HParamsPluginData.FromString(tags["_hparams_/session_start_info"]).session_start_info
                for _, tags in sorted(runs.PluginRunToTagToContent("hparams").items())]
    assert [(s.hparams["steps"].number_value, s.hparams["optimizer.lr"].number_value) for s in sessions] == [(4, 1e-4), (8, 1e-4)]


def test_wandb_offline_keeps_its_runs_and_their_one_id_under_the_run_dir(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    from vep_torchrl.runs import close_logger

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    logger = make_logger("wandb", tmp_path, SETTINGS)
    logger.log_scalar("loss", 0.5, step=1)
    logger.log_scalar("loss", 0.25, step=2)
    run = logger.experiment
    assert run.offline and run.name == str(tmp_path) and run.project == "vep-torchrl"
    assert dict(run.config)["optimizer.lr"] == 1e-4 and (run.summary["step"], run.summary["loss"]) == (2, 0.25)
    run_id = run.id
    close_logger(logger)
    assert run_id == (tmp_path / "logs" / "wandb_run_id").read_text()
    logger = make_logger("wandb", tmp_path, {**SETTINGS, "steps": 8})  # --resume with more steps
    assert logger.experiment.id == run_id and logger.experiment.config["steps"] == 8
    close_logger(logger)
    # a folder per start (offline-run-<time>-<id>, with -1 after it for a second start in the same second)
    folders = sorted((tmp_path / "logs" / "wandb").glob("offline-run-*"))
    assert len(folders) == 2 and all(f"-{run_id}" in f.name and (f / f"run-{run_id}.wandb").is_file() for f in folders)


def test_mlflow_resume_goes_on_in_the_same_run_of_a_file_store_under_the_run_dir(tmp_path):
    pytest.importorskip("mlflow")
    from vep_torchrl.runs import close_logger

    logger = make_logger("mlflow", tmp_path, SETTINGS)
    logger.log_scalar("loss", 0.5, step=1)
    logger.log_scalar("loss", 0.25, step=2)
    run_id = logger.experiment.info.run_id
    close_logger(logger)
    assert (tmp_path / "logs" / "mlflow_run_id").read_text() == run_id
    logger = make_logger("mlflow", tmp_path, {**SETTINGS, "steps": 8})  # --resume with more steps
    assert logger.experiment.info.run_id == run_id
    logger.log_scalar("loss", 0.125, step=3)
    close_logger(logger)

    from mlflow.tracking import MlflowClient

    store = (tmp_path / "logs" / "mlruns").resolve().as_uri()
    assert [r.info.run_id for r in _mlflow_runs(store)] == [run_id]
    client = MlflowClient(store)
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED" and client.get_experiment(run.info.experiment_id).name == str(tmp_path)
    assert [(m.step, m.value) for m in client.get_metric_history(run_id, "loss")] == [(1, 0.5), (2, 0.25), (3, 0.125)]
    assert run.data.params == {"steps": "4", "optimizer.lr": "0.0001"}  # MLflow's parameters never change
    assert run.data.tags["resumed.steps"] == "8"

    # the next run of the same process (an experiment's next step) is a run of its own, in its folder
    other = make_logger("mlflow", tmp_path / "next")
    assert other.experiment.info.run_id != run_id
    close_logger(other)
    assert len(_mlflow_runs((tmp_path / "next" / "logs" / "mlruns").resolve().as_uri())) == 1


def test_mlflow_starts_a_new_run_where_the_store_lost_the_saved_one(tmp_path):
    pytest.importorskip("mlflow")
    from vep_torchrl.runs import close_logger

    logger = make_logger("mlflow", tmp_path, SETTINGS)
    run_id = logger.experiment.info.run_id
    close_logger(logger)
    (tmp_path / "logs" / "mlflow_run_id").write_text("0123456789abcdef")
    store = (tmp_path / "logs" / "mlruns").resolve().as_uri()
    with pytest.warns(UserWarning, match=re.escape(f"names MLflow run 0123456789abcdef, which {store} does not hold")):
        logger = make_logger("mlflow", tmp_path, SETTINGS)
    new = logger.experiment.info.run_id
    close_logger(logger)
    assert new != run_id and (tmp_path / "logs" / "mlflow_run_id").read_text() == new
    assert sorted(r.info.run_id for r in _mlflow_runs(store)) == sorted([run_id, new])


@pytest.mark.parametrize("kind", ["csv", "tensorboard", "wandb", "mlflow"])
def test_a_killed_and_resumed_pretraining_logs_to_one_tracker_run(toy, tmp_path, monkeypatch, kind):
    import shutil

    if kind != "csv":
        pytest.importorskip(kind)
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    run_dir = tmp_path / "run"
    assert main(_pretrain(toy, run_dir, f"logger={kind}")) == 0  # steps 1 to 4, checkpoints at 2 and 4
    # killed after step 4, before its checkpoint there was complete
    shutil.rmtree(run_dir / "checkpoints" / "step_00000004")
    (run_dir / "summary.json").unlink()
    assert main([*_pretrain(toy, run_dir, f"logger={kind}", steps=6), "--resume"]) == 0
    logs = run_dir / "logs"
    if kind == "csv":  # appended: the steps after the checkpoint twice (as tests/test_pretrain.py's kill test)
        assert [int(line.split(",")[0]) for line in (logs / "scalars" / "loss.csv").read_text().splitlines()] == [1, 2, 3, 4, 3, 4, 5, 6]
    elif kind == "tensorboard":
        from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

        events = EventAccumulator(str(logs))
        events.Reload()
        assert [e.step for e in events.Scalars("loss")] == [1, 2, 3, 4, 5, 6]
    elif kind == "wandb":
        run_id = (logs / "wandb_run_id").read_text()
        folders = list((logs / "wandb").glob("offline-run-*"))
        assert len(folders) == 2 and all((f / f"run-{run_id}.wandb").is_file() for f in folders)
    else:
        from mlflow.tracking import MlflowClient

        store = (logs / "mlruns").resolve().as_uri()
        (run,) = _mlflow_runs(store)
        assert run.info.run_id == (logs / "mlflow_run_id").read_text() and run.data.params["steps"] == "4"
        assert run.data.tags["resumed.steps"] == "6"
        # MLflow keeps the points the killed start logged after its checkpoint (steps 3 and 4)
        steps = [m.step for m in MlflowClient(store).get_metric_history(run.info.run_id, "loss")]
        assert sorted(steps) == [1, 2, 3, 3, 4, 4, 5, 6]


# -- on a GPU -----------------------------------------------------------------------------------
@pytest.mark.gpu
@cuda
@pytest.mark.parametrize("amp", ["bf16", "fp16"])
def test_gpu_pretraining_with_amp_resumes_exactly_and_its_encoder_loads_on_the_cpu(toy, tmp_path, amp):
    on_gpu = ("device=cuda", f"amp={amp}")
    assert main(_pretrain(toy, tmp_path / "whole", *on_gpu)) == 0
    assert main(_pretrain(toy, tmp_path / "resumed", *on_gpu, steps=2)) == 0
    state = torch.load(tmp_path / "resumed" / "checkpoints" / "step_00000002" / "trainer_rank0.pt", weights_only=True,
                       map_location="cpu")
    assert state["cuda_rng"] is not None
    assert bool(state["scaler"]) is (amp == "fp16")  # the scaler's scale and growth tracker, for fp16
    assert main([*_pretrain(toy, tmp_path / "resumed", *on_gpu), "--resume"]) == 0
    whole = load_file(str(tmp_path / "whole" / "encoder" / "encoder.safetensors"))
    resumed = load_file(str(tmp_path / "resumed" / "encoder" / "encoder.safetensors"))
    for key in whole:  # cuDNN's kernels need not be bitwise reproducible (docs/devices.md)
        torch.testing.assert_close(resumed[key], whole[key], rtol=1e-3, atol=1e-5)
    summary = json.loads((tmp_path / "whole" / "summary.json").read_text())
    assert np.isfinite(summary["final"]["loss"])
    encoder = load_encoder(tmp_path / "whole" / "encoder", map_location="cpu")
    assert {p.device.type for p in encoder.parameters()} == {"cpu"}
    # and the GPU run's trainer state resumes on the CPU (a faithful continuation, another device's arithmetic)
    assert main([*_pretrain(toy, tmp_path / "resumed", "device=cpu", "amp=off", steps=6), "--resume"]) == 0
    assert Pretrainer(PretrainConfig.load(None, _pretrain(toy, tmp_path / "resumed", "device=cpu", steps=6)[1:]),
                      resume=True).step == 6


@pytest.mark.gpu
@cuda
@pytest.mark.parametrize(("encoder", "amp"), [("e2e", "bf16"), ("e2e", "fp16"), ("random", "off")])
def test_gpu_ppo_trains_and_its_agent_acts_on_the_cpu(tmp_path, encoder, amp):
    from vep_torchrl.rl import load_trained

    run = tmp_path / "run"
    argv = ["train", "env=toy:2", f"run_dir={run}", f"encoder={encoder}", "ppo.frames_per_batch=256", "eval_episodes=2",
            "device=cuda", f"amp={amp}"]
    assert main([*argv, "ppo.total_frames=256"]) == 0
    assert main([*argv, "ppo.total_frames=512", "--resume"]) == 0
    metrics = json.loads((run / "metrics.json").read_text())
    assert all(np.isfinite(c["loss_objective"]) for c in metrics["curve"])
    ppo, _ = load_trained(run, device="cpu")
    assert {p.device.type for p in ppo.policy_head.parameters()} == {"cpu"}
    assert ppo.evaluate(2, max_steps=20)["episodes"] == 2
