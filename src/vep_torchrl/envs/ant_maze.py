"""The visual ant maze of the VEP paper (Sec. V, "Ant"): DMC-VB's seven 7x7 mazes, rebuilt
from stock dm_control and stepped with raw MuJoCo.

The paper's ant-maze tasks are those of DMC-VB (the DeepMind Control Vision Benchmark): the
dm_control ``Ant`` walker in a labmaze ``FixedMazeWithRandomGoals`` laid out in a
``MazeWithTargets`` arena (2.5 m cells, 2 m high walls), a target sphere of radius 0.5, a
``NullGoalMaze``-style task, physics at 1 ms, control every 25 ms, each action repeated twice
(one agent step = 50 physics steps = 0.05 s), 1200 agent steps (60 s) per episode. The agent
sees three 64x64 RGB cameras: a fixed top-down view of the whole maze, the ant's egocentric
camera and a camera fixed to the ant's frame at (-1, 0, 2) looking at it, concatenated on
channels (uint8 ``[9, 64, 64]``; stacking 3 steps to 27 channels is left to TorchRL's
``CatFrames``). Its reward is the per-step decrease of the shortest-path distance from the ant
to the goal (:class:`GeodesicMap`); reaching the goal (planar distance below the target radius)
ends the episode and is observed as ``"success"``.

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

Visual styles: ``style`` 1..5 is labmaze's ``style_01``..``style_05`` for both walls and floor
(DMC-VB's ``visual_style`` 0..4 is ``style_01``..``style_05``: it trains on 2-5 and tests on 1,
:data:`TRAIN_STYLES`, :data:`TEST_STYLES`), with DMC-VB's ``sky_02`` skybox. dm_control picks the
texture inside a style with the global numpy RNG; here it is an explicit ``texture`` index (or
drawn from ``np.random.default_rng`` of ``seed``), and the arena only ever sees that one texture.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import ClassVar

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede the mujoco import

import gymnasium as gym
import labmaze
import mujoco
import numpy as np
import torch
from dm_control import composer, mjcf
from dm_control.locomotion.arenas import labmaze_textures, mazes
from dm_control.locomotion.props import target_sphere
from dm_control.locomotion.tasks import random_goal_maze
from dm_control.locomotion.walkers import ant
from dm_control.mjcf import traversal_utils
from labmaze import assets as labmaze_assets
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .registration import register_family

__all__ = [
    "CAMERAS", "GYM_IDS", "MAZES", "STATE_LAYOUT", "STATE_SIZE", "STYLES", "TEST_STYLES", "TRAIN_STYLES", "AntBatchEnv",
    "AntMaze", "AntMazeEnv", "AntMazeGymEnv", "AntMazeTask", "CameraRig", "GeodesicMap", "Placement", "build_task", "cell_to_world",
    "free_cells", "grid_geodesic", "maze_walls", "place", "register_gym_envs", "texture_indices", "wall_clearance", "world_to_cell",
]

# DMC-VB's layouts ('*' wall, ' ' floor), rows top (+y) to bottom.
MAZES: dict[str, str] = {
    "empty7x7": "*******\n*     *\n*     *\n*     *\n*     *\n*     *\n*******",
    "easy7x7a": "*******\n** *  *\n*  *  *\n*  *  *\n*     *\n*    **\n*******",
    "easy7x7b": "*******\n*     *\n*  *  *\n* **  *\n*  ** *\n*     *\n*******",
    "easy7x7c": "*******\n*     *\n* *   *\n* *   *\n* *** *\n*     *\n*******",
    "medium7x7a": "*******\n*  *  *\n*    **\n*  *  *\n* * * *\n*     *\n*******",
    "medium7x7b": "*******\n*     *\n*** * *\n*     *\n*  ** *\n*     *\n*******",
    "medium7x7c": "*******\n*  *  *\n** *  *\n*     *\n* **  *\n*    **\n*******",
}
STYLES: dict[int, str] = {k: f"style_{k:02d}" for k in range(1, 6)}  # walls and floor alike
TRAIN_STYLES = (2, 3, 4, 5)
TEST_STYLES = (1,)
SKY_STYLE = "sky_02"
XY_SCALE = 2.5  # metres per maze cell (DMC-VB: an ant centred next to the target cannot touch it)
WALL_HEIGHT = 2.0
TARGET_RADIUS = 0.5
IMAGE_SIZE = 64
# compiled camera names, in observation order: top-down, egocentric, follow
CAMERAS = ("lowres_top_camera", "walker/egocentric", "walker/follow_camera")
_TOP_CAMERA_DISTANCE = 100.0
# the float32 state vector: (name, size) in order
STATE_LAYOUT = (
    ("qpos_z_quat_joints", 13),  # free-joint z, orientation quaternion, 8 joint angles
    ("qvel", 14),  # free-joint linear + angular velocity, 8 joint velocities
    ("torso_xy", 2),  # world frame
    ("goal_vector", 2),  # goal - torso, world frame
    ("goal_vector_ego", 2),  # the same in the ant's heading frame (x forward, y left)
)
STATE_SIZE = sum(n for _, n in STATE_LAYOUT)
NUM_ACTIONS = 8


def maze_name(maze: str) -> str:
    if maze not in MAZES:
        raise ValueError(f"unknown maze {maze!r}; the ant mazes are {', '.join(MAZES)} (DMC-VB's 7x7 layouts).")
    return maze


def maze_walls(maze: str) -> np.ndarray:
    """``bool [rows, cols]``: True where the layout has a wall (row 0 is the top, +y, edge)."""
    return np.array([[c == "*" for c in row] for row in MAZES[maze_name(maze)].split("\n")], dtype=bool)


def free_cells(maze: str) -> list[tuple[int, int]]:
    """The floor cells ``(row, col)`` of a layout, row-major."""
    return [(int(r), int(c)) for r, c in np.argwhere(~maze_walls(maze))]


def cell_to_world(cells, shape: tuple[int, int], xy_scale: float = XY_SCALE) -> np.ndarray:
    """Cell centres ``(row, col)`` -> world ``[n, 2]`` xy, the mapping of
    ``MazeWithTargets.grid_to_world_positions`` (maze centred on the origin, rows going -y)."""
    rc = np.asarray(cells, dtype=np.float64).reshape(-1, 2)
    height, width = shape
    return np.stack([(rc[:, 1] - (width - 1) / 2) * xy_scale, -(rc[:, 0] - (height - 1) / 2) * xy_scale], -1)


def world_to_cell(xy, shape: tuple[int, int], xy_scale: float = XY_SCALE) -> np.ndarray:
    """World xy ``[n, 2]`` -> the ``(row, col)`` int cells that contain them."""
    p = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    height, width = shape
    rc = np.stack([(height - 1) / 2 - p[:, 1] / xy_scale, (width - 1) / 2 + p[:, 0] / xy_scale], -1)
    return np.floor(rc + 0.5).astype(np.int64)


def wall_clearance(points, walls: np.ndarray, xy_scale: float = XY_SCALE) -> np.ndarray:
    """float64 ``[n]``: each world xy point's distance (metres) to the nearest wall cell of
    ``walls`` (0 inside a wall)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    centres = cell_to_world(np.argwhere(walls), walls.shape, xy_scale)
    gap = np.maximum(np.abs(pts[:, None, :] - centres[None]) - xy_scale / 2, 0.0)
    return np.hypot(gap[..., 0], gap[..., 1]).min(1)


