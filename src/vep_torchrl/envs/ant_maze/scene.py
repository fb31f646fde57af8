"""The scene: DMC-VB's ant-maze task rebuilt from stock dm_control entities
(:class:`AntMazeTask`, :func:`build_task`), and its MJCF compiled for the fast path.

The dm_control ``Ant`` walker stands in a labmaze ``FixedMazeWithRandomGoals`` laid out in a
``MazeWithTargets`` arena (2.5 m cells, 2 m high walls), with a target sphere of radius 0.5
and a ``NullGoalMaze``-style task. The MJCF is built once from these entities, with the
arena's ``regenerate()`` called before compiling (a maze compiled before it has no walls),
and compiled with plain ``mujoco.MjModel.from_xml_string``. :func:`place` puts the ant and
the target at an episode's :class:`~vep_torchrl.envs.ant_maze.maze.Placement`; the fast path
and composer share it, so both start from the same bits.

Visual styles: ``style`` 1..5 is labmaze's ``style_01``..``style_05`` for both walls and floor
(DMC-VB's ``visual_style`` 0..4 is ``style_01``..``style_05``: it trains on 2-5 and tests on 1,
:data:`TRAIN_STYLES`, :data:`TEST_STYLES`), with DMC-VB's ``sky_02`` skybox. dm_control picks the
texture inside a style with the global numpy RNG; here it is an explicit ``texture`` index (or
drawn from ``np.random.default_rng`` of ``seed``), and the arena only ever sees that one texture.
"""

from __future__ import annotations

import labmaze
import mujoco
import numpy as np
from dm_control import composer, mjcf
from dm_control.locomotion.arenas import labmaze_textures, mazes
from dm_control.locomotion.props import target_sphere
from dm_control.locomotion.tasks import random_goal_maze
from dm_control.locomotion.walkers import ant
from dm_control.mjcf import traversal_utils
from labmaze import assets as labmaze_assets

from .camera import CAMERAS
from .maze import MAZES, XY_SCALE, Placement, maze_name

__all__ = [
    "SKY_STYLE", "STYLES", "TARGET_RADIUS", "TEST_STYLES", "TRAIN_STYLES", "WALL_HEIGHT", "AntMazeTask", "build_task",
    "place", "texture_indices",
]

STYLES: dict[int, str] = {k: f"style_{k:02d}" for k in range(1, 6)}  # walls and floor alike
TRAIN_STYLES = (2, 3, 4, 5)
TEST_STYLES = (1,)
SKY_STYLE = "sky_02"
WALL_HEIGHT = 2.0
TARGET_RADIUS = 0.5
_TOP_CAMERA_DISTANCE = 100.0


