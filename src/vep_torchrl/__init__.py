"""vep-torchrl: Value Explicit Pretraining (VEP) for PyTorch and TorchRL.

``import vep_torchrl`` is light: it registers the ``vep/*`` gymnasium ids (lazily, see
:mod:`vep_torchrl.envs.registration`) and imports nothing else. The names of ``__all__``
(the classes a user composes or extends: datasets, samplers, losses, encoders, transforms,
envs, configs, PPO, ...) are imported from their subpackages on first use.
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING

from .envs.registration import register_envs
from .lazy import lazy_attributes

register_envs()

try:
    __version__ = version("vep-torchrl")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"

if TYPE_CHECKING:  # what the lazy names are, for type checkers and editors
    from .collect import BehaviourPolicy
    from .config import YamlConfig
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
    from .envs import AntGoToEnv, AntMazeEnv, AtariShooterEnv, StreetNavEnv, ToyClimbEnv
    from .experiment import ExperimentConfig
    from .losses import ContrastiveLoss, EmbeddingLoss, InfoNCELoss, TripletLoss, ValueRegressionLoss, VIPLoss
    from .models import (
        ConvEncoder,
        DMCVBEncoder,
        ImageEncoder,
        TEncoder,
        build_encoder,
        load_encoder,
        register_encoder,
        save_encoder,
    )
    from .pretrain import Method, PretrainConfig, Pretrainer, register_method
    from .pretrain.collapse import CollapseMonitor, CollapseWarning
    from .pretrain.probe import OnlineProbe
    from .rl import PPO, FrameStackEncoder, PPOConfig, TrainConfig
    from .samplers import (
        EpisodeSampler,
        FrameStackSampler,
        IndexedSampler,
        OccupancySampler,
        StackFrames,
        TemporalValueSampler,
        TimeContrastiveSampler,
        ValueTripletSampler,
        VIPSampler,
    )
    from .samplers.subset import SubsetSampler
    from .samplers.wrapper import SamplerWrapper
    from .suite import Suite, register_suite
    from .transforms import FitFrames, FrozenEncoder, GrayFrames, ResizeFrames, encoder_transforms

# public name -> the module it is imported from (relative to this package)
_EXPORTS: dict[str, str] = {
    # data
    "DatasetMetadata": "data",
    "DatasetProblem": "data",
    "EpisodeIndex": "data.episode_index",
    "MonteCarloValue": "data",
    "OfflineDataset": "data",
    "OfflineDatasetWriter": "data",
    "TaskInfo": "data",
    "ValueIndex": "data",
    "import_d4rl_atari": "data",
    "import_dqn_replay": "data",
    "import_torchrl_dataset": "data",
    "make_toy_dataset": "data",
    "monte_carlo_values": "data",
    "normalize_per_task": "data",
    # collection and benchmark suites
    "BehaviourPolicy": "collect",
    "Suite": "suite",
    "register_suite": "suite",
    # envs
    "AntGoToEnv": "envs",
    "AntMazeEnv": "envs",
    "AtariShooterEnv": "envs",
    "StreetNavEnv": "envs",
    "ToyClimbEnv": "envs",
    # samplers
    "EpisodeSampler": "samplers",
    "FrameStackSampler": "samplers",
    "IndexedSampler": "samplers",
    "OccupancySampler": "samplers",
    "SamplerWrapper": "samplers.wrapper",
    "StackFrames": "samplers",
    "SubsetSampler": "samplers.subset",
    "TemporalValueSampler": "samplers",
    "TimeContrastiveSampler": "samplers",
    "VIPSampler": "samplers",
    "ValueTripletSampler": "samplers",
    # losses
    "ContrastiveLoss": "losses",
    "EmbeddingLoss": "losses",
    "InfoNCELoss": "losses",
    "TripletLoss": "losses",
    "VIPLoss": "losses",
    "ValueRegressionLoss": "losses",
    # encoders
    "ConvEncoder": "models",
    "DMCVBEncoder": "models",
    "ImageEncoder": "models",
    "TEncoder": "models",
    "build_encoder": "models",
    "load_encoder": "models",
    "register_encoder": "models",
    "save_encoder": "models",
    # pretraining
    "CollapseMonitor": "pretrain.collapse",
    "CollapseWarning": "pretrain.collapse",
    "Method": "pretrain",
    "OnlineProbe": "pretrain.probe",
    "PretrainConfig": "pretrain",
    "Pretrainer": "pretrain",
    "register_method": "pretrain",
    # transforms
    "FitFrames": "transforms",
    "FrozenEncoder": "transforms",
    "GrayFrames": "transforms",
    "ResizeFrames": "transforms",
    "encoder_transforms": "transforms",
    # reinforcement learning, experiments, configs
    "ExperimentConfig": "experiment",
    "FrameStackEncoder": "rl",
    "PPO": "rl",
    "PPOConfig": "rl",
    "TrainConfig": "rl",
    "YamlConfig": "config",
}

__all__ = [
    "PPO",
    "AntGoToEnv",
    "AntMazeEnv",
    "AtariShooterEnv",
    "BehaviourPolicy",
    "CollapseMonitor",
    "CollapseWarning",
    "ContrastiveLoss",
    "ConvEncoder",
    "DMCVBEncoder",
    "DatasetMetadata",
    "DatasetProblem",
    "EmbeddingLoss",
    "EpisodeIndex",
    "EpisodeSampler",
    "ExperimentConfig",
    "FitFrames",
    "FrameStackEncoder",
    "FrameStackSampler",
    "FrozenEncoder",
    "GrayFrames",
    "ImageEncoder",
    "IndexedSampler",
    "InfoNCELoss",
    "Method",
    "MonteCarloValue",
    "OccupancySampler",
    "OfflineDataset",
    "OfflineDatasetWriter",
    "OnlineProbe",
    "PPOConfig",
    "PretrainConfig",
    "Pretrainer",
    "ResizeFrames",
    "SamplerWrapper",
    "StackFrames",
    "StreetNavEnv",
    "SubsetSampler",
    "Suite",
    "TEncoder",
    "TaskInfo",
    "TemporalValueSampler",
    "TimeContrastiveSampler",
    "ToyClimbEnv",
    "TrainConfig",
    "TripletLoss",
    "VIPLoss",
    "VIPSampler",
    "ValueIndex",
    "ValueRegressionLoss",
    "ValueTripletSampler",
    "YamlConfig",
    "__version__",
    "build_encoder",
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
    "register_suite",
    "save_encoder",
]


__getattr__, __dir__ = lazy_attributes(__name__, globals(), _EXPORTS, __all__)
