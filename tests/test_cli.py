"""The `vep` command line: toy, values, inspect (summary, validation and exit codes)."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from vep_torchrl import OfflineDataset
from vep_torchrl.cli import main


def test_toy_values_inspect_pipeline(tmp_path, capsys):
    path = tmp_path / "toy"
    assert main(["toy", str(path), "--tasks", "2", "--episodes", "8", "--seed", "3"]) == 0
    assert main(["values", str(path), "--gamma", "0.9", "--reset-on-reward"]) == 0
    capsys.readouterr()
    assert main(["inspect", str(path), "--json", str(tmp_path / "summary.json")]) == 0
    out = capsys.readouterr().out
    assert "toy_0" in out and "toy_1" in out and "value histogram of toy_0" in out
    assert "valid: no problems found" in out
    report = json.loads((tmp_path / "summary.json").read_text())
    ds = OfflineDataset.load(path)
    assert report["summary"]["frames"] == len(ds)
    assert report["values"] == {"gamma": 0.9, "reset_on_reward": True, "binarize": True, "normalize": False}
    assert report["problems"] == []


def test_inspect_reports_problems_with_key_and_cause_and_fails(tmp_path, capsys):
    path = tmp_path / "toy"
    main(["toy", str(path), "--tasks", "1", "--episodes", "5"])
    ds = OfflineDataset.load(path)  # opened copy-on-write: corrupt the file on disk itself
    step = np.memmap(path / "data" / "step.memmap", dtype=ds.data["step"].numpy().dtype, mode="r+")
    step[4] = 42
    step.flush()
    del step
    capsys.readouterr()
    assert main(["inspect", str(path)]) == 1
    err = capsys.readouterr().err
    assert "1 problem(s)" in err and "step: step goes" in err and "frames 3->4" in err


def _one_line(capsys) -> str:
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and "Traceback" not in err, err
    return err


def test_errors_exit_2_with_a_message(tmp_path, capsys):
    assert main(["inspect", str(tmp_path / "missing")]) == 2
    assert "no dataset at" in _one_line(capsys)
    path = tmp_path / "toy"
    main(["toy", str(path), "--episodes", "3"])
    capsys.readouterr()
    assert main(["toy", str(path)]) == 2
    assert "already holds a finished dataset" in _one_line(capsys)
    assert main(["import", "d4rl-atari", str(tmp_path), str(tmp_path / "out")]) == 2
    assert "needs --game" in _one_line(capsys)


def test_usage_errors_are_one_line_not_the_usage(capsys):
    assert main(["values"]) == 2
    err = _one_line(capsys)
    assert "vep values: the following arguments are required: path (see `vep values --help`)" in err
    assert main(["values", "p", "--gamma", "high"]) == 2
    assert "argument --gamma: invalid float value: 'high'" in _one_line(capsys)


def test_config_commands_take_flags_between_overrides(tmp_path, capsys):
    # `vep pretrain steps=5 --resume dataset=X` once failed: "unrecognized arguments: dataset=X"
    from vep_torchrl.data import make_toy_dataset

    make_toy_dataset(2, 4, seed=0, path=tmp_path / "toy").add_values(0.95)
    assert main(["pretrain", "steps=5", "--resume", f"dataset={tmp_path / 'toy'}", f"run_dir={tmp_path / 'run'}"]) == 2
    err = _one_line(capsys)
    assert "unrecognized" not in err and "--resume" in err  # the run was reached: nothing to resume there
    assert main(["train", "seed=1", "--resume", "ppo.gamma=2", "env=toy:1"]) == 2
    assert _one_line(capsys) == "error: ppo.gamma must be in [0, 1], got 2.\n"


def test_values_without_reward_names_the_task(tmp_path, capsys):
    ds = OfflineDataset.from_arrays(torch.zeros(4, 1, 2, 2, dtype=torch.uint8), torch.zeros(4),
                                    done=torch.tensor([0, 1, 0, 1]).bool(), tasks=["Pong"], path=tmp_path / "d")
    assert len(ds) == 4
    assert main(["values", str(tmp_path / "d")]) == 2
    assert "'Pong' (task 0) has 4 frames but none with a non-zero value" in capsys.readouterr().err


def test_module_entry_point_runs():
    done = subprocess.run([sys.executable, "-m", "vep_torchrl.cli", "--help"], capture_output=True, text=True)
    assert done.returncode == 0 and "inspect" in done.stdout and "values" in done.stdout and "--debug" in done.stdout


def test_module_entry_point_errors_are_one_line(tmp_path):
    done = subprocess.run([sys.executable, "-m", "vep_torchrl.cli", "inspect"], capture_output=True, text=True)
    assert done.returncode == 2
    assert done.stderr == "error: vep inspect: the following arguments are required: path (see `vep inspect --help`)\n"


def test_help_gives_each_flag_its_default_and_lists_every_method(capsys):
    from vep_torchrl.pretrain import METHODS

    with pytest.raises(SystemExit):
        main(["toy", "--help"])
    text = capsys.readouterr().out
    assert "episodes per task (default: 20)" in text and "seeds the episodes (default: 0)" in text
    with pytest.raises(SystemExit):
        main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert all(name in text for name in METHODS)


def test_version_prints_the_installed_version(capsys):
    import vep_torchrl

    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0 and capsys.readouterr().out == f"vep-torchrl {vep_torchrl.__version__}\n"