def texture_indices(style: int, texture: int | tuple[int, int]) -> tuple[int, int]:
    """``(wall, floor)`` texture indices in labmaze's lists for ``style``. An int enumerates the
    pairs row-major (``wall * n_floor + floor``), so one integer names every combination."""
    n_wall = len(labmaze_assets.WALL_TEXTURES[STYLES[style]])
    n_floor = len(labmaze_assets.FLOOR_TEXTURES[STYLES[style]])
    if isinstance(texture, (int, np.integer)) and not isinstance(texture, bool):
        if not 0 <= texture < n_wall * n_floor:
            raise ValueError(f"texture must be in [0, {n_wall * n_floor}) for style {style} ({n_wall} wall x "
                             f"{n_floor} floor textures), or a (wall, floor) pair, or None; got {texture}.")
        return int(texture) // n_floor, int(texture) % n_floor
    try:
        wall, floor = (int(t) for t in texture)
    except (TypeError, ValueError):
        raise ValueError(f"texture must be an int, a (wall, floor) pair of ints or None; got {texture!r}.") from None
    if not (0 <= wall < n_wall and 0 <= floor < n_floor):
        raise ValueError(f"texture (wall, floor) must lie in [0, {n_wall}) x [0, {n_floor}) for style {style}; "
                         f"got {(wall, floor)}.")
    return wall, floor


