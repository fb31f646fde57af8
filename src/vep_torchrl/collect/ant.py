"""Collecting the ant mazes: the trot demonstrator, the PPO waypoint follower or random
actions, 9-channel frames of the three cameras."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from torchrl.envs import ExplorationType
from torchrl.envs.utils import set_exploration_type

from ..data.schema import STATE
from ..data.writer import OfflineDatasetWriter
from .common import collect_tasks

__all__ = ["ANT_POLICIES", "GoToPolicy", "collect_ant_maze"]


class GoToPolicy:
    """A trained go-to-target policy (a ``vep train env=antgoto:<maze> encoder=none`` run):
    :func:`goto_observation` -> float32 ``[8]`` action, the mode of its action distribution.

    ``checkpoint``: the frame count of the checkpoint to act with (the run keeps
    ``keep_checkpoints`` of them); None: the newest.
    """

    def __init__(self, run_dir: str | Path, checkpoint: int | None = None):
        from ..rl.train import load_trained  # a trained run: this layer sits above rl/

        # one 8-float observation at a time: the CPU, whatever device the run trained on
        ppo, config = load_trained(run_dir, frames=checkpoint, device="cpu")
        if ppo.encoder is not None or list(ppo.config.extra_keys) != ["observation"]:
            raise ValueError(f"{run_dir} is not a go-to-target run (env=antgoto:<maze> encoder=none); it trained {config.env} "
                             f"with encoder {config.encoder!r}.")
        self.run_dir, self.frames, self.actor = Path(run_dir), ppo.frames, ppo.actor

    @torch.no_grad()
    def __call__(self, observation: np.ndarray) -> np.ndarray:
        td = TensorDict({"observation": torch.as_tensor(observation, dtype=torch.float32)[None]}, batch_size=[1])
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return self.actor(td)["action"][0].numpy()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.run_dir)!r}, checkpoint={self.frames})"



ANT_POLICIES = ("trot", "follower", "random")


def _ant_policy(policy: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    spec = dict(policy)
    kind = spec.pop("kind", None)
    options = {"trot": {"detour", "noise"}, "follower": {"run", "checkpoint", "detour", "noise"}, "random": set()}.get(kind)
    if options is None or not set(spec) <= options or (kind == "follower" and "run" not in spec):
        raise ValueError(f"bad ant-maze policy {policy!r}: use {{kind: trot}} (options detour: 0.0, noise: 0.0), "
                         "{kind: follower, run: <a vep train env=antgoto:... run>} (options checkpoint: <frames>, detour, noise) "
                         "or {kind: random}.")
    return kind, spec


def _ant_demonstrators(kind: str, spec: dict[str, Any], envs: list, rng: np.random.Generator) -> list:
    """The demonstrator of an ant-maze policy spec in each of ``envs`` (None: uniform random
    actions); a follower's policy is loaded once for all of them."""
    if kind == "trot":
        from ..envs.ant_demonstrator import TrotDemonstrator

        return [TrotDemonstrator(env, rng, **spec) for env in envs]
    if kind == "follower":
        from ..envs.ant_goto import FollowerDemonstrator

        policy = GoToPolicy(spec["run"], spec.get("checkpoint"))
        dials = {k: spec[k] for k in ("detour", "noise") if k in spec}
        return [FollowerDemonstrator(env, policy, rng, **dials) for env in envs]
    return [None] * len(envs)


def _maze_episodes(task: str, policy: dict[str, Any], env_kwargs: dict[str, Any],
                   seed: Sequence[int]) -> Iterator[tuple[torch.Tensor, torch.Tensor, bool, dict[str, torch.Tensor]]]:
    """Episodes of ``policy`` in an ant maze as tensors, forever: 9-channel frames, the
    dataset reward (1 on the frame whose action reaches the goal, else 0), reached, and the
    ``"state"`` of each frame (float32, :data:`~vep_torchrl.envs.ant_maze.DATASET_STATE_LAYOUT`)."""
    from ..envs.ant_maze import AntMaze

    kind, spec = _ant_policy(policy)
    rng = np.random.default_rng(seed)
    # a list of styles (DMC-VB's training styles 2-5): one env per style, each episode in one
    styles = env_kwargs.get("style", 2)
    styles = list(styles) if isinstance(styles, (list, tuple)) else [styles]
    envs = [AntMaze(task, **{"start_goal": "random", "seed": int(rng.integers(2**31)), **env_kwargs, "style": s}) for s in styles]
    demos = _ant_demonstrators(kind, spec, envs, rng)
    try:
        while True:
            pick = int(rng.integers(len(envs)))
            env, demo = envs[pick], demos[pick]
            env.reset(rng)
            if demo is not None:
                demo.begin()
            frames, states, terminated, truncated = [], [], False, False
            while not (terminated or truncated):
                frames.append(env.pixels())
                states.append(env.dataset_state())
                action = demo.act() if demo is not None else rng.uniform(-1.0, 1.0, 8).astype(np.float32)
                _, terminated, truncated = env.step(action)
            rewards = torch.zeros(len(frames))
            rewards[-1] = float(terminated)  # the paper's pretraining reward: 1 where the goal is reached
            yield torch.from_numpy(np.stack(frames)), rewards, terminated, {STATE: torch.from_numpy(np.stack(states))}
    finally:
        for env in envs:
            env.close()