def texture_indices(style: int, texture: int | tuple[int, int]) -> tuple[int, int]:
    """``(wall, floor)`` texture indices in labmaze's lists for ``style``. An int enumerates the
    pairs row-major (``wall * n_floor + floor``), so one integer names every combination.

    Args:
        style: the visual style, 1..5 (:data:`STYLES`).
        texture: an int in ``[0, n_wall * n_floor)`` or a ``(wall, floor)`` pair; out of range is
            a ``ValueError`` that gives the ranges.

    Returns:
        the ``(wall, floor)`` pair of ints.

    Examples:
        >>> from vep_torchrl.envs.ant_maze import texture_indices
        >>> texture_indices(2, 7)  # style 2 has 7 wall and 5 floor textures: 7 = 1 * 5 + 2
        (1, 2)
        >>> texture_indices(2, (1, 2))
        (1, 2)
        >>> texture_indices(2, 35)
        Traceback (most recent call last):
        ...
        ValueError: texture must be in [0, 35) for style 2 (7 wall x 5 floor textures), ...
    """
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
    start from the same bits.

    Args:
        model: the compiled ant-maze model (:func:`build_task`'s MJCF).
        data: its ``MjData``, written in place (``qpos``, ``qvel``, ``mocap_pos``).
        placement: the ant's start and yaw and the goal.
        target_mocap: the mocap index of the target's body.

    Examples:
        >>> import mujoco
        >>> import numpy as np
        >>> from vep_torchrl.envs.ant_maze import Placement, build_task, place
        >>> root = build_task("empty7x7").root_entity.mjcf_model
        >>> model = mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())
        >>> data = mujoco.MjData(model)
        >>> mocap = int(model.body_mocapid[model.body("target/").id])
        >>> place(model, data, Placement((-5.0, 5.0), np.pi / 2, (5.0, -5.0)), mocap)
        >>> mujoco.mj_forward(model, data)
        >>> data.body("walker/torso").xpos[:2].tolist(), data.mocap_pos[mocap].tolist()
        ([-5.0, 5.0], [5.0, -5.0, 0.0])
        >>> np.array_equal(data.qpos[7:], model.qpos0[7:])  # the joints at their reference angles
        True
    """
    data.qpos[:7] = (*placement.start, 0.0, *_yaw_quat(placement.yaw))
    data.qpos[7:] = model.qpos0[7:]
    data.qvel[:] = 0.0
    data.mocap_pos[target_mocap] = (*placement.goal, 0.0)


class AntMazeTask(random_goal_maze.NullGoalMaze):
    """DMC-VB's ant-maze task, for composer: ``NullGoalMaze`` with a 0.5 m target sphere, no
    contact or aliveness termination (DMC-VB's ``aliveness_threshold=-1``), the DMC-VB cameras
    (a 64x64 top-down camera over the maze and the follow camera), and a start/goal set through
    ``placement`` rather than labmaze's spawn tokens. :class:`AntMaze` compiles its MJCF; a
    ``composer.Environment`` on it is the reference the fast path is tested against.

    :func:`build_task` builds one with fresh entities; set ``placement`` (a
    :class:`~vep_torchrl.envs.ant_maze.Placement`) before each ``reset``.

    Args:
        walker: the dm_control ``Ant`` (the follow camera is added to it).
        arena: the ``MazeWithTargets`` (the top-down camera and the target are added to it).
        physics_dt: the physics timestep, seconds (1 ms).
        control_dt: the control timestep, seconds (25 ms).

    Examples:
        >>> import numpy as np
        >>> from dm_control import composer
        >>> from vep_torchrl.envs.ant_maze import AntMazeTask, Placement, build_task
        >>> task = build_task("empty7x7")
        >>> isinstance(task, AntMazeTask), type(task.walker).__name__, type(task.arena).__name__
        (True, 'Ant', 'MazeWithTargets')
        >>> task.placement = Placement(start=(0.0, -2.5), yaw=0.0, goal=(0.0, 2.5))
        >>> env = composer.Environment(task)
        >>> env.control_timestep(), env.physics.timestep()
        (0.025, 0.001)
        >>> _ = env.reset()
        >>> env.physics.bind(task.walker.root_body).xpos[:2].tolist()
        [0.0, -2.5]
        >>> env.step(np.zeros(8)).reward
        0.0
        >>> env.close()
    """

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
    """A fresh :class:`AntMazeTask` (new dm_control entities) whose arena is already regenerated.

    Args:
        maze: one of :data:`MAZES`.
        style: the visual style, 1..5 (:data:`STYLES`; DMC-VB trains on 2-5, tests on 1).
        texture: the wall/floor texture inside the style (:func:`texture_indices`).
        physics_dt: the physics timestep, seconds (1 ms).
        control_dt: the control timestep, seconds (25 ms).

    Returns:
        the :class:`AntMazeTask`; ``task.root_entity.mjcf_model`` is its MJCF, ready to compile.

    Examples:
        >>> import mujoco
        >>> from vep_torchrl.envs.ant_maze import CAMERAS, build_task
        >>> task = build_task("easy7x7a", style=3, texture=(1, 2))
        >>> task.arena.xy_scale, task.control_timestep, task.physics_timestep
        (2.5, 0.025, 0.001)
        >>> root = task.root_entity.mjcf_model
        >>> model = mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())
        >>> model.nu, model.nq, model.nmocap  # 8 actuators; free joint + 8 hinges; the target
        (8, 15, 1)
        >>> all(model.camera(name).id >= 0 for name in CAMERAS)
        True
        >>> [model.texture(i).name for i in range(model.ntex)]
        ['labmaze_sky_02/texture', 'labmaze_style_03_wall/cyan', 'labmaze_style_03_floor/green_bright',
         'target/target_sphere']
    """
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

