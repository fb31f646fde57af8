"""The `vep` error policy: one line on stderr naming what is wrong, exit 2 for bad input and
1 for failures while running, tracebacks only with --debug / VEP_DEBUG=1; typed and ranged
config values; dataset metadata types; non-finite encoder weights."""

import json

import pytest
import torch

from vep_torchrl.cli import main, parse_args
from vep_torchrl.config import YamlSyntaxError
from vep_torchrl.data import make_toy_dataset
from vep_torchrl.data.schema import DatasetMetadata, TaskInfo
from vep_torchrl.errors import DatasetError, NoSpaceError, RunLockedError, UnsafeFileError
from vep_torchrl.models import ConvEncoder, load_encoder, save_encoder
from vep_torchrl.pretrain import PretrainConfig
from vep_torchrl.rl import PPOConfig, TrainConfig


def _one_error_line(capsys) -> str:
    """stderr, checked to be exactly one `error: ...` line without a traceback."""
    err = capsys.readouterr().err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ") and "Traceback" not in err
    return lines[0]


@pytest.fixture(autouse=True)
def _no_debug_env(monkeypatch):
    monkeypatch.delenv("VEP_DEBUG", raising=False)


@pytest.fixture(scope="module")
def valued_toy(tmp_path_factory):
    path = tmp_path_factory.mktemp("errors") / "toy"
    make_toy_dataset(2, 4, seed=0, path=path).add_values(0.95)
    return path


# -- argparse errors ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv, names",
    [
        ([], "the following arguments are required: command"),
        (["bogus"], "invalid choice: 'bogus'"),
        (["inspect"], "vep inspect: the following arguments are required: path"),
        (["toy", "x", "--tasks", "two"], "argument --tasks: invalid int value: 'two'"),
        (["pretrain", "steps=3", "--bogus"], "vep pretrain: unrecognized arguments: --bogus"),
        (["report", "runs/x", "extra"], "vep report: unrecognized arguments: extra"),
    ],
)
def test_argparse_errors_are_one_line_exit_2(argv, names, capsys):
    assert main(argv) == 2
    line = _one_error_line(capsys)
    assert names in line and "--help" in line and "usage:" not in line


# -- flags and overrides in any order ----------------------------------------------------


def test_flags_and_overrides_mix_in_any_order():
    for argv in (
        ["pretrain", "steps=5", "--resume", "dataset=X"],
        ["pretrain", "--resume", "steps=5", "dataset=X"],
        ["pretrain", "steps=5", "dataset=X", "--resume"],
        ["--debug", "pretrain", "steps=5", "--resume", "--config", "c.yaml", "dataset=X"],
    ):
        args = parse_args(argv)
        assert args.overrides == ["steps=5", "dataset=X"] and args.resume, argv
    args = parse_args(["train", "ppo.lr=1e-3", "--resume", "env=toy:1", "--config", "c.yaml", "seed=2"])
    assert args.overrides == ["ppo.lr=1e-3", "env=toy:1", "seed=2"] and args.resume and args.config == "c.yaml"
    args = parse_args(["experiment", "seeds=[0]", "--config", "c.yaml", "scale=smoke"])
    assert args.overrides == ["seeds=[0]", "scale=smoke"]
    args = parse_args(["demo", "seeds=[0]", "--run-dir", "r", "scale=smoke"])
    assert args.overrides == ["seeds=[0]", "scale=smoke"] and args.run_dir == "r"


def test_resume_between_overrides_reaches_the_run(valued_toy, tmp_path, capsys):
    run = tmp_path / "run"
    common = [f"dataset={valued_toy}", "batch_size=4", "checkpoint_every=2", "threads=1", "log_every=1"]
    assert main(["pretrain", "steps=2", f"run_dir={run}", *common]) == 0
    capsys.readouterr()
    # once "unrecognized arguments: dataset=..."; now a resumed run to 4 steps
    assert main(["pretrain", "steps=4", "--resume", f"run_dir={run}", *common]) == 0
    out = capsys.readouterr().out
    assert "4 steps, final loss" in out, out


# -- YAML errors ---------------------------------------------------------------------------


def test_malformed_config_file_names_file_line_and_column(tmp_path, capsys):
    file = tmp_path / "bad.yaml"
    file.write_text("steps: 3\nsampler: {v_thresh: 0.1\nbatch_size: 8\n")
    assert main(["pretrain", "--config", str(file)]) == 2
    line = _one_error_line(capsys)
    assert line.startswith(f"error: {file}:3:")
    file.write_text("steps: 3\n  batch_size: 8\n")
    assert main(["train", "--config", str(file)]) == 2
    line = _one_error_line(capsys)
    assert line.startswith(f"error: {file}:2:13: mapping values are not allowed here")
    with pytest.raises(YamlSyntaxError, match=rf"^{file}:2:13: "):
        PretrainConfig.load(file)
    with pytest.raises(ValueError):  # a YamlSyntaxError is a ValueError: bad input
        PretrainConfig.load(file)


