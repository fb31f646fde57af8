"""The simulator: one ant-maze episode on the fast path (:class:`AntMaze`), raw MuJoCo with
none of composer's per-substep Python hooks.

The fast path. The MJCF is built once from the dm_control entities (:class:`AntMazeTask`,
with the arena's ``regenerate()`` called before compiling: a maze compiled before it has no
walls), compiled with plain ``mujoco.MjModel.from_xml_string``, and stepped with
``mujoco.mj_step(model, data, 25)`` per control step, with none of composer's per-substep Python
hooks and observables. From the same state and actions this is bit-identical to
``composer.Environment`` on the same task (``tests/test_ant_maze.py`` checks qpos/qvel with
``np.array_equal`` over hundreds of agent steps): composer's legacy step (``mj_step2`` then
``mj_step1``, after the ``mj_forward`` with actuation off that ends its reset) computes the same
stages in the same order as ``mj_step``. Start, goal and yaw change per episode without
recompiling (the ant's free joint in ``qpos``, the target, a mocap body, in ``mocap_pos``), so
the envs of a batch share one compiled model and one renderer; sensors are disabled in the fast
path (nothing here reads them and they do not act on the dynamics). ``mj_step`` leaves body
and camera poses at the state before its last integration, so each agent step ends with
``mj_kinematics`` + ``mj_camlight`` (what composer's closing ``mj_step1`` gives; the dynamics
are untouched). The three cameras are then drawn once per agent step by a :class:`CameraRig`
(with ``msaa=True`` its pixels equal dm_control's ``physics.render``, also tested); multisampling
is off unless ``msaa=True`` (4 samples, dm_control's default, about 2.4x slower on CPU).

Differences from DMC-VB: "reached" is the planar torso-goal distance below ``goal_radius``
(DMC-VB: any contact with the target sphere, a test on every physics substep in Python that
costs composer more than the physics); the texture is fixed per env instead of redrawn per
episode; in ``"fixed"`` mode the in-cell offsets and the yaw are fixed per seed too.
"""

from __future__ import annotations

import mujoco
import numpy as np
from labmaze import assets as labmaze_assets

from .camera import CAMERAS, IMAGE_SIZE, CameraRig
from .maze import XY_SCALE, GeodesicMap, Placement, cell_to_world, free_cells, maze_name, maze_walls
from .scene import STYLES, TARGET_RADIUS, _check_style, _compile, _target_mocap, place, texture_indices

__all__ = ["DATASET_STATE_LAYOUT", "NUM_ACTIONS", "STATE_LAYOUT", "STATE_SIZE", "AntMaze"]

# the float32 state vector: (name, size) in order
STATE_LAYOUT = (
    ("qpos_z_quat_joints", 13),  # free-joint z, orientation quaternion, 8 joint angles
    ("qvel", 14),  # free-joint linear + angular velocity, 8 joint velocities
    ("torso_xy", 2),  # world frame
    ("goal_vector", 2),  # goal - torso, world frame
    ("goal_vector_ego", 2),  # the same in the ant's heading frame (x forward, y left)
)
STATE_SIZE = sum(n for _, n in STATE_LAYOUT)
#: what a dataset records as a frame's "state" (:meth:`AntMaze.dataset_state`): the state and the
#: geodesic distance to the goal, which the goal vectors cannot give in a maze (a wall between
#: ant and goal makes the way far longer than the straight line) and which sets the value (the
#: reward is 1 on reaching the goal)
DATASET_STATE_LAYOUT = (*STATE_LAYOUT, ("geodesic_distance", 1))
NUM_ACTIONS = 8


def _fold_seed(seed) -> int:
    # TorchRL and gymnasium hand out 64-bit or negative seeds; numpy wants a non-negative int
    return int(seed) % 2**63


