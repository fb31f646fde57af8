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
from .losses import ContrastiveLoss, InfoNCELoss, TripletLoss, ValueRegressionLoss, VIPLoss
from .models import ConvEncoder, DMCVBEncoder, TEncoder, load_encoder, register_encoder, save_encoder
from .pretrain import Method, PretrainConfig, Pretrainer, register_method
from .samplers import (
    EpisodeSampler,
    IndexedSampler,
    OccupancySampler,
    TemporalValueSampler,
    TimeContrastiveSampler,
    ValueTripletSampler,
    VIPSampler,
)
from .transforms import FrozenEncoder, encoder_transforms

try:
    __version__ = version("vep-torchrl")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"

__all__ = [
    "ContrastiveLoss",
    "ConvEncoder",
    "DMCVBEncoder",
    "DatasetMetadata",
    "DatasetProblem",
    "EpisodeIndex",
    "EpisodeSampler",
    "FrozenEncoder",
    "IndexedSampler",
    "InfoNCELoss",
    "Method",
    "MonteCarloValue",
    "OccupancySampler",
    "OfflineDataset",
    "OfflineDatasetWriter",
    "PretrainConfig",
    "Pretrainer",
    "TEncoder",
    "TaskInfo",
    "TemporalValueSampler",
    "TimeContrastiveSampler",
    "TripletLoss",
    "VIPLoss",
    "VIPSampler",
    "ValueIndex",
    "ValueRegressionLoss",
    "ValueTripletSampler",
    "__version__",
    "encoder_transforms",
    "import_d4rl_atari",
    "import_dqn_replay",
    "import_torchrl_dataset",
    "load_encoder",
    "make_toy_dataset",
    "monte_carlo_values",
    "normalize_per_task",
    "register_encoder",
    "register_method",
    "save_encoder",
]
