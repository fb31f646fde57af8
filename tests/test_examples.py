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


def test_pretrain_example_trains_the_default_vep_and_refuses_a_used_folder(tmp_path):
    import importlib.util

    spec = importlib.util.spec_from_file_location("pretrain_vep", EXAMPLES / "pretrain_vep.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    from vep_torchrl.pretrain import PretrainConfig, get_method

    args, vep, defaults = example.Args(), get_method("vep"), PretrainConfig()
    assert vep.sampler_kwargs == {"v_thresh": args.v_thresh}
    assert vep.loss_kwargs == {"mining": "batch_all", "distance": "euclidean", "normalize": True, "margin": args.margin,
                               "v_thresh": args.v_thresh}
    assert (args.batch_size, args.lr, args.embed_dim) == (defaults.batch_size, defaults.optimizer["lr"], defaults.encoder["embed_dim"])
    assert defaults.optimizer["betas"] == [0.9, 0.999]  # torch.optim.Adam's own, which the example uses
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "mine.txt").write_text("precious")
    done = subprocess.run([sys.executable, str(EXAMPLES / "pretrain_vep.py"), "--steps", "1", "--out", str(tmp_path / "used")],
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 1 and "exists and is not an empty folder" in done.stderr
    assert (tmp_path / "used" / "mine.txt").read_text() == "precious"
    assert "(default: 0.2)" in _run("pretrain_vep.py", "--help")


def test_ppo_example_trains_on_a_shooter():
    out = _run("ppo_frozen_encoder.py", "--total-frames", "256", "--frames-per-batch", "128", "--num-envs", "2", "--epochs", "1")
    assert "episodes; mean score of the last 20" in out
    assert "Adam's learning rate (default: 0.0001)" in _run("ppo_frozen_encoder.py", "--help")


def test_navigation_data_quality_study_runs_and_plots(tmp_path):
    import json

    tiny = ["seeds=[0]", "test_games=[CMU]", "rl_on_train_games=false", "collect.frames_per_task=200", "collect.chunk_frames=100",
            "pretrain.steps=2", "pretrain.batch_size=8", "pretrain.checkpoint_every=2",
            "train.ppo={num_envs: 2, frames_per_batch: 64, total_frames: 64, collector_workers: 0}", "train.eval_episodes=1",
            "train.eval_max_steps=10", f"run_dir={tmp_path}"]
    out = _run("studies/nav_data_quality.py", "--datasets", "length < 400", "10% of the route", "--set", *tiny)
    assert "dataset 2/2: 10% of the route" in out
    study = json.loads((tmp_path / "data_quality.json").read_text())
    assert set(study["results"]) == {"length < 400", "10% of the route"} and "CMU" in study["results"]["length < 400"]
    assert (tmp_path / "data_quality.png").read_bytes()[:4] == b"\x89PNG"
    meta = json.loads((tmp_path / "length_lt_400" / "data" / "metadata.json").read_text())
    assert meta["extra"]["policy"] == {"kind": "route", "waypoints": 2, "length": [1, 399], "min_return": 12}
    assert not (tmp_path / "length_lt_400" / "eval_data").exists()  # the base config's diagnostics: {}


def test_follower_checkpoint_study_measures_every_kept_checkpoint(tmp_path):
    import json

    from vep_torchrl.cli import main

    run = tmp_path / "goto"
    assert main(["train", "env=antgoto:empty7x7", "encoder=none", f"run_dir={run}", "checkpoint_every=128", "keep_checkpoints=3",
                 "ppo={num_envs: 2, frames_per_batch: 128, minibatch: 64, total_frames: 256, epochs: 1, collector_workers: 0}",
                 "eval_episodes=1", "eval_max_steps=10"]) == 0
    out = _run("studies/ant_follower_checkpoints.py", str(run), "--mazes", "empty7x7", "--episodes", "2", "--max-steps", "15",
               "--out", str(tmp_path / "study"))
    assert "follower @ 128" in out and "follower @ 256" in out and "trot" in out
    study = json.loads((tmp_path / "study" / "follower_checkpoints.json").read_text())
    assert set(study["follower"]) == {"128", "256"}
    assert all(study["follower"][f]["empty7x7"]["episodes"] == 2 for f in study["follower"])
    assert 0.0 <= study["trot"]["empty7x7"]["success"] <= 1.0
    assert (tmp_path / "study" / "follower_checkpoints.png").read_bytes()[:4] == b"\x89PNG"
    _run("studies/ant_follower_checkpoints.py", str(run), "--mazes", "empty7x7", "--episodes", "1", "--max-steps", "5", "--checkpoints", "256",
         "--out", str(tmp_path / "one"))
    assert set(json.loads((tmp_path / "one" / "follower_checkpoints.json").read_text())["follower"]) == {"256"}