class AntMaze:
    """One ant-maze episode on the fast path (compiled once, stepped with ``mj_step``).

    Args:
        maze: one of :data:`MAZES`.
        style: visual style 1..5 (labmaze ``style_0k``; DMC-VB trains on 2-5, tests on 1).
        texture: wall/floor texture inside the style (see :func:`texture_indices`); None draws
            it from ``seed``.
        seed: fixes the texture (when None) and, with ``start_goal="fixed"``, the start cell,
            goal cell, their in-cell offsets and the yaw, for every episode.
        start_goal: ``"fixed"`` (per seed, as the paper's RL runs) or ``"random"`` (drawn at each
            :meth:`reset` from the generator it is given).
        msaa: 4x multisampling for the cameras (dm_control's default); off is ~2x faster on CPU.
        render: False skips the renderer (:meth:`pixels` then raises).
        physics_dt, control_dt, action_repeat: 1 ms physics, 25 ms control, 2 repeats (DMC-VB).
        max_steps: agent steps before truncation (1200 = DMC-VB's 60 s).
        goal_radius: planar torso-to-goal distance that counts as reaching it.
        start_jitter, goal_jitter: uniform offsets (metres, per axis) from the cell centres
            (DMC-VB's 0.25 and 0.5).
        grid_resolution, wall_margin: of the :class:`GeodesicMap`.
        share: another AntMaze of the same maze, style, texture, timing and rendering whose
            compiled model and renderer this one uses (a batch stepped in one thread: each GL
            context holds ~150 MB of textures, each model copy ~40 MB).

    :meth:`reset` starts an episode, :meth:`step` returns ``(reward, terminated, truncated)``
    (the reward: the decrease of the geodesic distance to the goal, :class:`GeodesicMap`),
    :meth:`state` and :meth:`pixels` are the observations, :meth:`close` frees the renderer.

    Examples:
        >>> import numpy as np
        >>> from vep_torchrl.envs.ant_maze import STATE_SIZE, AntMaze
        >>> ant = AntMaze("easy7x7b", seed=1, render=False, max_steps=3)
        >>> ant
        AntMaze(maze='easy7x7b', style=2, texture=(3, 1), seed=1, start_goal='fixed')
        >>> ant.reset()
        >>> ant.placement == ant.fixed_placement, ant.state().shape == (STATE_SIZE,), ant.state().dtype
        (True, True, dtype('float32'))
        >>> start = ant.distance()
        >>> rng = np.random.default_rng(0)
        >>> steps = [ant.step(rng.uniform(-1, 1, 8)) for _ in range(3)]
        >>> [(round(r, 3), terminated, truncated) for r, terminated, truncated in steps]
        [(-0.005, False, False), (-0.009, False, False), (-0.01, False, True)]
        >>> # the rewards add up to the episode's decrease of the distance
        >>> bool(np.isclose(sum(r for r, _, _ in steps), start - ant.distance()))
        True
        >>> ant.close()
    """

    def __init__(self, maze: str = "empty7x7", *, style: int = 2, texture: int | tuple[int, int] | None = None,
                 seed: int = 0, start_goal: str = "fixed", msaa: bool = False, render: bool = True,
                 physics_dt: float = 0.001, control_dt: float = 0.025, action_repeat: int = 2, max_steps: int = 1200,
                 goal_radius: float = TARGET_RADIUS, start_jitter: float = 0.25, goal_jitter: float = 0.5,
                 grid_resolution: float = 0.25, wall_margin: float = 0.25, share: AntMaze | None = None):
        self.maze = maze_name(maze)
        self.style = _check_style(style)
        if start_goal not in ("fixed", "random"):
            raise ValueError(f"start_goal must be 'fixed' (per seed) or 'random' (per episode); got {start_goal!r}.")
        n_sub = control_dt / physics_dt
        if physics_dt <= 0 or n_sub < 1 or abs(n_sub - round(n_sub)) > 1e-6:
            raise ValueError(f"control_dt ({control_dt}) must be a whole multiple of physics_dt ({physics_dt}).")
        if int(action_repeat) < 1 or int(max_steps) < 1:
            raise ValueError(f"action_repeat and max_steps must be >= 1; got {action_repeat}, {max_steps}.")
        if not 0 <= start_jitter < XY_SCALE / 2 - wall_margin or not 0 <= goal_jitter < XY_SCALE / 2 - wall_margin:
            raise ValueError(f"start_jitter and goal_jitter must keep points off the walls: in [0, "
                             f"{XY_SCALE / 2 - wall_margin}); got {start_jitter}, {goal_jitter}.")
        self.seed = _fold_seed(seed)
        if texture is None:
            n = len(labmaze_assets.WALL_TEXTURES[STYLES[self.style]]) * len(labmaze_assets.FLOOR_TEXTURES[STYLES[self.style]])
            texture = int(np.random.default_rng([self.seed, 0]).integers(n))
        self.texture = texture_indices(self.style, texture)
        self.start_goal = start_goal
        self.n_sub_steps, self.action_repeat, self.max_steps = round(n_sub), int(action_repeat), int(max_steps)
        self.goal_radius, self.start_jitter, self.goal_jitter = float(goal_radius), float(start_jitter), float(goal_jitter)
        self._map_args = dict(resolution=grid_resolution, wall_margin=wall_margin)
        self.walls = maze_walls(self.maze)
        self.cells = free_cells(self.maze)

        self._build_key = (self.maze, self.style, self.texture, float(physics_dt), bool(render), bool(msaa))
        if share is not None:
            if share._build_key != self._build_key:
                raise ValueError(f"share= needs an AntMaze built alike (maze, style, texture, physics_dt, render, "
                                 f"msaa): {share._build_key} != {self._build_key}.")
            self.model, self.renderer, self._owns_renderer = share.model, share.renderer, False
        else:
            self.model = _compile(self.maze, self.style, self.texture, float(physics_dt))
            self.model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)  # unread; no effect on dynamics
            self.renderer, self._owns_renderer = None, True
            if render:
                self.model.vis.quality.offsamples = 4 if msaa else 0  # read when the GL buffers are made
                self.renderer = CameraRig(self.model, [self.model.camera(name).id for name in CAMERAS], IMAGE_SIZE)
        self.data = mujoco.MjData(self.model)
        self._torso = self.model.body("walker/torso").id
        self._target_mocap = _target_mocap(self.model)
        if self.model.jnt_type[0] != mujoco.mjtJoint.mjJNT_FREE or self.model.nq != 7 + NUM_ACTIONS:
            raise RuntimeError("the compiled ant maze should start with the ant's free joint, then its 8 hinges.")
        self.action_low = self.model.actuator_ctrlrange[:, 0].copy()
        self.action_high = self.model.actuator_ctrlrange[:, 1].copy()
        self.fixed_placement = self.draw_placement(np.random.default_rng([self.seed, 1]))
        self._maps: dict[tuple[float, float], GeodesicMap] = {}
        self.placement: Placement | None = None
        self.steps = 0
        self.goal_reached = False
        self._distance = np.nan
        self._pixels_at = -1

    # ------------------------------------------------------------------ episodes

    def draw_placement(self, rng: np.random.Generator) -> Placement:
        """A goal cell, a different start cell, in-cell offsets and a yaw, from ``rng``."""
        goal_i, start_i = rng.choice(len(self.cells), size=2, replace=False)
        centres = cell_to_world([self.cells[start_i], self.cells[goal_i]], self.walls.shape)
        start = centres[0] + rng.uniform(-self.start_jitter, self.start_jitter, 2)
        goal = centres[1] + rng.uniform(-self.goal_jitter, self.goal_jitter, 2)
        yaw = rng.uniform(-np.pi, np.pi)
        return Placement((float(start[0]), float(start[1])), float(yaw), (float(goal[0]), float(goal[1])))

    def geodesic(self, goal) -> GeodesicMap:
        key = (float(goal[0]), float(goal[1]))
        if key not in self._maps:
            if len(self._maps) >= 64:
                self._maps.clear()
            self._maps[key] = GeodesicMap(self.walls, key, xy_scale=XY_SCALE, **self._map_args)
        return self._maps[key]

    def reset(self, rng: np.random.Generator | None = None, placement: Placement | None = None) -> None:
        """Start an episode: at ``placement`` if given, else the seed's fixed one, else (random
        mode) one drawn from ``rng``."""
        if placement is None:
            if self.start_goal == "fixed":
                placement = self.fixed_placement
            elif rng is None:
                raise ValueError("start_goal='random' draws each episode's start and goal from the generator: "
                                 "pass reset(rng=np.random.default_rng(...)).")
            else:
                placement = self.draw_placement(rng)
        self.placement = placement
        self.map = self.geodesic(placement.goal)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        place(m, d, placement, self._target_mocap)
        # composer's reset ends with mj_forward with actuation disabled; do the same, for the same bits
        m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
        mujoco.mj_forward(m, d)
        m.opt.disableflags &= ~int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
        self.steps = 0
        self._distance = self.map(self.position())
        self.goal_reached = self._reached()
        self._pixels_at = -1

    def step(self, action) -> tuple[float, bool, bool]:
        """One agent step (``action_repeat`` control steps). Returns (reward, terminated, truncated):
        the decrease of the geodesic distance, goal reached, step limit hit (and not reached)."""
        if self.placement is None:
            raise RuntimeError("call reset() before step().")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (NUM_ACTIONS,):
            raise ValueError(f"the ant takes {NUM_ACTIONS} actions (one per actuator, in [-1, 1]); got shape {a.shape}.")
        if not np.isfinite(a).all():
            raise ValueError(f"actions must be finite; got {a}.")
        self.data.ctrl[:] = a  # MuJoCo clamps to ctrlrange, as composer leaves it to
        for _ in range(self.action_repeat):
            mujoco.mj_step(self.model, self.data, self.n_sub_steps)
        # mj_step leaves positions (xpos, cameras) at the state before its last integration;
        # composer's legacy step ends with mj_step1. Bring them up to date for the distance and the
        # cameras: the next mj_step recomputes them anyway, so the dynamics are untouched.
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        self.steps += 1
        before, self._distance = self._distance, self.map(self.position())
        self.goal_reached = self._reached()
        truncated = self.steps >= self.max_steps and not self.goal_reached
        return before - self._distance, self.goal_reached, truncated

    def _reached(self) -> bool:
        return bool(np.hypot(*(self.position() - self.placement.goal)) < self.goal_radius)

    # ------------------------------------------------------------------ observations

    def position(self) -> np.ndarray:
        """The torso's world xy (float64 copy)."""
        return self.data.xpos[self._torso, :2].copy()

    def heading(self) -> float:
        """The torso's yaw: the angle of its x axis in the world xy plane."""
        xmat = self.data.xmat[self._torso]
        return float(np.arctan2(xmat[3], xmat[0]))

    def distance(self) -> float:
        """Geodesic distance (metres) from the torso to the goal."""
        return float(self._distance)

    def state(self) -> np.ndarray:
        """float32 ``[STATE_SIZE]``, laid out as :data:`STATE_LAYOUT`."""
        pos = self.position()
        vec = np.asarray(self.placement.goal) - pos
        c, s = np.cos(self.heading()), np.sin(self.heading())
        ego = np.array([c * vec[0] + s * vec[1], -s * vec[0] + c * vec[1]])
        return np.concatenate([self.data.qpos[2:], self.data.qvel, pos, vec, ego]).astype(np.float32)

    def dataset_state(self) -> np.ndarray:
        """float32 ``[STATE_SIZE + 1]``, laid out as :data:`DATASET_STATE_LAYOUT`."""
        return np.append(self.state(), np.float32(self._distance))

    def pixels(self) -> np.ndarray:
        """uint8 ``[9, 64, 64]``: the top-down, egocentric and follow cameras' RGB, CHW."""
        if self.renderer is None:
            raise RuntimeError("this AntMaze was built with render=False; build it with render=True for pixels.")
        if self._pixels_at != self.steps:
            self._pixels = self.renderer.render(self.data)
            self._pixels_at = self.steps
        return self._pixels.copy()

    def close(self) -> None:
        if self.renderer is not None and self._owns_renderer:
            self.renderer.close()
        self.renderer = None

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(maze={self.maze!r}, style={self.style}, texture={self.texture}, seed={self.seed}, "
                f"start_goal={self.start_goal!r})")

