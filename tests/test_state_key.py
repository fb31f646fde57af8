"""The optional ``"state"`` key: its contract (validation, summary, concat, importers) and
the states the navigation and ant-maze collectors record beside their frames."""

from __future__ import annotations

import json
import os
import re

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from vep_torchrl.data import OfflineDataset, OfflineDatasetWriter
from vep_torchrl.errors import DatasetError

N = 12  # frames of the small datasets: episodes of 5, 4 and 3 frames


def small(state=None, *, path=None, task="toy") -> OfflineDataset:
    done = torch.zeros(N, dtype=torch.bool)
    done[[4, 8, 11]] = True
    reward = done.float()
    extra = None if state is None else {"state": state}
    return OfflineDataset.from_arrays(torch.zeros(N, 1, 4, 4, dtype=torch.uint8), reward, done=done, tasks=[task],
                                      extra=extra, path=path)


# -- the contract ---------------------------------------------------------------------------


def test_a_dataset_without_state_is_valid_loads_and_concatenates(tmp_path):
    ds = small(path=tmp_path / "a")
    loaded = OfflineDataset.load(tmp_path / "a")
    assert "state" not in loaded.data.keys() and loaded.validate() == [] and loaded.summary()["state"] is None
    both = OfflineDataset.concat([ds, small(task="other")], path=tmp_path / "c")
    assert both.validate() == [] and "state" not in both.data.keys() and len(both) == 2 * N


@pytest.mark.parametrize("state, width, dtype", [
    (torch.arange(N * 128).reshape(N, 128).to(torch.uint8), 128, "uint8"),  # ALE RAM
    (torch.randn(N, 8), 8, "float32"),
    (torch.randn(N, 1, dtype=torch.float64), 1, "float64"),
])
def test_a_valid_state_is_summarized_with_its_width(tmp_path, capsys, state, width, dtype):
    from vep_torchrl.cli import main

    ds = small(state, path=tmp_path / "d")
    assert ds.validate() == [] and torch.equal(ds.data["state"], state)
    assert ds.summary()["state"] == {"width": width, "dtype": dtype}
    assert main(["inspect", str(tmp_path / "d"), "--json", str(tmp_path / "s.json")]) == 0
    assert "state" in capsys.readouterr().out.split("keys: ")[1].splitlines()[0].split(", ")
    assert json.loads((tmp_path / "s.json").read_text())["summary"]["state"] == {"width": width, "dtype": dtype}


def nan_at(rows, col, dtype=torch.float32, value=float("nan")):
    state = torch.zeros(N, 3, dtype=dtype)
    state[rows, col] = value
    return state


@pytest.mark.parametrize("state, cause", [
    (torch.zeros(N), r"shape is \(12,\), expected \[N, D\] with D >= 1 values per frame: store it as \[N, 1\]"),
    (torch.zeros(N, 0), r"shape is \(12, 0\), expected \[N, D\] with D >= 1 .*leave the key out"),
    (torch.zeros(N, 2, 3), r"shape is \(12, 2, 3\), .*flatten it to one row per frame"),
    (torch.zeros(N, 2, dtype=torch.int64), r"dtype is torch.int64, expected uint8 .* or a float dtype: convert it"),
    (torch.zeros(N, 2, dtype=torch.bool), r"dtype is torch.bool, expected uint8"),
    (nan_at([7], 1), r"non-finite value nan at frame 7 \(column 1; 1 frame\(s\) in all\): .*re-collect"),
    (nan_at([9, 3], 2, torch.float64, float("-inf")), r"non-finite value -inf at frame 3 \(column 2; 2 frame\(s\) in all\)"),
])
def test_validation_names_what_is_wrong_with_a_state(state, cause):
    problems = small(state).validate()
    assert len(problems) == 1 and problems[0].key == "state", problems
    assert re.search(cause, str(problems[0])), str(problems[0])


def test_a_bad_state_and_bad_frames_are_both_reported():
    ds = small(nan_at([0], 0))
    ds.data.set("step", torch.zeros(N, dtype=torch.int64))
    assert sorted(p.key for p in ds.validate()) == ["state", "step"]


