"""A scripted demonstrator for the ant maze (:class:`~vep_torchrl.envs.ant_maze.AntMaze`) that
really reaches goals: an open-loop omnidirectional trot steered along a grid shortest path.

The gait. A central pattern generator (:func:`trot_action`) of five parameters
(:class:`TrotParams`: ``frequency``, ``hip``, ``ankle``, ``ankle_offset``, ``lag``) drives the
eight torque motors from the clock alone. The diagonal pairs (front-left + back-right,
front-right + back-left) run half a period apart. Each ankle's torque is
``ankle_offset + ankle * sin(phase)``: positive torque folds the leg up (the swing), negative
pushes the foot down (the stance). Each hip's torque is ``hip * p * cos(phase + lag)``, where
``p`` is the projection of the desired travel direction (in the body frame) on the leg's
tangential direction (the way a positive hip angle moves its foot), scaled so the largest
``|p|`` of the four legs is 1: legs across the travel direction sweep, legs along it mostly
lift and push. Amplitudes above 1 are clipped to the motors' ``[-1, 1]``, so the tuned gait is
close to a square wave. The body never turns on purpose: the trot walks in any body direction
(forwards, sideways, diagonally), so its heading is uncorrelated with its travel direction.
The clock is the env's agent-step counter (``steps * 0.05`` s), so a policy is a deterministic
function of the env's state (and, with the dials on, of its generator).

Steering (:class:`TrotDemonstrator`). A breadth-first search over the maze's free cells (4-
neighbour moves) from the goal cell gives every cell its path length to the goal; the path from
the ant's cell descends it. The ant aims at the farthest point along that path (cell centres,
then the goal point itself) that it can walk to in a straight line keeping ``clearance`` metres
from every wall, else at the next cell's centre; the world direction is turned into the body
frame with :meth:`AntMaze.heading`.

Tilt reflex. When the torso's up axis tilts more than ``tilt`` radians from vertical (read from
the orientation quaternion in :meth:`AntMaze.state`), every motor relaxes (zero torque) for
``relax_steps`` agent steps, which lets a tipping ant fall back onto its feet.

Suboptimality dials: ``detour``, the per-step chance of starting a 30-step walk in a uniformly
random (world) direction, and ``noise``, the std of Gaussian noise added to every action (then
clipped to ``[-1, 1]``). All randomness comes from the ``np.random.Generator`` handed in.

The defaults of :class:`TrotParams` come from ``examples/studies/tune_ant_trot.py`` (seeded random and
coordinate search, first on straight-line speed in eight directions, then on episode length in
the mazes, then the reflex threshold on more maze episodes). Open loop from rest, the tuned
trot covers 2.0-2.2 m in 2 s in the eight body directions k * 45 deg (cross-track < 0.1 m) and
1.6-2.0 m in the directions between them, where it drifts up to ~30 deg off course; the ant
also yaws freely (about 1 rad/s on average in the mazes). The steering re-aims (and re-reads
the heading) every step, which absorbs both.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from .ant_maze import XY_SCALE, AntMaze, Placement, cell_to_world, wall_clearance, world_to_cell

__all__ = ["DETOUR_STEPS", "LEG_ANGLES", "PathSteering", "TrotDemonstrator", "TrotParams", "trot_action", "walk"]

#: body-frame directions of the four legs, in actuator order: front-left, front-right,
#: back-right, back-left (each leg drives a hip then an ankle actuator)
LEG_ANGLES = np.deg2rad([45.0, -45.0, -135.0, 135.0])
#: the trot's diagonal pairs: front-left with back-right, front-right with back-left
_PAIR_PHASE = np.array([0.0, np.pi, 0.0, np.pi])
#: agent steps of one random detour
DETOUR_STEPS = 30


@dataclass(frozen=True)
class TrotParams:
    """The trot's pattern (the first five, tuned) and the steering and reflex constants.

    ``frequency``: gait cycles per second; ``hip``: hip torque amplitude; ``ankle``: ankle torque
    amplitude; ``ankle_offset``: constant ankle torque (negative stands taller); ``lag``: phase
    (radians) of the hip sweep relative to the ankle lift. ``tilt``: the reflex's threshold
    (radians from upright); ``relax_steps``: how long it relaxes; ``clearance``: metres a
    straight-line shortcut keeps from the walls.
    """

    frequency: float = 1.994
    hip: float = 1.893
    ankle: float = 1.385
    ankle_offset: float = 0.572
    lag: float = -0.836
    tilt: float = 0.45
    relax_steps: int = 4
    clearance: float = 0.7

    def __post_init__(self):
        if not self.frequency > 0:
            raise ValueError(f"frequency must be > 0 Hz; got {self.frequency}.")
        if self.hip < 0 or self.ankle < 0:
            raise ValueError(f"hip and ankle amplitudes must be >= 0; got {self.hip}, {self.ankle}.")
        if not 0 < self.tilt <= np.pi:
            raise ValueError(f"tilt must be in (0, pi] radians; got {self.tilt}.")
        if self.relax_steps < 0 or self.clearance < 0:
            raise ValueError(f"relax_steps and clearance must be >= 0; got {self.relax_steps}, {self.clearance}.")


def trot_action(params: TrotParams, direction: float, t: float) -> np.ndarray:
    """float32 ``[8]`` torques in ``[-1, 1]`` of the trot at time ``t`` (seconds) walking towards
    ``direction`` (radians, body frame: 0 is the torso's x axis, pi/2 its left)."""
    phase = 2 * np.pi * params.frequency * t + _PAIR_PHASE
    proj = np.sin(direction - LEG_ANGLES)  # travel direction . leg tangent (cos(theta + 90 deg), sin(...))
    proj = proj / np.abs(proj).max()
    action = np.empty(8)
    action[0::2] = params.hip * proj * np.cos(phase + params.lag)
    action[1::2] = params.ankle_offset + params.ankle * np.sin(phase)
    return np.clip(action, -1.0, 1.0).astype(np.float32)


def _tilt(state: np.ndarray) -> float:
    """Angle (radians) between the torso's up axis and the world's, from the state's quaternion."""
    w, x, y, z = (float(v) for v in state[1:5])
    up_z = 1.0 - 2.0 * (x * x + y * y) / max(w * w + x * x + y * y + z * z, 1e-12)
    return float(np.arccos(np.clip(up_z, -1.0, 1.0)))


class PathSteering:
    """Steering along the maze's shortest cell path to the goal, with the suboptimality dials;
    subclasses turn "walk towards ``target``" into torques (:meth:`_drive`).

    ``detour``: per-step probability of starting a :data:`DETOUR_STEPS`-step walk in a uniformly
    random world direction; ``noise``: std of the Gaussian action noise; ``clearance``: metres a
    straight-line shortcut keeps from the walls. Both dials are 0 by default; randomness is drawn
    from ``rng`` only. Call :meth:`begin` after each ``env.reset()``, then :meth:`act` before
    each ``env.step()``.
    """

    def __init__(self, env: AntMaze, rng: np.random.Generator, *, detour: float = 0.0, noise: float = 0.0,
                 clearance: float = 0.7):
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a np.random.Generator; got {type(rng).__name__}.")
        if not (np.isfinite(detour) and 0.0 <= detour <= 1.0):
            raise ValueError(f"detour is a per-step probability in [0, 1]; got {detour}.")
        if not (np.isfinite(noise) and noise >= 0.0):
            raise ValueError(f"noise is an action-noise std, >= 0; got {noise}.")
        self.env, self.rng = env, rng
        self.detour, self.noise, self.clearance = float(detour), float(noise), float(clearance)
        self.walls = np.asarray(env.walls, dtype=bool)
        self.agent_dt = env.n_sub_steps * env.action_repeat * float(env.model.opt.timestep)
        self._cell_dist: np.ndarray | None = None

    # ------------------------------------------------------------------ episodes

    def begin(self) -> None:
        """Start an episode (after ``env.reset()``): the goal's cell distances, no detour."""
        if self.env.placement is None:
            raise RuntimeError("call env.reset() before begin().")
        self.goal = np.asarray(self.env.placement.goal, dtype=np.float64)
        self.goal_cell = tuple(int(v) for v in self._cell(self.goal))
        self._cell_dist = self._bfs(self.goal_cell)
        self._detour_left, self._detour_dir = 0, 0.0

    def act(self) -> np.ndarray:
        """float32 ``[8]`` in ``[-1, 1]``: the action for the env's current state."""
        if self._cell_dist is None:
            raise RuntimeError("call begin() after env.reset(), before act().")
        if self.detour > 0.0 and self._detour_left == 0 and self.rng.random() < self.detour:
            self._detour_left, self._detour_dir = DETOUR_STEPS, float(self.rng.uniform(-np.pi, np.pi))
        pos = self.env.position()
        if self._detour_left > 0:
            self._detour_left -= 1
            world = self._detour_dir
            target = pos + XY_SCALE * np.array([np.cos(world), np.sin(world)])
        else:
            target = self._next_target(pos)
            world = float(np.arctan2(target[1] - pos[1], target[0] - pos[0]))
        action = self._drive(world, target)
        if self.noise > 0.0:
            action = action + self.rng.normal(0.0, self.noise, 8)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def _drive(self, direction: float, target: np.ndarray) -> np.ndarray:
        """float64 ``[8]``: torques that walk towards ``target`` (world xy), in world
        ``direction`` (radians) from the torso."""
        raise NotImplementedError

    # ------------------------------------------------------------------ steering

    def direction(self) -> float:
        """World direction (radians) the ant should walk now: at the farthest clear point of its path."""
        pos = self.env.position()
        target = self._next_target(pos)
        d = target - pos
        return float(np.arctan2(d[1], d[0]))

    def path(self, pos) -> list[tuple[int, int]]:
        """The cells from the one holding ``pos`` to the goal cell, along the BFS shortest path."""
        cell = self._free_cell(pos)
        cells = [cell]
        dist = self._cell_dist
        while cell != self.goal_cell:
            r, c = cell
            best = min(((r + dr, c + dc) for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1))
                        if 0 <= r + dr < dist.shape[0] and 0 <= c + dc < dist.shape[1]),
                       key=lambda rc: dist[rc])
            if not dist[best] < dist[cell]:
                break  # cut off from the goal: cannot happen in the DMC-VB mazes
            cell = best
            cells.append(cell)
        return cells

    def _next_target(self, pos: np.ndarray) -> np.ndarray:
        cells = self.path(pos)
        points = cell_to_world(cells, self.walls.shape)
        points[-1] = self.goal if cells[-1] == self.goal_cell else points[-1]
        for k in range(len(points) - 1, 0, -1):  # farthest first
            if self._clear(pos, points[k]):
                return points[k]
        return points[min(1, len(points) - 1)]

    def _clear(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether the segment ``a``-``b`` keeps ``clearance`` from every wall cell."""
        n = max(2, int(np.ceil(np.hypot(*(b - a)) / 0.1)) + 1)
        pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
        return bool(wall_clearance(pts, self.walls).min() >= self.clearance)

    def _cell(self, xy) -> np.ndarray:
        return world_to_cell(xy, self.walls.shape)[0]

    def _free_cell(self, xy) -> tuple[int, int]:
        r, c = (int(v) for v in self._cell(xy))
        h, w = self.walls.shape
        if 0 <= r < h and 0 <= c < w and not self.walls[r, c]:
            return r, c
        free = np.argwhere(~self.walls)  # outside the floor (numerically): the nearest free cell
        near = free[np.argmin(np.hypot(*(cell_to_world(free, self.walls.shape) - np.asarray(xy)).T))]
        return int(near[0]), int(near[1])

    def _bfs(self, goal: tuple[int, int]) -> np.ndarray:
        dist = np.full(self.walls.shape, np.inf)
        dist[goal] = 0.0
        queue = deque([goal])
        h, w = self.walls.shape
        while queue:
            r, c = queue.popleft()
            for dr, dc in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                rr, cc = r + dr, c + dc
                if 0 <= rr < h and 0 <= cc < w and not self.walls[rr, cc] and dist[rr, cc] == np.inf:
                    dist[rr, cc] = dist[r, c] + 1
                    queue.append((rr, cc))
        return dist



class TrotDemonstrator(PathSteering):
    """The trot (:func:`trot_action`) with the tilt reflex, steered by :class:`PathSteering`
    (see the module doc); ``params.clearance`` is the steering's clearance."""

    def __init__(self, env: AntMaze, rng: np.random.Generator, *, detour: float = 0.0, noise: float = 0.0,
                 params: TrotParams | None = None):
        self.params = TrotParams() if params is None else params
        super().__init__(env, rng, detour=detour, noise=noise, clearance=self.params.clearance)

    def begin(self) -> None:
        super().begin()
        self._relax_left = 0

    def _drive(self, direction: float, target: np.ndarray) -> np.ndarray:
        env, p = self.env, self.params
        if self._relax_left == 0 and _tilt(env.state()) > p.tilt:
            self._relax_left = p.relax_steps
        if self._relax_left > 0:
            self._relax_left -= 1
            return np.zeros(8)
        return trot_action(p, direction - env.heading(), env.steps * self.agent_dt).astype(np.float64)


def walk(env: AntMaze, direction: float, steps: int, *, params: TrotParams | None = None, yaw: float = 0.0,
         start=(0.0, 0.0), hold: bool = True) -> tuple[np.ndarray, float]:
    """Reset ``env`` with the ant at rest at ``start`` facing ``yaw`` and trot ``steps`` agent steps
    towards ``direction`` (radians, body frame at the start), no steering or reflex. With ``hold``
    the direction is held in the world (re-read against :meth:`AntMaze.heading` every step),
    otherwise it stays fixed in the body frame (pure open loop). Returns the torso's world xy
    displacement and the largest tilt (radians) seen."""
    p = TrotParams() if params is None else params
    start = np.asarray(start, dtype=np.float64)
    centres = cell_to_world(env.cells, env.walls.shape)  # the goal (unused): the farthest cell centre
    goal = centres[np.argmax(np.hypot(*(centres - start).T))]
    env.reset(placement=Placement((float(start[0]), float(start[1])), float(yaw), (float(goal[0]), float(goal[1]))))
    dt = env.n_sub_steps * env.action_repeat * float(env.model.opt.timestep)
    world, p0, tilt = float(yaw) + float(direction), env.position(), 0.0
    for _ in range(int(steps)):
        body = world - env.heading() if hold else float(direction)
        env.step(trot_action(p, body, env.steps * dt))
        tilt = max(tilt, _tilt(env.state()))
    return env.position() - p0, tilt