def _check_style(style) -> int:
    if isinstance(style, bool) or not isinstance(style, (int, np.integer)) or int(style) not in STYLES:
        raise ValueError(f"style must be an int in 1..5 (labmaze style_01..style_05; DMC-VB trains on "
                         f"{TRAIN_STYLES} and tests on {TEST_STYLES}); got {style!r}.")
    return int(style)


def _fold_seed(seed) -> int:
    # TorchRL and gymnasium hand out 64-bit or negative seeds; numpy wants a non-negative int
    return int(seed) % 2**63


# --------------------------------------------------------------------------- geodesic distance


def _intermediates(dy: int, dx: int) -> list[tuple[int, int]]:
    """Cells a straight move between cell centres crosses; a move is allowed only when they are
    free, so no path cuts a wall corner."""
    ay, ax, sy, sx = abs(dy), abs(dx), int(np.sign(dy)), int(np.sign(dx))
    table = {(1, 0): [], (0, 1): [], (1, 1): [(0, 1), (1, 0)], (1, 2): [(0, 1), (1, 1)], (2, 1): [(1, 0), (1, 1)]}
    return [(sy * a, sx * b) for a, b in table[(ay, ax)]]


_MOVES = [(dy, dx) for dy in range(-2, 3) for dx in range(-2, 3)
          if (abs(dy), abs(dx)) in {(1, 0), (0, 1), (1, 1), (1, 2), (2, 1)}]


def grid_geodesic(free: np.ndarray, init: np.ndarray, spacing: float = 1.0) -> np.ndarray:
    """Shortest-path distances on a grid: ``min over paths of init[source] + path length``.

    Paths join cell centres by 16-neighbour moves (the 8 neighbours and the knight moves,
    lengths 1, sqrt 2, sqrt 5 times ``spacing``) through ``free`` cells only, never cutting a
    blocked cell's corner; in open space this overestimates Euclidean distance by at most ~2.7%
    (8 neighbours: ~8%). ``init`` is ``inf`` except at the sources. Solved by vectorised
    Bellman-Ford sweeps, exact for the graph. Unreachable or blocked cells stay ``inf``.
    """
    free = np.asarray(free, dtype=bool)
    rows, cols = free.shape
    pad = 2
    freep = np.pad(free, pad, constant_values=False)
    dp = np.pad(np.where(free, np.asarray(init, dtype=np.float64), np.inf), pad, constant_values=np.inf)
    d = dp[pad:pad + rows, pad:pad + cols]  # a view: updates land in dp

    def shifted(a, dy, dx):
        return a[pad + dy:pad + dy + rows, pad + dx:pad + dx + cols]

    moves = []
    for dy, dx in _MOVES:
        ok = free & shifted(freep, dy, dx)
        for iy, ix in _intermediates(dy, dx):
            ok = ok & shifted(freep, iy, ix)
        moves.append((dy, dx, spacing * float(np.hypot(dy, dx)), ok))
    while True:
        changed = False
        for dy, dx, cost, ok in moves:  # pull from (i+dy, j+dx); the moves are symmetric
            cand = shifted(dp, dy, dx) + cost
            better = ok & (cand < d)
            if better.any():
                d[better] = cand[better]
                changed = True
        if not changed:
            return d.copy()