def test_state_rows_are_the_frames(tmp_path):
    writer = OfflineDatasetWriter(None, ["toy"])
    px = torch.zeros(5, 1, 4, 4, dtype=torch.uint8)
    with pytest.raises(ValueError, match=r"extra key 'state' has shape \(4, 8\); it needs 5 rows"):
        writer.add_episode(px, torch.zeros(5), extra={"state": torch.zeros(4, 8)})
    writer.add_episode(px, torch.zeros(5), extra={"state": torch.zeros(5, 8)})
    with pytest.raises(ValueError, match=r"do not match the dataset's keys.*state"):
        writer.add_episode(px, torch.zeros(5))  # an episode without it, in a dataset with it
    # on disk, a state of another length than the frames is refused on loading
    small(torch.zeros(N, 8), path=tmp_path / "d")
    meta_file = tmp_path / "d" / "data" / "meta.json"
    meta = json.loads(meta_file.read_text())
    meta["state"]["shape"] = [N - 1, 8]
    meta_file.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=rf"entry 'state' has shape \[{N - 1}, 8\] for {N} rows; the dataset is damaged"):
        OfflineDataset.load(tmp_path / "d")


def test_concat_keeps_a_state_all_datasets_have_and_refuses_one_only_some_have(tmp_path):
    a_state, b_state = torch.randn(N, 4), torch.randn(N, 4)
    a, b = small(a_state, task="a"), small(b_state, task="b")
    both = OfflineDataset.concat([a, b], path=tmp_path / "ab")
    assert both.validate() == [] and torch.equal(both.data["state"], torch.cat([a_state, b_state]))
    without = small(task="c")
    with pytest.raises(ValueError, match=r"different keys.*'state'"):
        OfflineDataset.concat([a, without])
    # the explicit way: drop the state first
    dropped = OfflineDataset.concat([OfflineDataset(a.data.exclude("state"), a.metadata), without])
    assert dropped.validate() == [] and "state" not in dropped.data.keys()


def test_imported_datasets_carry_a_state_only_when_asked(tmp_path):
    from vep_torchrl.data import import_torchrl_dataset

    n = 10
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[[3, 9]] = True
    TensorDict({"pixels": torch.zeros(n, 3, 5, 6, dtype=torch.uint8), "state": torch.arange(2 * n).reshape(n, 2),
                "next": {"reward": done.float(), "done": done}}, batch_size=[n]).memmap(tmp_path / "src")
    plain = import_torchrl_dataset(tmp_path / "src", tmp_path / "plain")
    assert "state" not in plain.data.keys() and plain.validate() == [] and plain.summary()["state"] is None
    kept = import_torchrl_dataset(tmp_path / "src", tmp_path / "kept", extra_keys=["state"])
    assert [str(p) for p in kept.validate()] == [
        "state: dtype is torch.int64, expected uint8 (raw bytes such as ALE RAM) or a float dtype: convert it with state.float()"]


# -- navigation ---------------------------------------------------------------------------


