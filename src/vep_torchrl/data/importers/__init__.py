"""Importers from published dataset formats in local folders (no network)."""

from .dqn_replay import import_d4rl_atari, import_dqn_replay
from .torchrl_memmap import import_torchrl_dataset

__all__ = ["import_d4rl_atari", "import_dqn_replay", "import_torchrl_dataset"]