class GeodesicMap:
    """Shortest-path distance (metres) to a goal over a fine grid of a maze's floor.

    Grid cells of ``resolution`` metres whose centre lies within ``wall_margin`` of a wall are
    blocked (the ant's torso, radius 0.25 m, cannot go there); free cells within ``seed_radius``
    of the goal start at their Euclidean distance to it, the rest follow :func:`grid_geodesic`.
    Blocked cells then take the distance of the nearest free cell plus the step to it, so every
    position the ant can reach has a finite value. ``__call__`` interpolates bilinearly between
    cell centres, so the distance (and the reward, its decrease) changes smoothly as the ant
    moves rather than in 0.25 m jumps.
    """

    def __init__(self, walls: np.ndarray, goal_xy, *, xy_scale: float = XY_SCALE, resolution: float = 0.25,
                 wall_margin: float = 0.25, seed_radius: float = 0.5):
        walls = np.asarray(walls, dtype=bool)
        k = xy_scale / resolution
        if resolution <= 0 or abs(k - round(k)) > 1e-9:
            raise ValueError(f"resolution must divide the cell size {xy_scale} m; got {resolution}.")
        self.resolution, self.xy_scale = float(resolution), float(xy_scale)
        self.goal = np.asarray(goal_xy, dtype=np.float64).reshape(2)
        h, w = walls.shape
        self.half = np.array([w * xy_scale / 2, h * xy_scale / 2])
        rows, cols = h * round(k), w * round(k)
        x = -self.half[0] + (np.arange(cols) + 0.5) * resolution
        y = self.half[1] - (np.arange(rows) + 0.5) * resolution
        cx, cy = np.meshgrid(x, y)  # [rows, cols] cell centres
        wall_xy = cell_to_world(np.argwhere(walls), walls.shape, xy_scale)
        gap_x = np.maximum(np.abs(cx[..., None] - wall_xy[:, 0]) - xy_scale / 2, 0.0)
        gap_y = np.maximum(np.abs(cy[..., None] - wall_xy[:, 1]) - xy_scale / 2, 0.0)
        self.wall_distance = np.hypot(gap_x, gap_y).min(-1)
        self.free = self.wall_distance >= wall_margin
        to_goal = np.hypot(cx - self.goal[0], cy - self.goal[1])
        near = self.free & (to_goal <= max(seed_radius, resolution))
        if not near.any():
            raise ValueError(f"goal {self.goal.tolist()} is within {wall_margin} m of a wall or outside the maze.")
        d = grid_geodesic(self.free, np.where(near, to_goal, np.inf), resolution)
        self.distances = self._fill_blocked(d)

    def _fill_blocked(self, d: np.ndarray) -> np.ndarray:
        blocked = ~self.free
        rows, cols = d.shape
        while True:  # 8-neighbour sweeps into blocked cells only
            dp = np.pad(d, 1, constant_values=np.inf)
            best = d.copy()
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    if dy or dx:
                        cand = dp[1 + dy:1 + dy + rows, 1 + dx:1 + dx + cols] + self.resolution * np.hypot(dy, dx)
                        best = np.where(blocked, np.minimum(best, cand), best)
            if np.array_equal(best, d):
                break
            d = best
        finite = np.isfinite(d)
        return np.where(finite, d, d[finite].max())  # only cells cut off from the goal

    def __call__(self, xy) -> float:
        res = self.resolution
        rows, cols = self.distances.shape
        u = np.clip((xy[0] + self.half[0]) / res - 0.5, 0.0, cols - 1.0)
        v = np.clip((self.half[1] - xy[1]) / res - 0.5, 0.0, rows - 1.0)
        j, i = min(int(u), cols - 2), min(int(v), rows - 2)
        fu, fv = u - j, v - i
        d = self.distances
        top = d[i, j] * (1 - fu) + d[i, j + 1] * fu
        bottom = d[i + 1, j] * (1 - fu) + d[i + 1, j + 1] * fu
        return float(top * (1 - fv) + bottom * fv)


# --------------------------------------------------------------------------- the dm_control task


