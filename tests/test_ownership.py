"""Nothing a user owns changes behind their back: each test reproduces one way a dataset,
a run or the terminal used to be changed, hidden or blown up without a word, and checks
the behaviour now (files readable under the umask, bounded configs, values that are not
swapped, task names that cannot spoof the output)."""

import json
import os
import stat
from pathlib import Path

import pytest

from vep_torchrl import OfflineDataset, make_toy_dataset
from vep_torchrl.cli import main

PRETRAIN = ["batch_size=4", "checkpoint_every=2", "threads=1", "log_every=1", "logger=none"]


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


@pytest.fixture
def toy(tmp_path):
    ds = make_toy_dataset(2, 6, seed=0, path=tmp_path / "toy")
    ds.add_values(0.95)
    return tmp_path / "toy"


@pytest.fixture
def umask():
    """``umask(mask)`` sets the process's umask for the test; the old one comes back after."""
    before = os.umask(0o022)
    yield os.umask
    os.umask(before)


# -- files others can read: every file honours the umask, like open() ------------------------
@pytest.mark.parametrize("mask", [0o022, 0o027], ids=["umask022", "umask027"])
def test_every_file_written_has_the_mode_the_umask_gives(tmp_path, umask, mask, capsys):
    umask(mask)
    data, run = tmp_path / "toy", tmp_path / "run"
    assert main(["toy", str(data), "--tasks", "2", "--episodes", "6"]) == 0
    assert main(["values", str(data), "--gamma", "0.9"]) == 0
    assert main(["inspect", str(data), "--json", str(tmp_path / "inspect.json")]) == 0
    assert main(["pretrain", f"dataset={data}", f"run_dir={run}", "steps=2", *PRETRAIN]) == 0
    files = [p for p in tmp_path.rglob("*") if p.name != ".lock"]
    assert {p.name for p in files} >= {"metadata.json", "config.json", "summary.json", "encoder.safetensors",
                                      "trainer_rank0.pt", "manifest.json", "inspect.json"}
    wrong = {str(p.relative_to(tmp_path)): oct(stat.S_IMODE(p.stat().st_mode)) for p in files
             if stat.S_IMODE(p.stat().st_mode) != (0o777 if p.is_dir() else 0o666) & ~mask}
    assert not wrong, wrong  # metadata, configs, summaries and encoders were 0600, their folders 0700
