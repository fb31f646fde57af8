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


def test_navigation_data_quality_study_runs_and_plots(tmp_path):
    import json

    tiny = ["seeds=[0]", "test_games=[CMU]", "rl_on_train_games=false", "collect.frames_per_city=200", "collect.chunk_frames=100",
            "pretrain.steps=2", "pretrain.batch_size=8", "pretrain.checkpoint_every=2",
            "train.ppo={num_envs: 2, frames_per_batch: 64, total_frames: 64, collector_workers: 0}", "train.eval_episodes=1",
            "train.eval_max_steps=10", f"run_dir={tmp_path}"]
    out = _run("nav_data_quality.py", "--datasets", "length < 400", "10% of the route", "--set", *tiny)
    assert "dataset 2/2: 10% of the route" in out
    study = json.loads((tmp_path / "data_quality.json").read_text())
    assert set(study["results"]) == {"length < 400", "10% of the route"} and "CMU" in study["results"]["length < 400"]
    assert (tmp_path / "data_quality.png").read_bytes()[:4] == b"\x89PNG"
    meta = json.loads((tmp_path / "length_lt_400" / "data" / "metadata.json").read_text())
    assert meta["extra"]["policy"] == {"kind": "route", "waypoints": 2, "length": [1, 399], "min_return": 12}
    assert not (tmp_path / "length_lt_400" / "eval_data").exists()  # the base config's diagnostics: {}