class _OneTexture(composer.Entity):
    """One labmaze texture of a style. dm_control's ``WallTextures``/``FloorTextures`` hold all of a
    style's textures and the arena draws one with the global numpy RNG; with a single one the
    draw has one outcome."""

    def _build(self, kind: str, style: str, index: int):
        paths = (labmaze_assets.get_wall_texture_paths if kind == "wall" else labmaze_assets.get_floor_texture_paths)(style)
        name, path = list(paths.items())[index]
        self._mjcf_root = mjcf.RootElement(model=f"labmaze_{style}_{kind}")
        self._textures = [self._mjcf_root.asset.add("texture", type="2d", name=name, file=path)]

    @property
    def mjcf_model(self):
        return self._mjcf_root

    @property
    def textures(self):
        return self._textures


@dataclass(frozen=True)
class Placement:
    """An episode's start: the ant's xy and yaw (radians, 0 faces +x) and the goal's xy."""

    start: tuple[float, float]
    yaw: float
    goal: tuple[float, float]


def _regenerate(arena: mazes.MazeWithTargets) -> None:
    # MazeWithTargets.regenerate draws its (here single) textures with np.random.choice: keep the
    # global RNG as it was, so building an env never shifts anyone else's random stream
    state = np.random.get_state()
    try:
        arena.regenerate()
    finally:
        np.random.set_state(state)


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def place(model: mujoco.MjModel, data: mujoco.MjData, placement: Placement, target_mocap: int) -> None:
    """Put the ant at rest at ``placement`` (joints at their reference angles) and the target at
    its goal, after ``mj_resetData``. Shared by the fast path and :class:`AntMazeTask`, so both
    start from the same bits."""
    data.qpos[:7] = (*placement.start, 0.0, *_yaw_quat(placement.yaw))
    data.qpos[7:] = model.qpos0[7:]
    data.qvel[:] = 0.0
    data.mocap_pos[target_mocap] = (*placement.goal, 0.0)


class AntMazeTask(random_goal_maze.NullGoalMaze):
    """DMC-VB's ant-maze task, for composer: ``NullGoalMaze`` with a 0.5 m target sphere, no
    contact or aliveness termination (DMC-VB's ``aliveness_threshold=-1``), the DMC-VB cameras
    (a 64x64 top-down camera over the maze and the follow camera), and a start/goal set through
    ``placement`` rather than labmaze's spawn tokens. :class:`AntMaze` compiles its MJCF; a
    ``composer.Environment`` on it is the reference the fast path is tested against."""

    def __init__(self, walker: ant.Ant, arena: mazes.MazeWithTargets, *, physics_dt: float = 0.001,
                 control_dt: float = 0.025):
        walker.mjcf_model.worldbody.add("camera", name="follow_camera", pos=[-1, 0, 2], zaxis=[-1, 0, 2], mode="fixed")
        size = max(arena.maze.height, arena.maze.width)
        fovy = (360 / np.pi) * np.arctan2(size * arena.xy_scale / 2, _TOP_CAMERA_DISTANCE)
        arena.mjcf_model.worldbody.add("camera", name=CAMERAS[0], pos=[0, 0, _TOP_CAMERA_DISTANCE], zaxis=[0, 0, 1],
                                       mode="fixed", fovy=fovy)
        super().__init__(walker=walker, maze_arena=arena, randomize_spawn_position=False,
                         randomize_spawn_rotation=False, aliveness_threshold=-1.0, contact_termination=False,
                         physics_timestep=physics_dt, control_timestep=control_dt)
        walker.observables.egocentric_camera.enabled = False  # NullGoalMaze turns it on; pixels come from AntMaze
        self.target = target_sphere.TargetSphere(radius=TARGET_RADIUS)
        # a mocap body: moved per episode in mjData, so one compiled model serves a batch of envs.
        # It never pushes (its contacts are detection-only: margin -2r, gap 2r), so this costs nothing.
        arena.attach(self.target).mocap = True
        self.placement = Placement((0.0, 0.0), 0.0, (0.0, 0.0))

    @property
    def walker(self) -> ant.Ant:
        return self._walker

    @property
    def arena(self) -> mazes.MazeWithTargets:
        return self._maze_arena

    def initialize_episode_mjcf(self, random_state):
        _regenerate(self._maze_arena)
        # compile with the target at the goal, as DMC-VB does: a target left at the origin (a wall
        # cell in some mazes) touches the wall in composer's first forward, and TargetSphere then
        # counts itself reached and turns transparent
        traversal_utils.get_attachment_frame(self.target.mjcf_model).pos = (*self.placement.goal, 0.0)

    def initialize_episode(self, physics, random_state):
        place(physics.model.ptr, physics.data.ptr, self.placement, _target_mocap(physics.model.ptr))


