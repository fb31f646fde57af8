"""The ant's second behaviour family: a state-based PPO "go to target" policy, and the maze
demonstrator that follows the shortest path's waypoints with it (docs/ant_maze.md).

The task (:class:`AntGoToEnv`). The ant stands in a maze (empty7x7 by default: an open
12.5 m floor) and is given targets one after another: each a point 1-3 m away in a random
direction that keeps ``clearance`` from the walls. The reward is the per-step decrease of the
straight-line distance to the target, plus ``reach_bonus`` when the torso comes within
``reach_radius`` of it, upon which the next target is drawn. An episode ends when the ant
turns over (its up axis below the horizon) or after ``max_steps``. Physics runs at
``physics_dt`` 5 ms (the maze's control timing, 25 ms x 2 repeats, is kept), five times
fewer physics steps than the 1 ms maze, which is what makes a CPU-sized PPO run affordable.

The observation (:func:`goto_observation`, float32 ``[GOTO_OBS_SIZE]``) is invariant to where
the ant is and which way it faces: the torso height, its up axis and linear velocity in the
heading frame (x forward, y left), its angular velocity (body frame), the joint angles and
velocities, and the target in the heading frame, clipped to :data:`TARGET_HORIZON` metres so
that a far waypoint reads as a near one in the same direction. Velocities are scaled to
order 1.

The follower (:class:`FollowerDemonstrator`). :class:`~vep_torchrl.envs.ant_demonstrator.PathSteering`
picks the waypoint (the farthest clear point along the BFS path, or the goal) and the policy
(:class:`vep_torchrl.collect.ant.GoToPolicy`, a ``vep train env=antgoto:<maze> encoder=none`` run, at any of its
checkpoints: early ones are the "medium" policies) walks to it. The detour and noise dials
are the trot's.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded

from .ant_demonstrator import PathSteering
from .ant_maze import AntBatchEnv, AntMaze, cell_to_world, wall_clearance

__all__ = ["GOTO_OBS_SIZE", "TARGET_HORIZON", "AntGoToEnv", "FollowerDemonstrator", "goto_observation"]

#: metres beyond which the target is seen at this distance, in its direction
TARGET_HORIZON = 3.0
GOTO_OBS_SIZE = 28
# scales that bring the velocities to order 1 (typical trot/PPO magnitudes measured here)
_ANGULAR_SCALE, _JOINT_VEL_SCALE = 0.25, 0.1


def goto_observation(ant: AntMaze, target) -> np.ndarray:
    """float32 ``[GOTO_OBS_SIZE]``: the ant's state and ``target`` (world xy) in its heading frame.

    Layout: torso height (1), up axis in the heading frame (3), torso linear velocity in the
    heading frame (3), angular velocity in the body frame (3), joint angles (8), joint
    velocities (8), target vector in the heading frame clipped to :data:`TARGET_HORIZON` (2)."""
    d = ant.data
    xmat = d.xmat[ant._torso]
    yaw = float(np.arctan2(xmat[3], xmat[0]))
    c, s = np.cos(yaw), np.sin(yaw)

    def heading_frame(x: float, y: float) -> tuple[float, float]:
        return c * x + s * y, -s * x + c * y

    up = (*heading_frame(xmat[2], xmat[5]), xmat[8])  # the torso's z axis: column 2 of its rotation
    vel = (*heading_frame(d.qvel[0], d.qvel[1]), d.qvel[2])  # the free joint's linear velocity is in world axes
    vec = np.asarray(target, dtype=np.float64) - d.xpos[ant._torso, :2]
    dist = float(np.hypot(*vec))
    if dist > TARGET_HORIZON:
        vec = vec * (TARGET_HORIZON / dist)
    out = np.concatenate([
        [d.qpos[2]], up, vel, _ANGULAR_SCALE * d.qvel[3:6], d.qpos[7:15], _JOINT_VEL_SCALE * d.qvel[6:14], heading_frame(*vec),
    ])
    return out.astype(np.float32)


def _upright(ant: AntMaze) -> float:
    """The z component of the torso's up axis: 1 upright, < 0 turned over."""
    return float(ant.data.xmat[ant._torso][8])


