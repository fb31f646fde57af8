"""The offline data layer: dataset contract, Monte Carlo values, value index, importers."""

from .dataset import OfflineDataset
from .importers import import_d4rl_atari, import_dqn_replay, import_torchrl_dataset
from .schema import DatasetMetadata, TaskInfo
from .toy import make_toy_dataset
from .validation import DatasetProblem
from .value_index import ValueIndex
from .values import MonteCarloValue, monte_carlo_values, normalize_per_task
from .writer import OfflineDatasetWriter

__all__ = [
    "DatasetMetadata",
    "DatasetProblem",
    "MonteCarloValue",
    "OfflineDataset",
    "OfflineDatasetWriter",
    "TaskInfo",
    "ValueIndex",
    "import_d4rl_atari",
    "import_dqn_replay",
    "import_torchrl_dataset",
    "make_toy_dataset",
    "monte_carlo_values",
    "normalize_per_task",
]