def test_malformed_override_and_policy_yaml_are_one_line(tmp_path, capsys):
    assert main(["pretrain", "sampler={v_thresh: 0.1"]) == 2
    line = _one_error_line(capsys)
    assert line.startswith("error: override sampler='{v_thresh: 0.1':1:")
    assert main(["collect", str(tmp_path / "d"), "--policy", "{kind: sticky, repeat: [0.8}"]) == 2
    line = _one_error_line(capsys)
    assert "{kind: sticky, repeat: [0.8}" in line and ":1:" in line


def test_missing_config_file_is_named(tmp_path, capsys):
    assert main(["pretrain", "--config", str(tmp_path / "nope.yaml")]) == 2
    assert f"config file {tmp_path / 'nope.yaml'} does not exist" in _one_error_line(capsys)


# -- typed config values -------------------------------------------------------------------


@pytest.mark.parametrize(
    "command, override, message",
    [
        ("pretrain", "seed=abc", "seed must be an integer, got 'abc' (str)."),
        ("pretrain", "steps=true", "steps must be an integer, got True (bool)."),
        ("pretrain", "optimizer.lr=abc", "optimizer.lr must be a number, got 'abc' (str)."),
        ("pretrain", "encoder.embed_dim=abc", "encoder.embed_dim must be an integer, got 'abc' (str)."),
        ("pretrain", "threads=two", "threads must be an integer or null, got 'two' (str)."),
        ("pretrain", "collapse_spread=[1]", "collapse_spread must be a number, got [1] (list)."),
        ("pretrain", "method=3", "method must be a string, got 3 (int)."),
        ("pretrain", "probe.every=true", "probe.every must be an integer, got True (bool)."),
        ("train", "seed=abc", "seed must be an integer, got 'abc' (str)."),
        ("train", "eval_deterministic=maybe", "eval_deterministic must be true or false, got 'maybe' (str)."),
        ("train", "encoder_arch.embed_dim=1.5", "encoder_arch.embed_dim must be an integer, got 1.5 (float)."),
        ("train", "ppo.lr=abc", "ppo.lr must be a number, got 'abc' (str)."),
        ("train", "ppo.total_frames=true", "ppo.total_frames must be an integer, got True (bool)."),
        ("train", "ppo.extra_keys=[1]", "ppo.extra_keys[0] must be a string, got 1 (int)."),
        ("experiment", "seeds=[0, a]", "seeds[1] must be an integer, got 'a' (str)."),
        ("experiment", "rl_on_train_games=3", "rl_on_train_games must be true or false, got 3 (int)."),
        ("experiment", "pretrain.optimizer.lr=abc", "pretrain (vep): optimizer.lr must be a number, got 'abc' (str)."),
        ("experiment", "train.ppo.total_frames=many", "train.ppo.total_frames must be an integer, got 'many' (str)."),
    ],
)
def test_config_values_are_typed(command, override, message, capsys):
    assert main([command, override]) == 2
    assert _one_error_line(capsys) == f"error: {message}"


def test_types_accept_what_fits():
    config = PretrainConfig.load(None, ["optimizer.lr=1", "collapse_spread=0.5", "threads=null", "seed=3"])
    assert config.optimizer["lr"] == 1 and config.threads is None
    assert TrainConfig.load(None, ["env=toy:1", "ppo.gamma=1", "ppo.clip_value=null"]).ppo_config().gamma == 1


# -- ranges ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "override, message",
    [
        ("ppo.gamma=1.5", "ppo.gamma must be in [0, 1], got 1.5."),
        ("ppo.lmbda=-0.1", "ppo.lmbda must be in [0, 1], got -0.1."),
        ("ppo.clip_epsilon=-1", "ppo.clip_epsilon must be a finite number > 0, got -1."),
        ("ppo.lr=0", "ppo.lr must be a finite number > 0, got 0."),
        ("ppo.lr=.nan", "ppo.lr must be a finite number > 0, got nan."),
        ("ppo.epochs=0", "ppo.epochs must be an integer >= 1, got 0."),
        ("ppo.minibatch=-5", "ppo.minibatch must be an integer >= 1, got -5."),
        ("ppo.entropy_coeff=-0.01", "ppo.entropy_coeff must be a finite number >= 0, got -0.01."),
        ("ppo.clip_value=0", "ppo.clip_value must be a finite number > 0, or null (no value clipping), got 0."),
        ("ppo.max_grad_norm=-1", "ppo.max_grad_norm must be a finite number > 0, got -1."),
        ("ppo.hidden=-1", "ppo.hidden must be an integer >= 0 (0: one linear layer per head), got -1."),
    ],
)
def test_ppo_ranges_are_checked_when_the_config_is_read(override, message, tmp_path, capsys):
    assert main(["train", "env=toy:1", override, f"run_dir={tmp_path / 'r'}"]) == 2
    assert _one_error_line(capsys) == f"error: {message}"
    assert not (tmp_path / "r").exists()


