"""The example trainers run as a user would run them (tiny budgets)."""

import subprocess
import sys
from pathlib import Path

from vep_torchrl.models import load_encoder

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _run(script: str, *args: str) -> str:
    done = subprocess.run([sys.executable, str(EXAMPLES / script), *args], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_pretrain_example_writes_a_loadable_encoder(tmp_path):
    out = _run("pretrain_vep.py", "--steps", "3", "--batch-size", "8", "--out", str(tmp_path / "enc"))
    assert "encoder written to" in out
    assert load_encoder(tmp_path / "enc").embed_dim == 64


def test_ppo_example_trains_on_a_shooter():
    out = _run("ppo_frozen_encoder.py", "--total-frames", "256", "--frames-per-batch", "128", "--num-envs", "2", "--epochs", "1")
    assert "episodes; mean score of the last 20" in out
