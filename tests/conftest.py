"""Shared test fixtures."""

import pytest
import torch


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