def build_task(maze: str = "empty7x7", *, style: int = 2, texture: int | tuple[int, int] = (0, 0),
               physics_dt: float = 0.001, control_dt: float = 0.025) -> AntMazeTask:
    """A fresh :class:`AntMazeTask` (new dm_control entities) whose arena is already regenerated."""
    labmaze_style = STYLES[_check_style(style)]
    wall, floor = texture_indices(style, texture)
    layout = labmaze.FixedMazeWithRandomGoals(entity_layer=MAZES[maze_name(maze)] + "\n",
                                              random_state=np.random.RandomState(0))  # no tokens: never drawn
    arena = mazes.MazeWithTargets(
        maze=layout, xy_scale=XY_SCALE, z_height=WALL_HEIGHT,
        skybox_texture=labmaze_textures.SkyBox(SKY_STYLE),
        wall_textures=_OneTexture("wall", labmaze_style, wall),
        floor_textures=_OneTexture("floor", labmaze_style, floor),
    )
    task = AntMazeTask(ant.Ant(), arena, physics_dt=physics_dt, control_dt=control_dt)
    _regenerate(arena)  # before compiling: walls and floor tiles only exist after it
    return task


def _target_mocap(model: mujoco.MjModel) -> int:
    return int(model.body_mocapid[model.geom_bodyid[model.geom("target/geom").id]])


def _compile(maze: str, style: int, texture: tuple[int, int], physics_dt: float) -> mujoco.MjModel:
    root = build_task(maze, style=style, texture=texture, physics_dt=physics_dt).root_entity.mjcf_model
    return mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())


# --------------------------------------------------------------------------- the fast path


def _gl_context(size: int):
    # mujoco fixes its GL backend when first imported, and torchrl imports it (importing
    # torchrl.envs probes mujoco.mjx) before this module can set MUJOCO_GL: without a display
    # that backend is GLFW, which fails. Take EGL directly unless another backend was asked for.
    if os.environ.get("MUJOCO_GL", "egl").lower().strip() == "egl":
        from mujoco.egl import GLContext
    else:
        from mujoco.gl_context import GLContext
    return GLContext(size, size)


class CameraRig:
    """Draws a model's fixed cameras into one uint8 ``[3 * n_cameras, size, size]`` array (RGB
    per camera, CHW) with its own GL context; what ``mujoco.Renderer`` does per camera, with
    dm_control's scene options (rangefinder rays hidden)."""

    def __init__(self, model: mujoco.MjModel, cameras: list[int], size: int):
        self.model, self.cameras, self.size = model, list(cameras), int(size)
        self._gl = _gl_context(self.size)
        self._gl.make_current()
        self._context = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._context)
        self._scene = mujoco.MjvScene(model, maxgeom=10_000)
        self._option = mujoco.MjvOption()
        self._option.flags[mujoco.mjtVisFlag.mjVIS_RANGEFINDER] = False
        self._perturb = mujoco.MjvPerturb()
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._rect = mujoco.MjrRect(0, 0, self.size, self.size)
        self._frames = np.empty((len(self.cameras), self.size, self.size, 3), dtype=np.uint8)

    def render(self, data: mujoco.MjData) -> np.ndarray:
        self._gl.make_current()
        for i, cam in enumerate(self.cameras):
            self._camera.fixedcamid = cam
            mujoco.mjv_updateScene(self.model, data, self._option, self._perturb, self._camera,
                                   mujoco.mjtCatBit.mjCAT_ALL, self._scene)
            mujoco.mjr_render(self._rect, self._scene, self._context)
            mujoco.mjr_readPixels(self._frames[i], None, self._rect, self._context)
        # GL rows run bottom-up
        return np.ascontiguousarray(self._frames[:, ::-1].transpose(0, 3, 1, 2)).reshape(-1, self.size, self.size)

    def close(self) -> None:
        if self._context is not None:
            self._gl.make_current()
            self._context.free()
            self._gl.free()
            self._context = None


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


