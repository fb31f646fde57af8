"""``vep collect``: suboptimal, unlabeled demonstrations from behaviour policies, one
module per benchmark suite's collector (:mod:`.atari`, :mod:`.nav`, :mod:`.ant`); the
suites (``vep_torchrl.suites``) declare which one each uses.

Every collector has the same signature, ``collect(path, tasks, frames_per_task, *,
policy, workers, chunk_frames, seed, resume, ...)``, and writes each task's whole episodes
(pixels, unclipped rewards, terminated / truncated; no actions) through an
:class:`~vep_torchrl.data.OfflineDatasetWriter`. A task is played in segments of
``chunk_frames`` frames, each from its own seed and committed atomically as one chunk
(:func:`.common.fill_tasks`): an interrupted run keeps every finished chunk, and
``resume=True`` redoes only the missing or damaged ones, so (with one worker) a resumed
collection equals an uninterrupted one byte for byte. Episodes still running when a task's
budget is reached are dropped: a dataset holds whole episodes only. ``workers > 1`` plays
in several processes. The Atari shooters' behaviour policies are in :mod:`.policies`.
"""

from .ant import ANT_POLICIES, collect_ant_maze
from .atari import collect_atari, play_episodes
from .common import collect_tasks, episodes_from_workers, fill_tasks
from .nav import NAV_POLICIES, collect_street_nav, nav_episodes
from .policies import BehaviourPolicy, make_policy

__all__ = [
    "ANT_POLICIES",
    "NAV_POLICIES",
    "BehaviourPolicy",
    "collect_ant_maze",
    "collect_atari",
    "collect_street_nav",
    "collect_tasks",
    "episodes_from_workers",
    "fill_tasks",
    "make_policy",
    "nav_episodes",
    "play_episodes",
]