def test_ppo_config_validate_alone():
    with pytest.raises(ValueError, match=r"ppo\.gamma must be in \[0, 1\], got 1\.5"):
        PPOConfig(gamma=1.5).validate()
    with pytest.raises(ValueError, match=r"ppo\.seed must be an integer, got '1' \(str\)"):
        PPOConfig(seed="1").validate()
    PPOConfig().validate()


@pytest.mark.parametrize(
    "override, message",
    [
        ("optimizer.lr=0", "optimizer.lr must be a finite number > 0, got 0."),
        ("optimizer.lr=-1e-3", "optimizer.lr must be a finite number > 0, got -0.001."),
        ("optimizer.betas=[0.5, 1.5]", "optimizer.betas must be two numbers in [0, 1), e.g. [0.5, 0.999], got [0.5, 1.5]."),
        ("optimizer.weight_decay=-1", "optimizer.weight_decay must be a finite number >= 0, got -1."),
        ("optimizer.name=sgd", "optimizer.name must be one of ['adam', 'adamw'], got 'sgd'."),
        ("sampler.v_thresh=1.5", "sampler.v_thresh must be in (0, 1) for method 'vep'"),
        ("sampler.v_thresh=0", "sampler.v_thresh must be in (0, 1) for method 'vep'"),
        ("collapse_spread=2", "collapse_spread must be in (0, 1) (a ratio to the starting spread), got 2."),
        ("collapse_patience=0", "collapse_patience must be an integer >= 1, got 0."),
        ("threads=0", "threads must be an integer >= 1, or null (torch's default), got 0."),
        ("encoder.embed_dim=0", "encoder.embed_dim must be an integer >= 1, got 0."),
        ("probe={every: 10, held_out: 1.5}", "probe.held_out is the share of episodes held out, in (0, 1); got 1.5."),
    ],
)
def test_pretrain_ranges_are_checked_when_the_config_is_read(override, message, capsys):
    assert main(["pretrain", override]) == 2
    assert _one_error_line(capsys).startswith(f"error: {message}")


def test_temporal_v_thresh_may_be_unbounded():
    assert PretrainConfig.load(None, ["method=vep_temporal", "sampler.v_thresh=null"]).sampler == {"v_thresh": None}
    with pytest.raises(ValueError, match=r"sampler\.v_thresh must be a number > 0, or null"):
        PretrainConfig.load(None, ["method=vep_temporal", "sampler.v_thresh=-1"])


# -- dataset metadata ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "field, value, names",
    [
        ("tasks", 5, "field 'tasks' must be a list of task names or mappings, got 5 (int)"),
        ("tasks", [3], "tasks[0] is 3 (int)"),
        ("tasks", [{"name": "a", "colour": "red"}], "tasks[0]: task 'a' has unknown key(s) ['colour']"),
        ("frame_shape", "84x84", "field 'frame_shape' must be a list of positive integers"),
        ("frame_shape", [1, 2.5, 3], "field 'frame_shape' must be a list of positive integers"),
        ("num_frames", -1, "field 'num_frames' must be an integer >= 0, got -1 (int)"),
        ("num_episodes", "8", "field 'num_episodes' must be an integer >= 0, got '8' (str)"),
    ],
)
def test_metadata_types_are_checked_naming_file_and_field(tmp_path, capsys, field, value, names):
    path = tmp_path / "toy"
    make_toy_dataset(2, 4, seed=0, path=path)
    file = path / "metadata.json"
    meta = json.loads(file.read_text())
    meta[field] = value
    file.write_text(json.dumps(meta))
    assert main(["values", str(path)]) == 2
    line = _one_error_line(capsys)
    assert line.startswith(f"error: {file}: ") and names in line