# --------------------------------------------------------------------------- TorchRL


class AntBatchEnv(EnvBase):
    """The TorchRL pieces every batch of :class:`AntMaze` episodes shares: ``num_envs`` ants of
    one maze in this process (one compiled model and renderer), one seeded generator per env,
    the 8 bounded torques as actions, done/terminated/truncated flags, partial resets and
    closing. Subclasses set ``observation_spec`` and define ``_reset`` and ``_step``."""

    def __init__(self, maze: str, num_envs: int, *, device=None, **kwargs):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}.")
        first = AntMaze(maze, **kwargs)
        self.ants = [first] + [AntMaze(maze, share=first, **kwargs) for _ in range(num_envs - 1)]
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.num_envs = int(num_envs)
        self._rngs = [np.random.default_rng([0, i]) for i in range(self.num_envs)]
        self._returns = np.zeros(self.num_envs, dtype=np.float32)
        n, dev = self.num_envs, self.device
        self.action_spec = Bounded(torch.as_tensor(first.action_low, dtype=torch.float32).expand(n, NUM_ACTIONS),
                                   torch.as_tensor(first.action_high, dtype=torch.float32).expand(n, NUM_ACTIONS),
                                   shape=(n, NUM_ACTIONS), dtype=torch.float32, device=dev)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32, device=dev)
        flag = Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=(n,), device=dev)

    def _to_reset(self, tensordict: TensorDictBase | None) -> np.ndarray:
        """The indices of the envs a reset applies to (all, or those of its ``"_reset"`` mask)."""
        mask = None if tensordict is None else tensordict.get("_reset", None)
        return np.arange(self.num_envs) if mask is None else np.flatnonzero(mask.reshape(self.num_envs).cpu().numpy())

    def _actions(self, tensordict: TensorDictBase) -> np.ndarray:
        return tensordict.get("action").reshape(self.num_envs, NUM_ACTIONS).cpu().numpy()

    def _out(self, observation: dict[str, torch.Tensor], reward=None, terminated=None, truncated=None) -> TensorDictBase:
        """The env's output TensorDict: ``observation`` and, after a step, the float reward and
        the bool flags per env (numpy ``[N]``); after a reset, all flags False."""
        n = self.num_envs
        if reward is None:
            terminated = truncated = np.zeros(n, dtype=bool)
        term, trunc = torch.from_numpy(terminated).reshape(n, 1), torch.from_numpy(truncated).reshape(n, 1)
        out = {**observation, "done": term | trunc, "terminated": term, "truncated": trunc}
        if reward is not None:
            out["reward"] = torch.from_numpy(np.asarray(reward, dtype=np.float32)).reshape(n, 1)
        return TensorDict(out, batch_size=self.batch_size).to(self.device)

    def _set_seed(self, seed: int | None) -> None:
        base = 0 if seed is None else _fold_seed(seed)
        self._rngs = [np.random.default_rng([base, i]) for i in range(self.num_envs)]

    def close(self, *, raise_if_closed: bool = True) -> None:
        for a in reversed(getattr(self, "ants", [])):  # the first owns the shared renderer
            a.close()
        super().close(raise_if_closed=raise_if_closed)