@pytest.mark.parametrize("policy, env_kwargs", [
    ({"kind": "route", "length": [1, 200]}, {}),
    ({"kind": "random"}, {"max_steps": 40}),
])
def test_navigation_states_are_the_poses_their_frames_were_rendered_at(tmp_path, policy, env_kwargs):
    from vep_torchrl.collect import collect_street_nav
    from vep_torchrl.envs.street_nav import STATE_LAYOUT, STATE_SIZE, build_street_nav

    assert STATE_LAYOUT == (("goal_offset", 2), ("heading_cos_sin", 2), ("odometry", 2), ("goal_distance", 1),
                            ("next_milestone", 1))  # the columns read below, as docs/navigation.md lists them
    collect_street_nav(str(tmp_path / "d"), ["CMU"], 200, policy=policy, env_kwargs=env_kwargs)
    ds = OfflineDataset.load(tmp_path / "d")
    assert ds.validate() == [] and ds.summary()["state"] == {"width": STATE_SIZE, "dtype": "float32"} == {"width": 8, "dtype": "float32"}
    nav = build_street_nav("CMU", **env_kwargs)
    xy, goal = nav.city.xy, nav.city.xy[nav.city.goal]
    state, pixels = ds.data["state"].numpy().astype(np.float64), ds.data["pixels"]
    reward = ds.data["next", "reward"].reshape(-1).numpy()
    for episode in ds.data["episode"].unique():
        rows = (ds.data["episode"] == episode).numpy()
        s, px, r = state[rows], pixels[rows], reward[rows]
        # the pose, read back: the node at that offset from the goal, the heading of (cos, sin)
        gap = np.linalg.norm(xy[None] - goal - s[:, None, 0:2], axis=-1)
        nodes = gap.argmin(1)
        assert gap.min(1).max() < 1e-3
        angle = np.degrees(np.arctan2(s[:, 3], s[:, 2]))
        grid = np.round(angle / 10) * 10  # the MDP turns on a 10-degree grid
        assert np.allclose(np.hypot(s[:, 2], s[:, 3]), 1.0, atol=1e-6) and np.abs(angle - grid).max() < 1e-3
        heading = grid % 360.0
        # each frame is the view from its pose: a state one step off would show another view
        for t in range(len(s)):
            assert torch.equal(px[t], torch.from_numpy(nav.views.view(int(nodes[t]), float(heading[t])))), t
        np.testing.assert_allclose(s[:, 4:6], (xy[nodes] - xy[nodes[0]]) / nav.odometry_scale, atol=1e-5)
        np.testing.assert_allclose(s[:, 6], np.hypot(*(xy[nodes] - goal).T), rtol=1e-6)
        # the next milestone counts down by the milestones paid before each frame
        paid_before = np.concatenate([[0.0], np.cumsum(r)[:-1]])
        np.testing.assert_array_equal(s[:, 7], nav.milestones - 1 - paid_before)


# -- ant maze -----------------------------------------------------------------------------


def test_ant_states_are_the_simulator_states_their_frames_were_rendered_at(tmp_path):
    import mujoco

    from vep_torchrl.collect import collect_ant_maze
    from vep_torchrl.envs.ant_maze import DATASET_STATE_LAYOUT, STATE_SIZE, AntMaze, GeodesicMap, maze_walls

    collect_ant_maze(str(tmp_path / "d"), ["empty7x7"], 60, policy={"kind": "random"}, env_kwargs={"max_steps": 30, "texture": 0})
    ds = OfflineDataset.load(tmp_path / "d")
    assert DATASET_STATE_LAYOUT == (("qpos_z_quat_joints", 13), ("qvel", 14), ("torso_xy", 2), ("goal_vector", 2),
                                    ("goal_vector_ego", 2), ("geodesic_distance", 1))  # as docs/ant_maze.md lists them
    assert ds.validate() == [] and ds.summary()["state"] == {"width": STATE_SIZE + 1, "dtype": "float32"} == {"width": 34, "dtype": "float32"}
    state, pixels = ds.data["state"].numpy().astype(np.float64), ds.data["pixels"].numpy()
    sim = AntMaze("empty7x7", texture=0, start_goal="random")  # the collector's maze, style and texture
    sim.reset(np.random.default_rng(0))
    m, d = sim.model, sim.data
    for episode in ds.data["episode"].unique():
        rows = np.flatnonzero((ds.data["episode"] == episode).numpy())
        s = state[rows]
        torso, goal = s[:, 27:29], s[:, 27:29] + s[:, 29:31]
        assert np.abs(goal - goal[0]).max() < 1e-5  # one goal per episode
        geodesic = GeodesicMap(maze_walls("empty7x7"), goal[0])
        np.testing.assert_allclose(s[:, 33], [geodesic(p) for p in torso], atol=1e-4)
        for t in (0, len(rows) // 2, len(rows) - 1):
            # the ant put back at frame t's state (qpos x, y from the torso's position) looks like frame t
            d.qpos[:2], d.qpos[2:], d.qvel[:] = 0.0, s[t, :13], s[t, 13:27]
            mujoco.mj_kinematics(m, d)
            d.qpos[:2] = torso[t] - d.xpos[sim._torso, :2]
            d.mocap_pos[sim._target_mocap, :2] = goal[t]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_camlight(m, d)
            view = sim.renderer.render(d).astype(np.int16)
            here = np.abs(view - pixels[rows[t]]).mean()
            beside = [np.abs(view - pixels[rows[u]]).mean() for u in (t - 1, t + 1) if 0 <= u < len(rows)]
            assert here < 0.05 and all(here < b / 10 for b in beside), (t, here, beside)  # not the frame before or after
    sim.close()
