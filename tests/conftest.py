"""Shared test fixtures."""

import os
from pathlib import Path

import pytest
import torch


def pytest_configure(config):
    """Under pytest-xdist, each worker's share of the cores: torch, OpenMP (scikit-learn) and
    the processes a test starts would otherwise each run as many threads as there are cores,
    and two workers on two cores oversubscribe them."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0"))
    if workers > 1:
        from vep_torchrl.config_checks import usable_cpus

        threads = max(1, usable_cpus() // workers)
        os.environ.setdefault("OMP_NUM_THREADS", str(threads))
        torch.set_num_threads(threads)


@pytest.fixture(autouse=True)
def _restore_torch_state():
    """In-process runs call torch.set_num_threads and torch.manual_seed; undo both after each test."""
    threads, rng = torch.get_num_threads(), torch.get_rng_state()
    yield
    torch.set_num_threads(threads)
    torch.set_rng_state(rng)


@pytest.fixture
def crash_on_game(monkeypatch):
    """``crash_on_game("Phoenix")`` makes creating that Atari game's player raise
    ``OSError("killed")`` (a collection dying there); ``crash_on_game(None)`` undoes it."""
    from vep_torchrl.envs import atari_ale

    original = atari_ale.AtariShooterPlayer.__init__

    def crash(game_to_crash):
        def init(self, game, *args, **kwargs):
            if game == game_to_crash:
                raise OSError("killed")
            original(self, game, *args, **kwargs)

        monkeypatch.setattr(atari_ale.AtariShooterPlayer, "__init__", init if game_to_crash else original)

    return crash


@pytest.fixture(scope="module")
def small_toy(tmp_path_factory) -> Path:
    """A two-task toy dataset of 36x36 frames with Monte Carlo values (gamma 0.95, reset on
    reward), made once per test module; tests read it and never write to it."""
    from vep_torchrl import make_toy_dataset

    path = tmp_path_factory.mktemp("data") / "toy"
    make_toy_dataset(num_tasks=2, episodes_per_task=4, max_steps=40, track=8, size=36, seed=0, path=path).add_values(
        0.95, reset_on_reward=True)
    return path
