"""Pretraining: the config, the `vep pretrain` command, checkpoints, kill-and-resume, DDP, learning.

Runs are tiny (36x36 toy frames, a handful of steps) so that the whole file stays well under
a minute and a half on two CPU cores. The toy dataset uses ``track=8`` so that its random
walks reach the goal within 40 steps and every task has rewarded frames (with the default
``track=20`` and ``max_steps=40`` no episode succeeds and ``vep values`` refuses the data).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from vep_torchrl import OfflineDataset, make_toy_dataset
from vep_torchrl.cli import main
from vep_torchrl.models.checkpoint import load_encoder
from vep_torchrl.models.encoders import ENCODERS, ConvEncoder
from vep_torchrl.pretrain import METHODS, PretrainConfig, Pretrainer

SIZE = 36  # the smallest frame the Nature-CNN ConvEncoder accepts


# -- fixtures and helpers -----------------------------------------------------------------
def _toy(path: Path, *, values: bool, episodes: int = 4) -> Path:
    ds = make_toy_dataset(num_tasks=2, episodes_per_task=episodes, max_steps=40, track=8, size=SIZE, seed=0, path=path)
    if values:
        ds.add_values(0.95, reset_on_reward=True)
    return path


@pytest.fixture(scope="module")
def valued_toy(tmp_path_factory) -> Path:
    return _toy(tmp_path_factory.mktemp("data") / "toy_values", values=True)


@pytest.fixture(scope="module")
def plain_toy(tmp_path_factory) -> Path:
    return _toy(tmp_path_factory.mktemp("data") / "toy_plain", values=False)


def _argv(dataset: Path, run_dir: Path, *extra: str, method: str = "vep", steps: int = 4, every: int = 2) -> list[str]:
    return [
        "pretrain", f"dataset={dataset}", f"run_dir={run_dir}", f"method={method}", f"steps={steps}",
        # on the CPU wherever the tests run: they check bitwise resume and gloo DDP (tests/test_device.py: the GPU)
        f"checkpoint_every={every}", "batch_size=8", "threads=1", "device=cpu", *extra,
    ]


def _step_dirs(run_dir: Path) -> list[str]:
    return sorted(p.name for p in (run_dir / "checkpoints").glob("step_*"))


def _read_scalars(file: Path) -> list[tuple[int, float]]:
    with open(file) as f:
        return [(int(step), float(value)) for step, value in csv.reader(f)]


def _assert_same_tensors(a: dict, b: dict, what: str) -> None:
    assert a.keys() == b.keys(), what
    for key in a:
        assert torch.equal(a[key], b[key]), f"{what}: {key} differs"


def _nested_equal(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_nested_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(map(_nested_equal, a, b))
    return a == b or (a != a and b != b)  # NaN figures are equal too


# -- 1. the configuration -----------------------------------------------------------------
def test_config_yaml_and_overrides_merge(tmp_path):
    file = tmp_path / "run.yaml"
    file.write_text(
        "dataset: data/from_yaml\n"
        "steps: 50\n"
        "seed: 3\n"
        "encoder:\n  class: DMCVBEncoder\n  embed_dim: 32\n"
        "sampler:\n  v_thresh: 0.2\n  max_redraws: 4\n"
        "loss:\n  margin: 0.5\n"
    )
    config = PretrainConfig.load(
        file,
        ["steps=7", "dataset=data/from_cli", "sampler.v_thresh=0.05", "sampler.tasks=[0, 1]",
         "loss.distance=cosine", "encoder.embed_dim=16", "threads=2", "logger=none", "prefetch=0"],
    )
    assert config.steps == 7 and isinstance(config.steps, int)  # the override wins over the YAML
    assert config.seed == 3  # YAML keys without an override survive
    assert config.dataset == "data/from_cli"
    # dotted keys reach into the YAML's sections and keep that section's other entries
    assert config.sampler == {"v_thresh": 0.05, "max_redraws": 4, "tasks": [0, 1]}
    assert isinstance(config.sampler["v_thresh"], float)
    assert config.loss == {"margin": 0.5, "distance": "cosine"}
    assert config.encoder == {"class": "DMCVBEncoder", "embed_dim": 16}
    assert config.threads == 2 and config.logger == "none"
    # untouched fields keep the dataclass defaults
    defaults = PretrainConfig()
    for name in ("batch_size", "optimizer", "checkpoint_every", "keep_checkpoints", "log_every", "method"):
        assert getattr(config, name) == getattr(defaults, name), name
    # an empty section empties it, in a file and as an override
    file.write_text("optimizer: {}\n")
    assert PretrainConfig.load(file).optimizer == {} and PretrainConfig.load(None, ["optimizer={}"]).optimizer == {}
    # a config survives its own serialisation
    assert PretrainConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config


def test_config_without_file_and_yaml_typed_values():
    config = PretrainConfig.load(None, ["batch_size=16", "threads=null", "sampler.positive_task=same", "loss.margin=2"])
    assert config.batch_size == 16 and config.threads is None
    assert config.sampler == {"positive_task": "same"} and config.loss == {"margin": 2}
    assert PretrainConfig.load(None, []) == PretrainConfig()


def test_unknown_keys_are_rejected_with_the_known_keys(tmp_path):
    known = sorted(f.name for f in dataclasses.fields(PretrainConfig))
    expected = re.escape(f"unknown config key(s) ['stepz']; known keys: {known}.")
    with pytest.raises(ValueError, match=expected):
        PretrainConfig.load(None, ["stepz=3"])
    file = tmp_path / "c.yaml"
    file.write_text("steps: 3\nlr: 0.1\nbogus: 1\n")
    with pytest.raises(ValueError, match=re.escape("unknown config key(s) ['bogus', 'lr']; known keys: [")):
        PretrainConfig.load(file)
    with pytest.raises(ValueError, match=re.escape("known keys: ") + ".* Did you mean 'steps' for 'stepz'\\?$"):
        PretrainConfig.load(None, ["stepz=3"])


@pytest.mark.parametrize("override, message", [
    ("loss.margn=0.3", "unknown setting loss.margn (did you mean loss.margin?): TripletLoss (method 'vep') takes margin, "
                       "distance, mining, mine_by, value_match, v_thresh, d_thresh, neg_radius, normalize."),
    ("sampler.q_thresh=0.1", "unknown setting sampler.q_thresh (did you mean sampler.v_thresh?): ValueTripletSampler "
                             "(method 'vep') takes v_thresh, "),
    ("encoder.embed_dims=32", "unknown setting encoder.embed_dims (did you mean encoder.embed_dim?): ConvEncoder takes "
                              "in_channels, image_size, embed_dim."),
    ("loss={bogus: 1, zzz: 2}", "unknown settings loss.bogus, loss.zzz: TripletLoss (method 'vep') takes margin, "),
])
def test_unknown_section_settings_name_what_the_section_takes(override, message):
    with pytest.raises(ValueError, match="^" + re.escape(message)):
        PretrainConfig.load(None, [override])


@pytest.mark.parametrize("override, message", [
    ("probe.evry=3", "unknown probe setting(s) ['evry']; known: ['every', "),
    ("optimizer.lrr=1e-3", "unknown optimizer setting(s) ['lrr'] for adam; known: ['amsgrad', "),
    ("augment={kind: shift, pda: 2}", "bad augment spec {'kind': 'shift', 'pda': 2}: use {kind: none} or {kind: shift, pad: 4}"),
    ("augment={kind: shfit}", "bad augment spec {'kind': 'shfit'}: use {kind: none} or {kind: shift, pad: 4}"),
])
def test_probe_optimizer_and_augment_settings_suggest_the_near_miss(override, message):
    near = {"probe.evry=3": "'every' for 'evry'", "optimizer.lrr=1e-3": "'lr' for 'lrr'",
            "augment={kind: shift, pda: 2}": "'pad' for 'pda'", "augment={kind: shfit}": "'shift' for 'shfit'"}[override]
    with pytest.raises(ValueError, match="^" + re.escape(message) + f".* Did you mean {re.escape(near)}\\?$"):
        config = PretrainConfig.load(None, [override])
        from vep_torchrl.transforms.augment import make_augmentation

        make_augmentation(config.augment, seed=0)  # the augment spec is read when the run builds it


def test_section_settings_are_read_through_a_samplers_base_class():
    from vep_torchrl.config_checks import accepted_keywords
    from vep_torchrl.samplers import TimeContrastiveSampler

    # TCN's own arguments, then those its **keys pass to its base
    assert accepted_keywords(TimeContrastiveSampler) == ["d_thresh", "neg_radius", "same_side", "episode_key", "done_key",
                                                         "task_key", "draw_ahead"]
    config = PretrainConfig.load(None, ["method=tcn", "sampler.draw_ahead=2", "sampler.d_thresh=3"])
    assert config.sampler == {"draw_ahead": 2, "d_thresh": 3}
    assert accepted_keywords(lambda **anything: None) is None  # takes any keyword: nothing to check


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["steps"], "override 'steps' is not of the form key=value"),
        (["=3"], "override '=3' is not of the form key=value"),
        (["sampler=3", "sampler.v_thresh=0.1"], "override 'sampler.v_thresh=0.1': 'sampler' is not a section"),
    ],
)
def test_malformed_overrides_are_rejected(overrides, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        PretrainConfig.load(None, overrides)


def test_config_file_must_hold_a_mapping(tmp_path):
    file = tmp_path / "list.yaml"
    file.write_text("- steps\n- 3\n")
    with pytest.raises(ValueError, match=r"must hold a mapping of config keys, got list"):
        PretrainConfig.load(file)


@pytest.mark.parametrize(
    "override, message",
    [
        ("steps=0", "steps must be a positive integer, got 0."),
        ("steps=abc", "steps must be an integer, got 'abc' (str)."),
        ("batch_size=-4", "batch_size must be a positive integer, got -4."),
        ("checkpoint_every=1.5", "checkpoint_every must be an integer, got 1.5 (float)."),
        ("keep_checkpoints=0", "keep_checkpoints must be a positive integer, got 0."),
        ("log_every=0", "log_every must be a positive integer, got 0."),
        ("logger=foo", "logger must be one of csv, tensorboard, wandb, mlflow, none, got 'foo'."),
        ("prefetch=-1", "prefetch must be an integer >= 0, got -1."),
        ("sampler=[1, 2]", "sampler must be a mapping, got [1, 2] (list)."),
    ],
)
def test_bad_values_are_rejected_with_a_message(override, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        PretrainConfig.load(None, [override])


def test_dotted_override_keeps_the_default_sections_other_entries(valued_toy, tmp_path):
    config = PretrainConfig.load(None, [f"dataset={valued_toy}", f"run_dir={tmp_path / 'run'}", "optimizer.lr=0.0005"])
    expected = {**PretrainConfig().optimizer, "lr": 0.0005}
    assert config.optimizer == expected
    trainer = Pretrainer(config)
    assert trainer.optimizer.param_groups[0]["betas"] == tuple(PretrainConfig().optimizer["betas"])


def test_scientific_notation_override_is_a_number():
    config = PretrainConfig.load(None, ["optimizer.lr=1e-3", "loss.margin=5e-1"])
    assert config.optimizer["lr"] == pytest.approx(1e-3) and isinstance(config.optimizer["lr"], float)
    assert config.loss["margin"] == pytest.approx(0.5)


def test_cli_takes_a_config_file_and_overrides(valued_toy, tmp_path):
    file = tmp_path / "run.yaml"
    file.write_text(f"dataset: {valued_toy}\nmethod: tcn\nsteps: 50\nbatch_size: 8\nsampler:\n  d_thresh: 3\n")
    run_dir = tmp_path / "run"
    assert main(["pretrain", "--config", str(file), f"run_dir={run_dir}", "steps=3", "checkpoint_every=3", "threads=1"]) == 0
    record = json.loads((run_dir / "encoder" / "config.json").read_text())
    assert record["method"] == "tcn" and record["step"] == 3
    assert record["training"]["steps"] == 3 and record["training"]["batch_size"] == 8
    assert record["sampler"]["config"]["d_thresh"] == 3  # the YAML's sampler section reached the sampler
    assert json.loads((run_dir / "config.json").read_text())["config"] == record["training"]


# -- 2. errors from Pretrainer and `vep pretrain` -------------------------------------------
def test_list_shows_every_method_with_its_defaults(capsys):
    assert main(["pretrain", "--list"]) == 0
    out = capsys.readouterr().out
    assert set(METHODS) >= {"vep", "vep_temporal", "tcn", "vip", "som", "vr"}
    for name, method in METHODS.items():
        line = next(line for line in out.splitlines() if line.split()[:1] == [name])
        assert method.description in line
        assert f"sampler {method.sampler.__name__}({method.sampler_kwargs})" in out
    assert len([line for line in out.splitlines() if not line.startswith(" ")]) == len(METHODS)


@pytest.mark.parametrize(
    "override, message",
    [
        ("method=nope", "unknown method 'nope'; known: " + ", ".join(sorted(METHODS))),
        ("encoder.class=Nope", f"unknown encoder class 'Nope'; known: {sorted(ENCODERS)}."),
        ("encoder.image_size=84", f"encoder ConvEncoder is configured for 1x84x84 frames but the dataset has (1, {SIZE}, {SIZE})"),
        ("encoder.in_channels=3", f"encoder ConvEncoder is configured for 3x{SIZE}x{SIZE} frames but the dataset has (1, {SIZE}, {SIZE})"),
        ("optimizer.name=sgd", "optimizer.name must be one of ['adam', 'adamw'], got 'sgd'."),
        ("sampler.nope=1", "unknown setting sampler.nope: ValueTripletSampler (method 'vep') takes v_thresh, "),
        ("steps=0", "steps must be a positive integer, got 0."),
    ],
)
def test_cli_errors_exit_2_with_a_message_and_write_nothing(valued_toy, tmp_path, capsys, override, message):
    run_dir = tmp_path / "run"
    assert main(_argv(valued_toy, run_dir, override)) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err
    assert not run_dir.exists()


def test_missing_or_empty_dataset(tmp_path, capsys):
    missing = tmp_path / "missing"
    assert main(_argv(missing, tmp_path / "run")) == 2
    assert f"no dataset at {missing}" in capsys.readouterr().err
    with pytest.raises(ValueError, match=re.escape("no dataset given: set dataset=PATH")):
        Pretrainer(PretrainConfig.load(None, [f"run_dir={tmp_path / 'run'}"]))
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("method", sorted(name for name, m in METHODS.items() if m.needs_values))
def test_methods_needing_values_reject_a_dataset_without_them(plain_toy, tmp_path, capsys, method):
    assert {"vep", "vr"} <= {name for name, m in METHODS.items() if m.needs_values}
    assert main(_argv(plain_toy, tmp_path / "run", method=method)) == 2
    err = capsys.readouterr().err
    assert f"method {method!r} needs Monte Carlo values, and {plain_toy} has none" in err
    assert f"`vep values {plain_toy} --gamma 0.95 --reset-on-reward`" in err
    with pytest.raises(ValueError, match="needs Monte Carlo values"):
        Pretrainer(PretrainConfig.load(None, [f"dataset={plain_toy}", f"method={method}"]))


def test_following_the_values_advice_makes_vep_run(plain_toy, tmp_path, capsys):
    data = tmp_path / "toy"
    shutil.copytree(plain_toy, data)
    assert main(_argv(data, tmp_path / "run", steps=2)) == 2
    command = re.search(r"`(vep values [^`]+)`", capsys.readouterr().err).group(1)
    assert main(shlex.split(command)[1:]) == 0  # run the advised command as printed
    assert OfflineDataset.load(data).value_config == {"gamma": 0.95, "reset_on_reward": True, "binarize": True, "normalize": False}
    assert main(_argv(data, tmp_path / "run", steps=2)) == 0
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["steps"] == 2


@pytest.mark.parametrize("method", sorted(name for name, m in METHODS.items() if not m.needs_values))
def test_methods_without_values_run_on_a_dataset_without_them(plain_toy, tmp_path, method):
    assert main(_argv(plain_toy, tmp_path / "run", method=method, steps=2)) == 0
    config = json.loads((tmp_path / "run" / "encoder" / "config.json").read_text())
    assert config["method"] == method and config["dataset"]["values"] is None


def test_run_dir_guards_and_resume_checks(valued_toy, tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert main(_argv(valued_toy, run_dir, steps=4, every=2)) == 0
    before = {p.name: p.read_bytes() for p in (run_dir / "checkpoints" / "step_00000004").iterdir()}
    capsys.readouterr()

    # an existing run is never overwritten without --resume
    assert main(_argv(valued_toy, run_dir, steps=4, every=2)) == 2
    assert f"{run_dir} holds a finished pretrain run: use --resume (it returns at once) or a new run_dir." in capsys.readouterr().err
    with pytest.raises(FileExistsError, match="holds a finished pretrain run"):
        Pretrainer(PretrainConfig.load(None, _argv(valued_toy, run_dir)[1:]))
    assert {p.name: p.read_bytes() for p in (run_dir / "checkpoints" / "step_00000004").iterdir()} == before

    # --resume refuses a changed seed, method, batch size or sampler, naming the key
    latest = run_dir / "checkpoints" / "step_00000004"
    for override, key, old, new in [
        ("seed=1", "seed", "0", "1"),
        ("method=tcn", "method", "'vep'", "'tcn'"),
        ("batch_size=4", "batch_size", "8", "4"),
        ("sampler.v_thresh=0.2", "sampler", "{}", "{'v_thresh': 0.2}"),
        ("augment.kind=shift", "augment", "{'kind': 'none'}", "{'kind': 'shift'}"),
        ("amp=bf16", "amp", "'off'", "'bf16'"),  # the precision changes the numbers; the device may change
    ]:
        assert main([*_argv(valued_toy, run_dir, override, steps=6), "--resume"]) == 2
        assert f"--resume: {key} was {old} in {latest}, now {new}." in capsys.readouterr().err
    with pytest.raises(ValueError, match=r"--resume: seed was 0 in .*, now 7\."):
        Pretrainer(PretrainConfig.load(None, _argv(valued_toy, run_dir, "seed=7")[1:]), resume=True)
    assert _step_dirs(run_dir) == ["step_00000002", "step_00000004"]

    # --resume with more steps continues from the newest complete checkpoint
    assert main([*_argv(valued_toy, run_dir, steps=6), "--resume"]) == 0
    assert _step_dirs(run_dir) == ["step_00000004", "step_00000006"]
    assert json.loads((run_dir / "summary.json").read_text())["steps"] == 6

    # a checkpoint without its COMPLETE marker is ignored: the run resumes from the one before
    (run_dir / "checkpoints" / "step_00000006" / "COMPLETE").unlink()
    assert Pretrainer(PretrainConfig.load(None, _argv(valued_toy, run_dir, steps=6)[1:]), resume=True).step == 4

    # --resume with nothing to resume from
    fresh = tmp_path / "fresh"
    assert main([*_argv(valued_toy, fresh), "--resume"]) == 2
    assert f"--resume: {fresh} holds no pretrain run to continue; drop --resume to start one." in capsys.readouterr().err
    with pytest.raises(FileNotFoundError, match="holds no pretrain run to continue"):
        Pretrainer(PretrainConfig.load(None, _argv(valued_toy, fresh)[1:]), resume=True)


def test_tensorboard_logger_without_the_package_is_a_clear_error(valued_toy, tmp_path, capsys):
    import importlib.util

    if importlib.util.find_spec("tensorboard") is not None:
        pytest.skip("tensorboard is installed here")
    run_dir = tmp_path / "run"
    assert main(_argv(valued_toy, run_dir, "logger=tensorboard")) == 2
    assert ("logger=tensorboard needs the tensorboard package: pip install 'vep-torchrl[tensorboard]', or use logger=csv."
            in capsys.readouterr().err)
    assert not (run_dir / "checkpoints").exists()
    assert main(_argv(valued_toy, run_dir)) == 0  # the failed start left the run_dir usable


def test_a_registered_method_trains_and_is_recorded(valued_toy, tmp_path, capsys):
    from vep_torchrl import ValueTripletSampler
    from vep_torchrl.losses import InfoNCELoss
    from vep_torchrl.pretrain import Method, register_method

    method = Method("vep_nce_test", ValueTripletSampler, InfoNCELoss, {"v_thresh": 0.15}, {"temperature": 0.1},
                    needs_values=True, description="VEP + InfoNCE (Eq. 2), registered by a test")
    register_method(method)
    try:
        with pytest.raises(ValueError, match="a method named 'vep_nce_test' exists already; pass replace=True"):
            register_method(method)
        assert register_method(method, replace=True) is method
        assert main(["pretrain", "--list"]) == 0
        assert "vep_nce_test   VEP + InfoNCE (Eq. 2), registered by a test" in capsys.readouterr().out
        run_dir = tmp_path / "run"
        summary = Pretrainer(PretrainConfig.load(None, _argv(valued_toy, run_dir, "loss.temperature=0.2", method="vep_nce_test")[1:])).run()
        assert summary["steps"] == 4
        assert summary["final"]["loss"] == summary["final"]["loss_infonce"]  # the one loss term is the objective
        record = json.loads((run_dir / "encoder" / "config.json").read_text())
        assert record["method"] == "vep_nce_test" and record["loss"] == "InfoNCELoss"
        assert record["sampler"]["class"] == "ValueTripletSampler" and record["sampler"]["config"]["v_thresh"] == 0.15
        assert record["training"]["loss"] == {"temperature": 0.2}
    finally:
        METHODS.pop("vep_nce_test", None)
    assert main(_argv(valued_toy, tmp_path / "gone", method="vep_nce_test")) == 2


def test_resuming_a_finished_run_keeps_its_weights_and_summary(valued_toy, tmp_path):
    run_dir = tmp_path / "run"
    assert main(_argv(valued_toy, run_dir, "logger=none")) == 0
    weights = (run_dir / "encoder" / "encoder.safetensors").read_bytes()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert main([*_argv(valued_toy, run_dir, "logger=none"), "--resume"]) == 0
    assert (run_dir / "encoder" / "encoder.safetensors").read_bytes() == weights
    after = json.loads((run_dir / "summary.json").read_text())
    assert after["steps"] == summary["steps"] == 4
    assert after["final"] == summary["final"]


# -- 3. every method end to end -----------------------------------------------------------
@pytest.mark.parametrize("method", ["vep", "vep_temporal", "tcn", "vip", "som", "vr"])
def test_every_method_trains_checkpoints_and_exports_a_loadable_encoder(valued_toy, tmp_path, capsys, method):
    run_dir = tmp_path / "run"
    argv = _argv(valued_toy, run_dir, "encoder.embed_dim=16", "log_every=2", method=method, steps=6, every=2)
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "6 steps, final loss" in out and f"encoder in {run_dir / 'encoder'}" in out

    ds = OfflineDataset.load(valued_toy)
    frames = ds.data["pixels"][:]
    encoder = load_encoder(run_dir / "encoder", expected_class="ConvEncoder").eval()
    with torch.no_grad():
        z = encoder(frames)
    assert z.shape == (len(ds), 16) and z.dtype == torch.float32
    assert torch.isfinite(z).all()
    assert z.std(0).max() > 0  # not a constant map

    # training moved the weights away from the seeded initialisation
    torch.manual_seed(0)
    initial = ConvEncoder(1, SIZE, 16).state_dict()
    trained = load_file(str(run_dir / "encoder" / "encoder.safetensors"))
    assert trained.keys() == initial.keys()
    assert any(not torch.equal(trained[k], initial[k]) for k in trained)

    # checkpoints at 2, 4, 6; keep_checkpoints=2 leaves the newest two, each complete
    assert _step_dirs(run_dir) == ["step_00000004", "step_00000006"]
    last = run_dir / "checkpoints" / "step_00000006"
    assert sorted(p.name for p in last.iterdir()) == ["COMPLETE", "config.json", "encoder.safetensors", "trainer_rank0.pt"]
    _assert_same_tensors(load_file(str(last / "encoder.safetensors")), trained, "final checkpoint vs exported encoder")
    state = torch.load(last / "trainer_rank0.pt", weights_only=True)
    assert state["step"] == 6
    model_encoder = {k.removeprefix("encoder."): v for k, v in state["model"].items() if k.startswith("encoder.")}
    _assert_same_tensors(model_encoder, trained, "trainer state vs exported encoder")

    # provenance: method, the full training config, the dataset and the versions
    record = json.loads((last / "config.json").read_text())
    config = PretrainConfig.load(None, argv[1:])
    assert record["method"] == method and record["step"] == 6 and record["world_size"] == 1
    assert record["training"] == json.loads(json.dumps(config.to_dict()))
    assert record["dataset"]["path"] == str(valued_toy)
    assert record["dataset"]["frames"] == len(ds) and record["dataset"]["tasks"] == ds.task_names == ["toy_0", "toy_1"]
    assert record["dataset"]["values"] == ds.value_config
    assert record["versions"]["torch"] == torch.__version__ and "vep-torchrl" in record["versions"]
    assert record["class"] == "ConvEncoder" and record["kwargs"] == {"in_channels": 1, "image_size": SIZE, "embed_dim": 16}
    assert record["sampler"]["class"] == METHODS[method].sampler.__name__
    assert record["loss"] == METHODS[method].loss.__name__
    run_record = json.loads((run_dir / "config.json").read_text())
    assert run_record["config"] == record["training"] and run_record["versions"] == record["versions"]

    # the summary and the logged scalars agree with each other
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["steps"] == 6 and summary["encoder"] == str(run_dir / "encoder")
    loss_rows = _read_scalars(run_dir / "logs" / "scalars" / "loss.csv")
    assert [s for s, _ in loss_rows] == [2, 4, 6]
    assert loss_rows[-1][1] == summary["final"]["loss"]
    assert all(v == v and abs(v) < float("inf") for _, v in loss_rows)


def test_keep_checkpoints_and_the_final_step_checkpoint(valued_toy, tmp_path):
    run_dir = tmp_path / "run"
    assert main(_argv(valued_toy, run_dir, "keep_checkpoints=3", "logger=none", steps=10, every=3)) == 0
    # checkpoints at 3, 6, 9 and the last step 10; the newest three are kept
    assert _step_dirs(run_dir) == ["step_00000006", "step_00000009", "step_00000010"]
    assert all((run_dir / "checkpoints" / d / "COMPLETE").read_text() == d.removeprefix("step_").lstrip("0")
               for d in _step_dirs(run_dir))
    assert not (run_dir / "logs").exists()  # logger=none


# -- 4. kill and resume -------------------------------------------------------------------
def _last_logged_step(file: Path) -> int:
    try:
        lines = file.read_text().splitlines()
    except FileNotFoundError:
        return 0
    complete = [line for line in lines if line.count(",") == 1]
    return int(complete[-1].split(",")[0]) if complete else 0


@pytest.mark.parametrize(("method", "probe"), [("vep", ()), ("vr", ()), ("vep", ("probe.every=30",)),
                                               ("vep", ("augment.kind=shift", "augment.pad=2"))])
def test_kill_and_resume_ends_bitwise_equal_to_an_uninterrupted_run(valued_toy, tmp_path, method, probe):
    steps, every = 100, 10
    extra = ("seed=5", "batch_size=16", "log_every=1", *probe)

    def argv(run_dir):
        return [*_argv(valued_toy, run_dir, method=method, steps=steps, every=every), *extra]

    killed = tmp_path / "killed"
    first = killed / "checkpoints" / f"step_{every:08d}" / "COMPLETE"
    loss_csv = killed / "logs" / "scalars" / "loss.csv"
    with open(tmp_path / "stderr.txt", "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "vep_torchrl.cli", *argv(killed)],
                                stdout=subprocess.DEVNULL, stderr=err, env={**os.environ, "OMP_NUM_THREADS": "1"})
        deadline = time.monotonic() + 120
        try:
            while proc.poll() is None and time.monotonic() < deadline:
                if first.exists() and _last_logged_step(loss_csv) > every + 3:  # well past the first checkpoint
                    proc.send_signal(signal.SIGKILL)
                    break
                time.sleep(0.002)
            rc = proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert rc in (0, -signal.SIGKILL), (tmp_path / "stderr.txt").read_text()[-3000:]
    complete = [int(p.parent.name.removeprefix("step_")) for p in (killed / "checkpoints").glob("step_*/COMPLETE")]
    if rc == -signal.SIGKILL:
        assert not (killed / "encoder").exists() and not (killed / "summary.json").exists()
        resumed_from = max(complete)
        assert every <= resumed_from < steps
    else:  # it finished before the kill: drop its last checkpoint and export so that resuming still has work
        warnings.warn("the run finished before it could be killed; resuming from its second newest checkpoint", stacklevel=1)
        assert sorted(complete) == [steps - every, steps]
        shutil.rmtree(killed / "checkpoints" / f"step_{steps:08d}")
        shutil.rmtree(killed / "encoder")
        resumed_from = steps - every
    logged_before = _last_logged_step(loss_csv)
    assert main([*argv(killed), "--resume"]) == 0
    assert json.loads((killed / "summary.json").read_text())["steps"] == steps

    reference = tmp_path / "reference"
    assert main(argv(reference)) == 0

    _assert_same_tensors(
        load_file(str(killed / "encoder" / "encoder.safetensors")),
        load_file(str(reference / "encoder" / "encoder.safetensors")),
        f"encoder after kill at/after step {resumed_from} and resume",
    )
    final = f"checkpoints/step_{steps:08d}/trainer_rank0.pt"
    a = torch.load(killed / final, weights_only=True)
    b = torch.load(reference / final, weights_only=True)
    for key in ("model", "optimizer", "generator", "sampler", "step", "collapse", "probe_curve", "augment"):
        assert _nested_equal(a[key], b[key]), key
    # the loss curve too: every step is logged, steps redone after the kill with the same value
    ref_loss = dict(_read_scalars(reference / "logs" / "scalars" / "loss.csv"))
    assert sorted(ref_loss) == list(range(1, steps + 1))
    resumed_rows = _read_scalars(loss_csv)
    assert all(v == ref_loss[s] for s, v in resumed_rows)
    # the resumed process started after its checkpoint: only the steps after it were done twice
    counts = {s: 0 for s in ref_loss}
    for s, _ in resumed_rows:
        counts[s] += 1
    assert counts == {s: 2 if resumed_from < s <= logged_before else 1 for s in ref_loss}


# -- 5. DDP -------------------------------------------------------------------------------
def test_ddp_two_ranks_on_cpu(valued_toy, tmp_path):
    torchrun = Path(sys.executable).with_name("torchrun")
    if not torchrun.exists():
        pytest.skip(f"torchrun is not installed beside {sys.executable}")
    run_dir = tmp_path / "ddp"

    def torchrun_pretrain():
        return subprocess.run(
            [str(torchrun), "--standalone", "--nproc_per_node=2", "-m", "vep_torchrl.cli",
             *_argv(valued_toy, run_dir, "logger=none", steps=4, every=2)],
            capture_output=True, text=True, timeout=240, env={**os.environ, "OMP_NUM_THREADS": "1"},
        )

    done = torchrun_pretrain()
    assert done.returncode == 0, done.stderr[-4000:]
    assert done.stdout.count("4 steps, final loss") == 1  # rank 0 alone reports
    encoder = load_encoder(run_dir / "encoder")
    assert encoder.input_shape == (1, SIZE, SIZE)

    last = run_dir / "checkpoints" / "step_00000004"
    assert (last / "COMPLETE").exists()
    rank0 = torch.load(last / "trainer_rank0.pt", weights_only=True)
    rank1 = torch.load(last / "trainer_rank1.pt", weights_only=True)
    assert rank0["step"] == rank1["step"] == 4
    # each rank draws its own samples ...
    assert not torch.equal(rank0["generator"], rank1["generator"])
    assert rank0["sampler"]["pool"]["index"] != rank1["sampler"]["pool"]["index"]
    # ... while DDP keeps the weights (and the optimiser moments) identical
    _assert_same_tensors(rank0["model"], rank1["model"], "rank 0 vs rank 1 weights")
    assert _nested_equal(rank0["optimizer"], rank1["optimizer"])
    exported = load_file(str(run_dir / "encoder" / "encoder.safetensors"))
    _assert_same_tensors({k.removeprefix("encoder."): v for k, v in rank0["model"].items()}, exported, "rank 0 vs export")
    record = json.loads((last / "config.json").read_text())
    assert record["world_size"] == 2 and record["method"] == "vep"

    # both ranks refuse to start over an existing run without --resume (and leave it alone)
    before = {p.name: p.read_bytes() for p in last.iterdir()}
    again = torchrun_pretrain()
    assert again.returncode != 0
    assert again.stderr.count(f"error: {run_dir} holds a finished pretrain run: use --resume") == 2, again.stderr[-4000:]
    assert {p.name: p.read_bytes() for p in last.iterdir()} == before


# -- 6. learning --------------------------------------------------------------------------
def _alignment_ratio(encoder, ds: OfflineDataset) -> float:
    """Mean distance of equal-value frames of different tasks over that of one task's frames with |dv| > 0.3."""
    with torch.no_grad():
        z = encoder.eval()(ds.data["pixels"][:])
    value, task = ds.data["mc_value"][:], ds.data["task"][:]
    valued = value > 0
    z, value, task = z[valued], value[valued], task[valued]
    d = torch.cdist(z, z)
    dv = (value[:, None] - value[None]).abs()
    other_task = task[:, None] != task[None]
    equal_value_across = other_task & (dv < 0.02)
    far_within = ~other_task & (dv > 0.3)
    assert equal_value_across.sum() > 100 and far_within.sum() > 100
    return float(d[equal_value_across].mean() / d[far_within].mean())


def test_vep_aligns_tasks_by_value_and_tcn_does_not(tmp_path):
    ds = OfflineDataset.load(_toy(tmp_path / "toy", values=True, episodes=8))
    torch.manual_seed(0)
    untrained = _alignment_ratio(ConvEncoder(1, SIZE, 64), ds)
    assert untrained > 1.2  # raw pixels: the task's look dominates, not the value
    ratios = {}
    for method in ("vep", "tcn"):
        run_dir = tmp_path / method
        config = PretrainConfig.load(None, [
            f"dataset={ds.path}", f"run_dir={run_dir}", f"method={method}", "steps=200", "batch_size=32",
            "optimizer.lr=0.001", "optimizer.betas=[0.5, 0.999]", "seed=0", "checkpoint_every=200",
            "logger=none", "threads=1",
        ])
        Pretrainer(config).run()
        ratios[method] = _alignment_ratio(load_encoder(run_dir / "encoder"), ds)
    # seeds 0-6 give 0.60-0.68 for vep and 2.0-2.8 for tcn
    assert ratios["vep"] < 0.85, ratios
    assert ratios["tcn"] > 1.3, ratios
