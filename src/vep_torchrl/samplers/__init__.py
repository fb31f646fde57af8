"""TorchRL replay-buffer samplers: the VEP value-triplet sampler and the baselines' samplers.

Each is a ``torchrl.data.replay_buffers.Sampler``: pass it to a ``TensorDictReplayBuffer``
(or ``OfflineDataset.as_replay_buffer``) and ``rb.sample()`` returns a ``[B, 3]`` TensorDict
(``[B, 4]`` for VIP, ``[B, S, 3]`` for the temporal variant).
"""

from .base import IndexedSampler
from .episodes import EpisodeSampler
from .frame_stack import FrameStackSampler, StackFrames
from .occupancy import OccupancySampler, truncated_geometric
from .temporal_value import TemporalValueSampler
from .time_contrastive import TimeContrastiveSampler
from .value_triplet import ValueTripletSampler
from .vip import VIPSampler

__all__ = [
    "EpisodeSampler",
    "FrameStackSampler",
    "IndexedSampler",
    "OccupancySampler",
    "StackFrames",
    "TemporalValueSampler",
    "TimeContrastiveSampler",
    "VIPSampler",
    "ValueTripletSampler",
    "truncated_geometric",
]
