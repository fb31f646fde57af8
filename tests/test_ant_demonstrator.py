"""The ant maze demonstrator: the trot walks where it is told, the steered trot reaches goals,
the suboptimality dials lower its success, it is deterministic per generator, input errors.

Thresholds are set from measurements (examples/studies/tune_ant_trot.py's defaults, seed 0 placements):
see the comments at each one."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import dataclasses
import itertools

import numpy as np
import pytest

from vep_torchrl.envs.ant_demonstrator import TrotDemonstrator, TrotParams, trot_action, walk
from vep_torchrl.envs.ant_maze import MAZES, AntMaze, Placement, cell_to_world, free_cells, world_to_cell
from vep_torchrl.envs.ant_success import success_rate


@pytest.fixture(scope="module")
def empty():
    return AntMaze("empty7x7", render=False, start_goal="random")


def test_trot_action_is_a_bounded_diagonal_trot():
    p = TrotParams()
    for t in np.linspace(0.0, 2.0, 41):
        for direction in np.linspace(-np.pi, np.pi, 9):
            a = trot_action(p, direction, t)
            assert a.shape == (8,) and a.dtype == np.float32 and np.all(np.abs(a) <= 1.0)
            # the diagonal pairs: FL & BR ankles in phase, FR & BL half a period later
            assert a[1] == a[5] and a[3] == a[7]
    half = 0.5 / p.frequency
    assert np.allclose(trot_action(p, 0.3, 0.2)[[1, 5]], trot_action(p, 0.3, 0.2 + half)[[3, 7]], atol=1e-6)
    # walking along a leg's own direction leaves its hip still; across it the hip sweeps fully
    a = trot_action(dataclasses.replace(p, hip=0.5), np.deg2rad(45.0), 0.13)
    assert abs(a[0]) < 1e-6 and abs(a[4]) < 1e-6 and abs(a[2]) > 0.1


@pytest.mark.parametrize("offset", [0.0, np.pi / 8])
def test_trot_walks_in_the_commanded_body_direction(empty, offset):
    # open loop (the direction fixed in the body frame, no steering, no reflex) for 2 s from
    # rest, facing 0.7 rad. Measured: along-track 2.0-2.2 m, cross-track <= 0.09 m in the eight
    # directions k * 45 deg; along-track 1.6-2.0 m, cross-track 0.4-0.95 m (up to 31 deg off) in
    # the eight in between. The steering re-aims every step, which absorbs that bias.
    yaw = 0.7
    for k in range(8):
        direction = offset + 2 * np.pi * k / 8
        moved, tilt = walk(empty, direction, 40, yaw=yaw, hold=False)
        world = yaw + direction
        along = moved @ [np.cos(world), np.sin(world)]
        across = moved @ [-np.sin(world), np.cos(world)]
        print(f"direction {np.rad2deg(direction):.1f}: along {along:.2f} across {across:.2f} tilt {tilt:.2f}")
        assert along > 1.0, (k, moved)
        assert abs(across) < along, (k, moved)  # within 45 degrees
        assert tilt < 0.9


@pytest.fixture(scope="module")
def clean_empty():
    return success_rate("empty7x7", 10, seed=0)


@pytest.mark.parametrize("maze", ["empty7x7", "medium7x7a"])
def test_demonstrator_reaches_random_goals(maze, clean_empty):
    # measured over 50 episodes (seed 0): 100% on both (and on the other five mazes); the
    # threshold leaves room for one failure
    r = clean_empty if maze == "empty7x7" else success_rate(maze, 10, seed=0)
    assert r["episodes"] == 10
    assert r["success"] >= 0.9, r
    assert 20 < r["mean_steps"] < 600, r
    # the trot never turns on purpose: its heading is unrelated to where it walks, so about a
    # quarter of its moving steps (chance for a 90-degree cone) face the way it goes
    assert 0.1 < r["facing"] < 0.45, r


def test_dials_lower_success(clean_empty):
    # measured over 50 episodes of empty7x7 (seed 0): clean 100% in 159 steps on average;
    # detour=0.2 + noise=0.5: 30% in 661 steps (detour=0.05 + noise=0.5: 90% in 539). Over 10
    # episodes at p=0.3, 7 or more successes has a probability of about 1%.
    clean = clean_empty
    noisy = success_rate("empty7x7", 10, seed=0, detour=0.2, noise=0.5)
    assert clean["success"] >= 0.9
    assert noisy["success"] <= min(0.6, clean["success"] - 0.3), (clean, noisy)
    assert noisy["success"] == 0 or noisy["mean_steps"] > 1.5 * clean["mean_steps"], (clean, noisy)


def test_path_follows_the_maze():
    env = AntMaze("medium7x7a", render=False, start_goal="random")
    demo = TrotDemonstrator(env, np.random.default_rng(0))
    walls = env.walls
    cells = free_cells("medium7x7a")
    rng = np.random.default_rng(0)
    for _ in range(5):
        env.reset(rng)
        demo.begin()
        for cell in cells:
            path = demo.path(cell_to_world([cell], walls.shape)[0])
            assert path[0] == cell and path[-1] == demo.goal_cell
            assert len(path) - 1 == demo._cell_dist[cell]  # BFS: a shortest 4-neighbour path
            for a, b in itertools.pairwise(path):
                assert abs(a[0] - b[0]) + abs(a[1] - b[1]) == 1 and not walls[b]
        assert tuple(world_to_cell(env.placement.goal, walls.shape)[0]) == demo.goal_cell
        d = demo.direction()
        assert np.isfinite(d) and -np.pi <= d <= np.pi


def _rollout(seed: int, steps: int = 120, **dials) -> tuple[np.ndarray, np.ndarray]:
    env = AntMaze("medium7x7a", render=False, start_goal="random")
    env.reset(np.random.default_rng(5))
    demo = TrotDemonstrator(env, np.random.default_rng(seed), **dials)
    demo.begin()
    actions, positions = [], []
    for _ in range(steps):
        actions.append(demo.act())
        env.step(actions[-1])
        positions.append(env.position())
    return np.array(actions), np.array(positions)


def test_same_generator_same_trajectory():
    dials = dict(detour=0.05, noise=0.3)
    a1, p1 = _rollout(7, **dials)
    a2, p2 = _rollout(7, **dials)
    assert a1.dtype == np.float32 and a1.shape == (120, 8) and np.all(np.abs(a1) <= 1.0)
    assert np.array_equal(a1, a2) and np.array_equal(p1, p2)
    a3, _ = _rollout(8, **dials)
    assert not np.array_equal(a1, a3)
    # with the dials off the generator is never drawn from: any seed, one trajectory
    c1, _ = _rollout(1, steps=40)
    c2, _ = _rollout(2, steps=40)
    assert np.array_equal(c1, c2)


def test_global_rng_untouched():
    state = np.random.get_state()
    _rollout(3, steps=30, detour=0.2, noise=0.2)
    after = np.random.get_state()
    assert np.array_equal(after[1], state[1]) and after[2:] == state[2:]


def test_bad_input(empty):
    rng = np.random.default_rng(0)
    for bad in (-0.1, 1.5, np.nan):
        with pytest.raises(ValueError, match="detour"):
            TrotDemonstrator(empty, rng, detour=bad)
    for bad in (-0.5, np.inf, np.nan):
        with pytest.raises(ValueError, match="noise"):
            TrotDemonstrator(empty, rng, noise=bad)
    with pytest.raises(TypeError, match="Generator"):
        TrotDemonstrator(empty, 0)
    with pytest.raises(ValueError, match="frequency"):
        TrotParams(frequency=0.0)
    with pytest.raises(ValueError, match="amplitudes"):
        TrotParams(hip=-1.0)
    with pytest.raises(ValueError, match="tilt"):
        TrotParams(tilt=0.0)
    with pytest.raises(ValueError, match="episodes"):
        success_rate("empty7x7", 0)
    with pytest.raises(ValueError, match="unknown maze"):
        success_rate("nowhere", 1)
    fresh = AntMaze("empty7x7", render=False)
    demo = TrotDemonstrator(fresh, rng)
    with pytest.raises(RuntimeError, match="reset"):
        demo.begin()
    with pytest.raises(RuntimeError, match="begin"):
        demo.act()
    with pytest.raises(ValueError, match="detour"):
        success_rate("empty7x7", 1, detour=-1.0)
    assert set(MAZES) >= {"empty7x7", "medium7x7a"}
    fresh.reset(placement=Placement((0.0, 0.0), 0.0, (2.5, 2.5)))
    demo.begin()
    assert demo.act().shape == (8,)