def collect_ant_maze(
    path: str,
    tasks: Sequence[str],
    frames_per_task: int,
    *,
    policy: dict[str, Any] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    workers: int = 1,
    chunk_frames: int = 24_000,
    seed: int = 0,
    resume: bool = False,
) -> OfflineDatasetWriter:
    """Collect ``frames_per_task`` frames (whole episodes) of ant-maze demonstrations per
    maze into ``path``, one task per maze, and close the dataset.

    ``policy`` is ``{kind: trot}`` (the scripted trot along a BFS path with a tilt reflex;
    ``detour`` and ``noise`` are the suboptimality dial), ``{kind: follower, run: RUN}`` (a
    trained go-to-target policy walking to the same path's waypoints, at the run's newest
    checkpoint or at ``checkpoint: <frames>``; the same dials) or ``{kind: random}``. Starts and
    goals are random cells (``env_kwargs.start_goal``), ``env_kwargs`` reach :class:`AntMaze`
    (``style``, ``max_steps``, ...); ``style`` may be a list (DMC-VB's training styles
    ``[2, 3, 4, 5]``): each episode is then played in one of them. Frames are the 3 cameras, uint8 ``[9, 64, 64]``; the
    reward is 1 on the frame that reaches the goal; ``"state"`` holds the simulator state of each frame (float32
    ``[34]``: the ant's joints and velocities, torso and goal vectors, the geodesic distance to the goal;
    :data:`~vep_torchrl.envs.ant_maze.DATASET_STATE_LAYOUT`). ``workers > 1`` plays in that many
    processes (rendering is CPU-bound and scales with them).

    Args:
        path: the new dataset folder.
        tasks: the mazes, one task each (e.g. ``["empty7x7"]``).
        frames_per_task: the frames of each task (whole episodes: a task may hold more).
        policy: the demonstrator's spec (default ``{"kind": "trot"}``).
        env_kwargs: keyword arguments of :class:`AntMaze`.
        workers: collection processes.
        chunk_frames: the frames of each seeded segment, one committed chunk each.
        seed: the collection's seed.
        resume: continue an interrupted collection at ``path``.

    Returns:
        the closed :class:`OfflineDatasetWriter`.

    Examples:
        >>> import os
        >>> import tempfile
        >>> from vep_torchrl import OfflineDataset
        >>> from vep_torchrl.collect import collect_ant_maze
        >>> path = os.path.join(tempfile.mkdtemp(), "ant")
        >>> writer = collect_ant_maze(path, ["empty7x7"], 3, policy={"kind": "random"},
        ...                           env_kwargs={"max_steps": 3, "texture": 0})
        >>> ds = OfflineDataset.load(path)
        >>> len(ds), ds.num_episodes, ds.task_names, ds.frame_shape  # the 3 cameras' RGB
        (3, 1, ['empty7x7'], (9, 64, 64))
        >>> ds.data["state"].shape, ds.validate()
        (torch.Size([3, 34]), [])
    """
    from ..envs.ant_maze import maze_name

    if frames_per_task < 1 or workers < 1:
        raise ValueError(f"frames_per_task and workers must be >= 1, got {frames_per_task}, {workers}.")
    policy = policy or {"kind": "trot"}
    env_kwargs = dict(env_kwargs or {})
    names = [maze_name(m) for m in tasks]
    kind, spec = _ant_policy(policy)  # a bad spec fails before anything is written
    if kind == "follower":
        GoToPolicy(spec["run"], spec.get("checkpoint"))
    return collect_tasks(path, names, frames_per_task, _maze_episodes, env="AntMaze", benchmark="ant", policy=policy,
                          env_kwargs=env_kwargs, workers=workers, chunk_frames=chunk_frames, seed=seed, resume=resume)