class AntGoToEnv(AntBatchEnv):
    """``num_envs`` go-to-target episodes (see the module doc) in this process, batched.

    Observations: ``"observation"`` (float32 ``[N, GOTO_OBS_SIZE]``, :func:`goto_observation`),
    ``"targets_reached"`` (float32 ``[N, 1]``, this episode's count) and ``"episode_return"``.
    Actions: float ``[N, 8]`` in [-1, 1]. ``target_distance``: the ``(low, high)`` metres of a
    new target from the torso; ``kwargs`` reach :class:`AntMaze` (``style`` and the like; it is
    built without rendering, with random starts).

    Args:
        maze: the maze the ant stands in (one of ``MAZES``).
        num_envs: the ants in the batch (``batch_size=[num_envs]``).
        physics_dt: the physics timestep, seconds (5 ms).
        max_steps: agent steps before truncation.
        target_distance: ``(low, high)`` metres of a new target from the torso.
        reach_radius: torso-to-target distance that counts as reaching it, metres.
        reach_bonus: the reward added on reaching a target.
        clearance: the least distance of a target from the walls, metres.
        seed: :class:`AntMaze`'s seed (its texture).
        device: the device of the output TensorDicts.
        kwargs: :class:`AntMaze`'s.

    Examples:
        >>> import torch
        >>> from vep_torchrl.envs import AntGoToEnv
        >>> env = AntGoToEnv("empty7x7", num_envs=1, max_steps=3)
        >>> _ = env.set_seed(0)
        >>> _ = torch.manual_seed(0)  # rollout without a policy draws random actions
        >>> td = env.rollout(3)
        >>> td["next", "observation"].shape, env.action_spec.shape
        (torch.Size([1, 3, 28]), torch.Size([1, 8]))
        >>> td["next", "truncated"].squeeze(-1).tolist(), td["next", "targets_reached"][0, -1].item()
        ([[False, False, True]], 0.0)
        >>> env.close()
    """

    def __init__(self, maze: str = "empty7x7", num_envs: int = 1, *, physics_dt: float = 0.005, max_steps: int = 500,
                 target_distance: tuple[float, float] = (1.0, 3.0), reach_radius: float = 0.5, reach_bonus: float = 1.0,
                 clearance: float = 0.6, seed: int = 0, device=None, **kwargs):
        if int(max_steps) < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}.")
        low, high = (float(v) for v in target_distance)
        if not 0 < low <= high:
            raise ValueError(f"target_distance is (low, high) metres with 0 < low <= high; got {target_distance}.")
        if not reach_radius > 0 or clearance < 0:
            raise ValueError(f"reach_radius must be > 0 and clearance >= 0; got {reach_radius}, {clearance}.")
        # the maze's own goal, reward and step limit are not this task's
        super().__init__(maze, num_envs, device=device, render=False, start_goal="random", physics_dt=physics_dt,
                         max_steps=2**62, seed=seed, **kwargs)
        self.max_steps = int(max_steps)
        self.target_distance, self.reach_radius, self.reach_bonus, self.clearance = (low, high), float(reach_radius), float(reach_bonus), float(clearance)
        first = self.ants[0]
        centres = cell_to_world(first.cells, first.walls.shape)
        self._fallback = centres[wall_clearance(centres, first.walls) >= self.clearance]
        if len(self._fallback) == 0:
            raise ValueError(f"no cell centre of {first.maze} keeps clearance {clearance} from the walls.")
        self._targets = np.zeros((self.num_envs, 2))
        self._dist = np.zeros(self.num_envs)
        self._reached = np.zeros(self.num_envs, dtype=np.float32)
        n, dev = self.num_envs, self.device
        column = Unbounded(shape=(n, 1), dtype=torch.float32, device=dev)
        self.observation_spec = Composite(
            observation=Unbounded(shape=(n, GOTO_OBS_SIZE), dtype=torch.float32, device=dev),
            targets_reached=column.clone(), episode_return=column.clone(), shape=(n,), device=dev,
        )

    def draw_target(self, i: int) -> np.ndarray:
        """A new target for env ``i``: ``target_distance`` metres away in a random direction,
        ``clearance`` from the walls (after 64 misses, a random cell centre that is)."""
        rng, pos = self._rngs[i], self.ants[i].position()
        low, high = self.target_distance
        for _ in range(64):
            r, a = rng.uniform(low, high), rng.uniform(-np.pi, np.pi)
            point = pos + r * np.array([np.cos(a), np.sin(a)])
            if wall_clearance(point, self.ants[i].walls)[0] >= self.clearance:
                return point
        return self._fallback[rng.integers(len(self._fallback))].copy()

    def _set_target(self, i: int) -> None:
        self._targets[i] = self.draw_target(i)
        self._dist[i] = float(np.hypot(*(self._targets[i] - self.ants[i].position())))

    def _observe(self) -> dict[str, torch.Tensor]:
        n = self.num_envs
        return {
            "observation": torch.from_numpy(np.stack([goto_observation(a, t) for a, t in zip(self.ants, self._targets, strict=True)])),
            "targets_reached": torch.from_numpy(self._reached.copy()).reshape(n, 1),
            "episode_return": torch.from_numpy(self._returns.copy()).reshape(n, 1),
        }

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        for i in self._to_reset(tensordict):
            self.ants[i].reset(self._rngs[i])
            self._set_target(i)
            self._reached[i] = self._returns[i] = 0.0
        return self._out(self._observe())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        n = self.num_envs
        reward, term, trunc = np.zeros(n, dtype=np.float32), np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
        for i, (ant, action) in enumerate(zip(self.ants, self._actions(tensordict), strict=True)):
            ant.step(action)
            dist = float(np.hypot(*(self._targets[i] - ant.position())))
            reward[i] = self._dist[i] - dist
            self._dist[i] = dist
            if dist < self.reach_radius:
                reward[i] += self.reach_bonus
                self._reached[i] += 1
                self._set_target(i)
            term[i] = _upright(ant) < 0.0
            trunc[i] = ant.steps >= self.max_steps and not term[i]
        self._returns += reward
        return self._out(self._observe(), reward, term, trunc)


class FollowerDemonstrator(PathSteering):
    """A go-to-target policy (``observation -> action``, e.g. the trained
    :class:`vep_torchrl.collect.ant.GoToPolicy`) walking to :class:`PathSteering`'s
    waypoints (see the module doc)."""

    def __init__(self, env: AntMaze, policy: Callable[[np.ndarray], np.ndarray], rng: np.random.Generator, *, detour: float = 0.0, noise: float = 0.0,
                 clearance: float = 0.7):
        super().__init__(env, rng, detour=detour, noise=noise, clearance=clearance)
        self.policy = policy

    def _drive(self, direction: float, target: np.ndarray) -> np.ndarray:
        return np.asarray(self.policy(goto_observation(self.env, target)), dtype=np.float64)
