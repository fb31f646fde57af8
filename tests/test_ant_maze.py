"""The visual ant maze: layouts and walls, seeding, the fast path against composer, the
geodesic reward, the TorchRL and gymnasium envs, input errors."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
import pytest
import torch
from dm_control import composer
from torchrl.envs import CatFrames, TransformedEnv
from torchrl.envs.utils import check_env_specs

from vep_torchrl.envs.ant_maze import (
    CAMERAS,
    GYM_IDS,
    MAZES,
    STATE_SIZE,
    AntMaze,
    AntMazeEnv,
    GeodesicMap,
    Placement,
    build_task,
    cell_to_world,
    free_cells,
    grid_geodesic,
    maze_walls,
    world_to_cell,
)

# The seven layouts as the VEP/DMC-VB table prints them, side by side: an independent copy.
TABLE = """\
*******   *******   *******   *******   *******    *******    *******
*     *   ** *  *   *     *   *     *   *  *  *    *     *    *  *  *
*     *   *  *  *   *  *  *   * *   *   *    **    *** * *    ** *  *
*     *   *  *  *   * **  *   * *   *   *  *  *    *     *    *     *
*     *   *     *   *  ** *   * *** *   * * * *    *  ** *    * **  *
*     *   *    **   *     *   *     *   *     *    *     *    *    **
*******   *******   *******   *******   *******    *******    *******"""
NAMES = ["empty7x7", "easy7x7a", "easy7x7b", "easy7x7c", "medium7x7a", "medium7x7b", "medium7x7c"]
STARTS = [0, 10, 20, 30, 40, 51, 62]


def table_layout(name: str) -> list[str]:
    col = STARTS[NAMES.index(name)]
    return [line[col:col + 7] for line in TABLE.split("\n")]


@pytest.mark.parametrize("name", NAMES)
def test_layout_builds_with_its_walls(name):
    assert MAZES[name].split("\n") == table_layout(name)
    walls = np.array([[c == "*" for c in row] for row in table_layout(name)])
    assert np.array_equal(maze_walls(name), walls)
    assert free_cells(name) == [(r, c) for r in range(7) for c in range(7) if not walls[r, c]]

    ant = AntMaze(name, render=False)
    m, d = ant.model, ant.data
    ant.reset()
    boxes = [g for g in range(m.ngeom) if m.geom(g).name.startswith("wall") and "texturing" not in m.geom(g).name]
    assert boxes and all(m.geom_group[g] == 3 and m.geom_type[g] == 6 for g in boxes)  # 6: mjGEOM_BOX
    centres = cell_to_world([(r, c) for r in range(7) for c in range(7)], (7, 7))
    inside = np.zeros(49, dtype=bool)
    for g in boxes:
        inside |= (np.abs(centres - d.geom_xpos[g, :2]) < m.geom_size[g, :2]).all(-1)
    assert np.array_equal(inside.reshape(7, 7), walls), "wall boxes must cover exactly the '*' cells"
    assert np.allclose(d.geom_xpos[boxes, 2], 1.0) and np.allclose(m.geom_size[boxes, 2], 1.0)  # 2 m high

    # the cell <-> world mapping is the arena's own
    arena = build_task(name).arena
    cells = free_cells(name)
    assert np.allclose(cell_to_world(cells, (7, 7)), np.asarray(arena.grid_to_world_positions(cells))[:, :2])
    centres = cell_to_world(cells, (7, 7))
    assert np.array_equal(world_to_cell(centres + 1.2, (7, 7)), cells)
    assert np.array_equal(world_to_cell(centres + np.array([1.3, 0.0]), (7, 7)), np.asarray(cells) + np.array([0, 1]))


def test_fixed_seeds_fix_start_goal_and_textures():
    state = np.random.get_state()
    a, b, c = (AntMaze("easy7x7c", seed=s, render=False) for s in (7, 7, 8))
    after = np.random.get_state()
    assert np.array_equal(state[1], after[1]) and state[2] == after[2], "building must leave the global numpy RNG alone"
    assert a.fixed_placement == b.fixed_placement and a.texture == b.texture
    assert a.fixed_placement != c.fixed_placement
    assert len({AntMaze("easy7x7c", seed=s, render=False).texture for s in range(8)}) > 1
    for ant in (a, c):
        ant.reset(np.random.default_rng(123))  # fixed: the generator does not matter
        cell_s, cell_g = world_to_cell([ant.placement.start, ant.placement.goal], (7, 7))
        assert tuple(cell_s) in free_cells("easy7x7c") and tuple(cell_g) in free_cells("easy7x7c")
        assert tuple(cell_s) != tuple(cell_g)
    a.reset()
    assert a.placement == b.fixed_placement

    r1, r2 = (AntMaze("easy7x7c", seed=7, start_goal="random", render=False) for _ in range(2))
    r1.reset(np.random.default_rng(5))
    r2.reset(np.random.default_rng(5))
    assert r1.placement == r2.placement
    r2.reset(np.random.default_rng(6))
    assert r1.placement != r2.placement

    # same seed: same pixels; another texture: other pixels
    p, q, o = (AntMaze("easy7x7c", seed=7, texture=t) for t in (None, None, (a.texture[0] + 1) % 5))
    for ant in (p, q, o):
        ant.reset()
    assert np.array_equal(p.pixels(), q.pixels())
    assert not np.array_equal(p.pixels(), o.pixels())
    for ant in (p, q, o):
        ant.close()


def test_fast_path_is_composer_bit_for_bit():
    fast = AntMaze("medium7x7b", seed=3, msaa=True)  # msaa as dm_control renders, for the pixel check
    task = build_task("medium7x7b", style=fast.style, texture=fast.texture)
    task.placement = fast.fixed_placement
    env = composer.Environment(task, time_limit=float("inf"))
    assert env.control_timestep() == pytest.approx(0.025) and env.physics.timestep() == 0.001
    env.reset()
    fast.reset()
    physics = env.physics
    rng = np.random.default_rng(0)
    assert np.array_equal(physics.data.qpos, fast.data.qpos) and np.array_equal(physics.data.qvel, fast.data.qvel)
    moved = 0.0
    for step in range(300):
        action = rng.uniform(-1, 1, 8)
        for _ in range(fast.action_repeat):
            env.step(action)
        fast.step(action)
        assert np.array_equal(physics.data.qpos, fast.data.qpos), f"qpos differs after agent step {step}"
        assert np.array_equal(physics.data.qvel, fast.data.qvel), f"qvel differs after agent step {step}"
        moved = max(moved, float(np.hypot(*(fast.position() - fast.placement.start))))
    assert moved > 0.1  # the ant did move
    assert np.array_equal(physics.bind(task.walker.root_body).xpos[:2], fast.position())

    import dm_control._render

    if dm_control._render.BACKEND == "egl":  # dm_control was first imported with MUJOCO_GL=egl
        theirs = np.concatenate([physics.render(64, 64, camera_id=c).transpose(2, 0, 1) for c in CAMERAS])
        assert np.array_equal(theirs, fast.pixels()), "the three cameras must match dm_control's rendering"
    fast.close()
    env.close()


def test_grid_geodesic_hand_built():
    corridor = grid_geodesic(np.ones((1, 10), bool), np.r_[0.0, np.full(9, np.inf)][None], spacing=0.25)
    assert np.allclose(corridor[0], 0.25 * np.arange(10))

    open_field = np.full((5, 5), np.inf)
    open_field[2, 2] = 0.0
    d = grid_geodesic(np.ones((5, 5), bool), open_field)
    assert np.isclose(d[2, 4], 2) and np.isclose(d[4, 4], 2 * np.sqrt(2)) and np.isclose(d[3, 4], np.sqrt(5))

    free = np.ones((3, 3), bool)
    init = np.full((3, 3), np.inf)
    init[0, 0] = 0.0
    assert np.isclose(grid_geodesic(free, init)[2, 2], 2 * np.sqrt(2))
    free[1, 1] = False  # a wall in the middle: around it, no corner cutting
    d = grid_geodesic(free, init)
    assert np.isclose(d[2, 2], 4.0) and np.isclose(d[1, 2], 3.0) and np.isclose(d[2, 0], 2.0)
    assert np.isinf(d[1, 1])


def test_geodesic_map_on_mazes():
    # empty maze: close to Euclidean (16-neighbour grid, <= 2.7% longer)
    goal = cell_to_world([(3, 3)], (7, 7))[0]
    empty = GeodesicMap(maze_walls("empty7x7"), goal)
    for cell in [(1, 1), (5, 2), (1, 5)]:
        p = cell_to_world([cell], (7, 7))[0] + 0.1
        e = np.hypot(*(p - goal))
        assert e - 1e-9 <= empty(p) <= 1.03 * e
    assert empty(goal) <= 0.25 / np.sqrt(2) + 1e-9  # bilinear between the 4 nearest cell centres
    # easy7x7a: (1, 2) and (1, 4) are two cells apart, with the wall column (1..3, 3) between them
    walls = maze_walls("easy7x7a")
    a, b = cell_to_world([(1, 2), (1, 4)], (7, 7))
    m = GeodesicMap(walls, b)
    assert m(a) > 3 * np.hypot(*(a - b))  # down to row 4 and back up
    assert np.isfinite(m.distances).all() and not m.free[walls.repeat(10, 0).repeat(10, 1)].any()


def test_reward_is_the_geodesic_decrease():
    ant = AntMaze("easy7x7b", seed=1, render=False, max_steps=60)
    ant.reset()
    d0 = ant.distance()
    assert d0 == pytest.approx(ant.map(ant.position()))
    rng = np.random.default_rng(2)
    rewards, done = [], (False, False)
    while not any(done):
        r, *done = ant.step(rng.uniform(-1, 1, 8))
        rewards.append(r)
        assert r == pytest.approx(d0 - ant.distance() - sum(rewards[:-1]), abs=1e-9)
    assert len(rewards) == 60 and done == [False, True]  # truncated at max_steps
    assert sum(rewards) == pytest.approx(d0 - ant.distance(), abs=1e-9)
    assert np.abs(rewards).sum() > 0

    # reaching the goal terminates, with "success"
    goal = ant.fixed_placement.goal
    ant.reset(placement=Placement(goal, 0.0, goal))
    _, terminated, truncated = ant.step(np.zeros(8))
    assert terminated and not truncated and ant.goal_reached


def test_torchrl_env_specs_and_catframes():
    env = AntMazeEnv("medium7x7c", num_envs=2, start_goal="random", max_steps=5)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td["pixels"].shape == (2, 9, 64, 64) and td["pixels"].dtype == torch.uint8
    assert td["state"].shape == (2, STATE_SIZE) and td["success"].dtype == torch.bool
    assert env.action_spec.shape == (2, 8) and (env.action_spec.space.low == -1).all()
    # partial reset: only the masked env gets a new start
    starts = [a.placement for a in env.ants]
    td = env.step(td.set("action", env.action_spec.rand()))["next"]
    env.reset(td.set("_reset", torch.tensor([[True], [False]])))
    assert env.ants[0].placement != starts[0] and env.ants[1].placement == starts[1]
    assert env.ants[1].steps == 1 and env.ants[0].steps == 0
    # the batch shares one model and renderer; each env still shows its own episode
    alone = AntMaze("medium7x7c", start_goal="random", max_steps=5)
    alone.reset(placement=env.ants[0].placement)
    assert env.ants[1].renderer is env.ants[0].renderer and env.ants[1].model is env.ants[0].model
    assert np.array_equal(alone.pixels(), env.ants[0].pixels())
    assert not np.array_equal(env.ants[1].pixels(), env.ants[0].pixels())
    alone.close()

    stacked = TransformedEnv(env, CatFrames(N=3, dim=-3, in_keys=["pixels"], out_keys=["pixels_stack"]))
    check_env_specs(stacked, seed=1)
    roll = stacked.rollout(4)
    assert roll["pixels_stack"].shape == (2, 4, 27, 64, 64)
    assert torch.equal(roll["pixels_stack"][:, :, -9:], roll["pixels"])
    stacked.close()

    state_only = AntMazeEnv("empty7x7", num_envs=3, render=False)
    check_env_specs(state_only)
    assert "pixels" not in state_only.observation_spec.keys()


def test_gym_envs():
    assert [f"vep/AntMaze-{name}-v0" for name in NAMES] == GYM_IDS
    assert all(i in gym.registry for i in GYM_IDS)
    from gymnasium.utils.env_checker import check_env

    env = gym.make("vep/AntMaze-easy7x7a-v0", start_goal="random", max_steps=10)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs["pixels"].shape == (64, 64, 9) and obs["state"].shape == (STATE_SIZE,)
    assert env.unwrapped.ant.maze == "easy7x7a" and {"distance", "success"} <= set(info)
    env.close()


def test_bad_input_says_how_to_fix_it():
    with pytest.raises(ValueError, match="empty7x7, easy7x7a, easy7x7b, easy7x7c, medium7x7a, medium7x7b, medium7x7c"):
        AntMaze("hard11x11a")
    for style in (0, 6, "2", True):
        with pytest.raises(ValueError, match=r"style must be an int in 1\.\.5"):
            AntMaze(style=style)
    with pytest.raises(ValueError, match=r"texture must be in \[0, 35\)"):
        AntMaze(style=2, texture=35)
    with pytest.raises(ValueError, match="texture"):
        AntMaze(style=2, texture=(9, 0))
    with pytest.raises(ValueError, match="'fixed'"):
        AntMaze(start_goal="sometimes")
    with pytest.raises(ValueError, match="whole multiple"):
        AntMaze(control_dt=0.0255)
    with pytest.raises(ValueError, match="num_envs"):
        AntMazeEnv(num_envs=0)
    ant = AntMaze(render=False, start_goal="random")
    with pytest.raises(RuntimeError, match="reset"):
        ant.step(np.zeros(8))
    with pytest.raises(ValueError, match="pass reset"):
        ant.reset()
    ant.reset(np.random.default_rng(0))
    with pytest.raises(ValueError, match="8 actions"):
        ant.step(np.zeros(7))
    with pytest.raises(ValueError, match="finite"):
        ant.step(np.full(8, np.nan))
    with pytest.raises(RuntimeError, match="render=True"):
        ant.pixels()