class AntMazeEnv(AntBatchEnv):
    """``num_envs`` :class:`AntMaze` episodes of one maze in this process, batched
    (``batch_size=[num_envs]``).

    Observations: ``"pixels"`` (uint8 ``[N, 9, 64, 64]``, absent with ``render=False``),
    ``"state"`` (float32 ``[N, 33]``, :data:`STATE_LAYOUT`), ``"distance"`` (geodesic metres),
    ``"episode_return"`` (float32 ``[N, 1]``) and ``"success"`` (bool ``[N, 1]``, the goal was
    reached this step: the dataset's reward-1 frame). Actions: float ``[N, 8]`` in [-1, 1].
    All copies share ``seed``, so with ``start_goal="fixed"`` they run the same task;
    :meth:`set_seed` seeds the per-env generators that ``start_goal="random"`` draws from.
    ``kwargs`` are :class:`AntMaze`'s.
    """

    def __init__(self, maze: str = "empty7x7", num_envs: int = 1, *, render: bool = True, device=None, **kwargs):
        super().__init__(maze, num_envs, device=device, render=render, **kwargs)
        self.with_pixels = bool(render)
        n, dev = self.num_envs, self.device
        column = Unbounded(shape=(n, 1), dtype=torch.float32, device=dev)
        obs = dict(state=Unbounded(shape=(n, STATE_SIZE), dtype=torch.float32, device=dev), distance=column.clone(),
                   episode_return=column.clone(), success=Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev))
        if render:
            obs["pixels"] = Bounded(0, 255, shape=(n, 3 * len(CAMERAS), IMAGE_SIZE, IMAGE_SIZE), dtype=torch.uint8,
                                    device=dev)
        self.observation_spec = Composite(**obs, shape=(n,), device=dev)

    def _observe(self) -> dict[str, torch.Tensor]:
        n = self.num_envs
        out = {
            "state": torch.from_numpy(np.stack([a.state() for a in self.ants])),
            "distance": torch.tensor([a.distance() for a in self.ants], dtype=torch.float32).reshape(n, 1),
            "episode_return": torch.from_numpy(self._returns.copy()).reshape(n, 1),
            "success": torch.tensor([a.goal_reached for a in self.ants], dtype=torch.bool).reshape(n, 1),
        }
        if self.with_pixels:
            out["pixels"] = torch.from_numpy(np.stack([a.pixels() for a in self.ants]))
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        for i in self._to_reset(tensordict):
            self.ants[i].reset(self._rngs[i])
            self._returns[i] = 0.0
        return self._out(self._observe())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        results = np.asarray([a.step(act) for a, act in zip(self.ants, self._actions(tensordict), strict=True)], dtype=np.float64)
        self._returns += results[:, 0].astype(np.float32)
        return self._out(self._observe(), results[:, 0], results[:, 1] > 0, results[:, 2] > 0)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.ants[0]!r}, num_envs={self.num_envs}, render={self.with_pixels})"


# --------------------------------------------------------------------------- gymnasium


class AntMazeGymEnv(gym.Env):
    """One :class:`AntMaze` episode as a gymnasium env; ``"pixels"`` is HWC (``[64, 64, 9]``), as
    gymnasium image envs have it; ``render_mode="rgb_array"`` gives the three views side by side."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, maze: str = "empty7x7", render_mode: str | None = None, **kwargs):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array'; got {render_mode!r}.")
        self.ant = AntMaze(maze, **kwargs)
        self.render_mode = render_mode
        spaces = {"state": gym.spaces.Box(-np.inf, np.inf, (STATE_SIZE,), dtype=np.float32)}
        if self.ant.renderer is not None:
            spaces["pixels"] = gym.spaces.Box(0, 255, (IMAGE_SIZE, IMAGE_SIZE, 3 * len(CAMERAS)), dtype=np.uint8)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(self.ant.action_low.astype(np.float32),
                                           self.ant.action_high.astype(np.float32), dtype=np.float32)

    def _obs(self) -> dict[str, np.ndarray]:
        obs = {"state": self.ant.state()}
        if self.ant.renderer is not None:
            obs["pixels"] = self.ant.pixels().transpose(1, 2, 0)
        return obs

    def _info(self) -> dict:
        return {"distance": self.ant.distance(), "success": self.ant.goal_reached}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.ant.reset(self.np_random)
        return self._obs(), self._info()

    def step(self, action):
        reward, terminated, truncated = self.ant.step(action)
        return self._obs(), reward, terminated, truncated, self._info()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        pix = self.ant.pixels()
        return np.concatenate([pix[3 * i:3 * i + 3].transpose(1, 2, 0) for i in range(len(CAMERAS))], axis=1)

    def close(self):
        self.ant.close()


def register_gym_envs() -> list[str]:
    """Register ``vep/AntMaze-<maze>-v0`` for the seven mazes; returns the ids."""
    return register_family(AntMazeGymEnv, "AntMaze", MAZES, "maze")


GYM_IDS = register_gym_envs()