def test_task_coerce_names_unknown_keys():
    with pytest.raises(ValueError, match=r"task 'Pong' has unknown key\(s\) \['game', 'seeed'\]"):
        TaskInfo.coerce({"name": "Pong", "seeed": 1, "game": "x"})
    with pytest.raises(ValueError, match="a task mapping needs a 'name'"):
        TaskInfo.coerce({"env": "ale"})
    assert TaskInfo.coerce({"name": "Pong", "seed": 3}).seed == 3
    with pytest.raises(ValueError, match=r"metadata: field 'tasks' must be a list"):
        DatasetMetadata.from_dict({"tasks": 5, "frame_shape": [1, 2, 2], "num_frames": 0, "num_episodes": 0})


# -- encoder weights -----------------------------------------------------------------------


def test_nan_encoder_weights_are_refused_naming_the_tensor(tmp_path, valued_toy, capsys):
    encoder = ConvEncoder(1, 36, 16)
    name, weight = next((k, v) for k, v in encoder.state_dict().items() if v.is_floating_point())
    with torch.no_grad():
        weight.view(-1)[0] = float("nan")
    path = save_encoder(encoder, tmp_path / "enc")
    message = f"{path}/encoder.safetensors: weight {name} holds NaN/inf values; the checkpoint is corrupt (re-export it, or retrain)"
    with pytest.raises(ValueError) as info:
        load_encoder(path)
    assert str(info.value) == message
    assert main(["evaluate", str(path), str(valued_toy)]) == 2
    assert _one_error_line(capsys) == f"error: {message}"


# -- runtime failures, unexpected errors, --debug ----------------------------------------


def _failing(monkeypatch, err: BaseException) -> None:
    def command(args):
        raise err

    monkeypatch.setattr("vep_torchrl.cli.commands.cmd_report", command)


@pytest.mark.parametrize(
    "err, code, line",
    [
        (DatasetError("data/x/pixels: wrong size; re-create it"), 1, "error: data/x/pixels: wrong size; re-create it"),
        (UnsafeFileError("data/x holds a pickle; refused"), 1, "error: data/x holds a pickle; refused"),
        (RunLockedError("runs/x is locked by pid 12"), 1, "error: runs/x is locked by pid 12"),
        (NoSpaceError("no space left for runs/x: free 2 GB"), 1, "error: no space left for runs/x: free 2 GB"),
        (PermissionError(13, "Permission denied", "runs/x"), 1, "error: [Errno 13] Permission denied: 'runs/x'"),
        (RuntimeError("the collector died"), 1, "error: the collector died"),
        (KeyError("unknown method 'vepp'; known: tcn, vep"), 2, "error: unknown method 'vepp'; known: tcn, vep"),
        (KeyError("vepp"), 2, "error: missing key 'vepp'"),
        (ValueError("first line:\n  second line\nthird"), 2, "error: first line: second line; third"),
        (TypeError("bad type"), 2, "error: bad type"),
        (FileExistsError("runs/x exists: pass --resume"), 2, "error: runs/x exists: pass --resume"),
        (ZeroDivisionError("division by zero"), 1,
         "error: unexpected ZeroDivisionError: division by zero (rerun with --debug for the traceback)"),
        (AttributeError("'NoneType' object has no attribute 'x'"), 1,
         "error: unexpected AttributeError: 'NoneType' object has no attribute 'x' (rerun with --debug for the traceback)"),
    ],
)
def test_errors_are_one_line_with_their_exit_code(monkeypatch, capsys, err, code, line):
    _failing(monkeypatch, err)
    assert main(["report", "runs/x"]) == code
    assert _one_error_line(capsys) == line


def test_keyboard_interrupt_exits_130_on_one_line(monkeypatch, capsys):
    _failing(monkeypatch, KeyboardInterrupt())
    assert main(["report", "runs/x"]) == 130
    assert "interrupted" in _one_error_line(capsys)


@pytest.mark.parametrize("argv", [["--debug", "report", "runs/x"], ["report", "runs/x", "--debug"], ["report", "--debug", "runs/x"]])
def test_debug_before_or_after_the_subcommand_reraises(monkeypatch, argv):
    _failing(monkeypatch, ZeroDivisionError("boom"))
    with pytest.raises(ZeroDivisionError, match="boom"):
        main(argv)


def test_debug_env_reraises(monkeypatch):
    monkeypatch.setenv("VEP_DEBUG", "1")
    with pytest.raises(ValueError, match="seed must be an integer"):
        main(["pretrain", "seed=abc"])


def test_debug_shows_the_traceback_from_the_command_line(tmp_path):
    import subprocess
    import sys

    done = subprocess.run([sys.executable, "-m", "vep_torchrl.cli", "pretrain", "seed=abc", "--debug"],
                          capture_output=True, text=True)
    assert done.returncode == 1 and "Traceback (most recent call last)" in done.stderr
    assert "ValueError: seed must be an integer" in done.stderr
