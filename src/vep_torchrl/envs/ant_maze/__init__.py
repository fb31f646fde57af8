"""The visual ant maze of the VEP paper (Sec. V, "Ant"): DMC-VB's seven 7x7 mazes, rebuilt
from stock dm_control and stepped with raw MuJoCo (docs/ant_maze.md).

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

The modules, bottom to top: :mod:`.maze` the layouts, cell geometry and geodesic distance
(numpy only), :mod:`.camera` the three cameras and their renderer, :mod:`.scene` the dm_control
task and its compiled MJCF (with the visual styles), :mod:`.sim` the raw-MuJoCo fast path
(:class:`AntMaze`, bit-identical to composer), :mod:`.env` the TorchRL and gymnasium envs
(``vep/AntMaze-<maze>-v0``, registered on import). Importing this package imports MuJoCo and
dm_control; nothing in :mod:`vep_torchrl.envs` imports it until an ant maze is asked for.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede the mujoco import

from .camera import CAMERAS, IMAGE_SIZE, CameraRig
from .env import AntBatchEnv, AntMazeEnv, AntMazeGymEnv, register_gym_envs
from .maze import (
    MAZES,
    XY_SCALE,
    GeodesicMap,
    Placement,
    cell_to_world,
    free_cells,
    grid_geodesic,
    maze_name,
    maze_walls,
    wall_clearance,
    world_to_cell,
)
from .scene import (
    SKY_STYLE,
    STYLES,
    TARGET_RADIUS,
    TEST_STYLES,
    TRAIN_STYLES,
    WALL_HEIGHT,
    AntMazeTask,
    build_task,
    place,
    texture_indices,
)
from .sim import DATASET_STATE_LAYOUT, NUM_ACTIONS, STATE_LAYOUT, STATE_SIZE, AntMaze

GYM_IDS = register_gym_envs()

__all__ = [
    "CAMERAS", "DATASET_STATE_LAYOUT", "GYM_IDS", "IMAGE_SIZE", "MAZES", "NUM_ACTIONS", "SKY_STYLE", "STATE_LAYOUT",
    "STATE_SIZE", "STYLES", "TARGET_RADIUS", "TEST_STYLES", "TRAIN_STYLES", "WALL_HEIGHT", "XY_SCALE", "AntBatchEnv",
    "AntMaze", "AntMazeEnv", "AntMazeGymEnv", "AntMazeTask", "CameraRig", "GeodesicMap", "Placement", "build_task",
    "cell_to_world", "free_cells", "grid_geodesic", "maze_name", "maze_walls", "place", "register_gym_envs",
    "texture_indices", "wall_clearance", "world_to_cell",
]
