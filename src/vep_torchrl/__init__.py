"""vep-torchrl: Value Explicit Pretraining (VEP) for PyTorch and TorchRL."""

from importlib.metadata import PackageNotFoundError, version

from .data import (
    DatasetMetadata,
    DatasetProblem,
    MonteCarloValue,
    OfflineDataset,
    OfflineDatasetWriter,
    TaskInfo,
    ValueIndex,
    import_d4rl_atari,
    import_dqn_replay,
    import_torchrl_dataset,
    make_toy_dataset,
    monte_carlo_values,
    normalize_per_task,
)
from .data.episode_index import EpisodeIndex
from .samplers import (
    EpisodeSampler,
    IndexedSampler,
    OccupancySampler,
    TemporalValueSampler,
    TimeContrastiveSampler,
    ValueTripletSampler,
    VIPSampler,
)

try:
    __version__ = version("vep-torchrl")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"

__all__ = [
    "DatasetMetadata",
    "DatasetProblem",
    "EpisodeIndex",
    "EpisodeSampler",
    "IndexedSampler",
    "MonteCarloValue",
    "OccupancySampler",
    "OfflineDataset",
    "OfflineDatasetWriter",
    "TaskInfo",
    "TemporalValueSampler",
    "TimeContrastiveSampler",
    "VIPSampler",
    "ValueIndex",
    "ValueTripletSampler",
    "__version__",
    "import_d4rl_atari",
    "import_dqn_replay",
    "import_torchrl_dataset",
    "make_toy_dataset",
    "monte_carlo_values",
    "normalize_per_task",
]
