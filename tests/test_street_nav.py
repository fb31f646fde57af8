"""City navigation: the StreetLearn data model, the renderer, the authors' MDP, the envs."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from vep_torchrl.envs.street_nav import (
    CITY_STYLES,
    GYM_IDS,
    City,
    FacadeRenderer,
    PanoramaSource,
    StreetNav,
    StreetNavEnv,
    build_street_nav,
    make_city,
)
from vep_torchrl.envs.street_nav.demonstrator import RouteDemonstrator, route_actions


class Flat(PanoramaSource):
    """A view that shows which node and heading it is, for graphs without buildings."""

    def columns(self, node, cols):
        out = np.zeros((3, self.height, len(cols)), dtype=np.uint8)
        out[0] = node
        out[1] = cols[:, None].T % 256
        return out


def line_city(n: int = 11, spacing: float = 10.0) -> City:
    """Nodes 0..n-1 due north of each other; source 0, goal n-1."""
    xy = np.stack([np.zeros(n), np.arange(n) * spacing], -1)
    nbrs = [np.asarray([j for j in (i - 1, i + 1) if 0 <= j < n]) for i in range(n)]
    return City("line", [f"n{i}" for i in range(n)], xy, np.zeros(n), nbrs, source=0, goal=n - 1)


def line_nav(**kw) -> StreetNav:
    city = line_city()
    return StreetNav(city, Flat(city), **{"start_radius": 0, "milestones": 5, **kw})


TURN_AROUND = [3] * 9  # nine turns of +20 degrees


def play(nav, actions):
    return [nav.step(a) for a in actions]


def test_milestones_fire_once_on_forward_moves_to_new_nodes():
    nav = line_nav()
    nav.reset(np.random.default_rng(0), heading=0.0)
    assert nav.d0 == 100.0  # milestones at 80, 60, 40, 20 m, then the goal
    rewards = [r for r, _, _ in play(nav, [0, 0, 0])]  # nodes 1, 2, 3: 90, 80, 70 m
    assert rewards == [0.0, 0.0, 1.0]  # 80 is not below 80
    assert [r for r, _, _ in play(nav, [1, 2, 3, 4])] == [0.0] * 4  # turns pay nothing
    back = play(nav, [*TURN_AROUND, 0, 0])  # back to nodes 2, 1
    assert nav.node == 1 and all(r == 0 for r, _, _ in back)
    again = play(nav, [*TURN_AROUND, 0, 0, 0])  # revisits 2, 3 pay nothing; node 4 (60 m) is no new milestone
    assert [r for r, _, _ in again][-3:] == [0.0, 0.0, 0.0] and nav.node == 4
    assert [r for r, _, _ in play(nav, [0])] == [1.0]  # node 5: 50 m < 60 m
    rest = play(nav, [0] * 5)  # nodes 6..10
    assert [r for r, _, _ in rest] == [0.0, 1.0, 0.0, 1.0, 1.0]  # 40 at node 7, 20 at node 9, goal at 10
    assert rest[-1][1] is True and not any(t for _, t, _ in rest[:-1])
    assert sum(r for r, _, _ in back + again + rest) + 2 == 5


def test_milestones_need_a_new_best_distance():
    nav = line_nav(start_radius=3)
    nav.reset(np.random.default_rng(0), start=3, heading=180.0)  # facing away from the goal
    assert [r for r, _, _ in play(nav, [0, 0, 0])] == [0.0, 0.0, 0.0] and nav.node == 0
    # d0 = 70 m: milestones at 56, 42, 28, 14 m. Back north over visited nodes 1, 2, 3;
    # node 4 (60 m) is a new best but above 56 m; node 5 (50 m) pays
    rewards = [r for r, _, _ in play(nav, TURN_AROUND + [0] * 5)]
    assert rewards[-5:] == [0.0, 0.0, 0.0, 0.0, 1.0]


def test_forward_picks_the_nearest_neighbour_within_30_degrees_else_stays():
    xy = np.array([[0.0, 0.0], [0.0, 10.0], [10 * np.sin(np.radians(25)), 10 * np.cos(np.radians(25))], [10.0, 0.0]])
    nbrs = [np.array([1, 2, 3]), np.array([0]), np.array([0]), np.array([0])]
    city = City("star", list("abcd"), xy, np.zeros(4), nbrs, source=0, goal=3)
    nav = StreetNav(city, Flat(city), start_radius=0)
    for heading, expected in [(0.0, 1), (20.0, 2), (50.0, 2), (60.0, 3), (330.0, 1), (180.0, None), (130.0, None)]:
        nav.reset(np.random.default_rng(0), start=0, heading=heading)
        assert nav.forward_neighbor() == expected, heading
    nav.reset(np.random.default_rng(0), start=0, heading=180.0)
    reward, terminated, truncated = nav.step(0)
    assert nav.node == 0 and (reward, terminated, truncated) == (0.0, False, False)


def test_horizon_truncates_and_goal_terminates():
    nav = line_nav(max_steps=4)
    nav.reset(np.random.default_rng(0), heading=90.0)
    out = play(nav, [1, 1, 1, 1])
    assert [t for _, _, t in out] == [False, False, False, True] and not any(te for _, te, _ in out)
    with pytest.raises(ValueError, match=r"actions are 0\.\.4"):
        nav.step(5)


def test_the_start_set_is_exactly_the_r_hop_set():
    city = make_city("CMU", blocks=(3, 3), displacement=(60.0, 80.0))
    adjacency = np.zeros((len(city), len(city)), dtype=np.int64)
    for i, nbrs in enumerate(city.neighbors):
        adjacency[i, nbrs] = 1
    reach = np.eye(len(city), dtype=np.int64)[city.source]
    for _ in range(2):  # independent of BFS: two hops of the adjacency matrix
        reach = np.minimum(reach + reach @ adjacency, 1)
    expected = set(np.flatnonzero(reach).tolist())
    nav = StreetNav(city, Flat(city), start_radius=2)
    assert set(nav.starts.tolist()) == expected
    rng = np.random.default_rng(0)
    drawn, headings = set(), set()
    for _ in range(600):
        nav.reset(rng)
        drawn.add(nav.start)
        headings.add(nav.heading)
    assert drawn == expected and headings == {10.0 * k for k in range(36)}


@pytest.mark.parametrize("name", list(CITY_STYLES))
def test_a_shortest_path_agent_earns_all_15_rewards(name):
    nav = build_street_nav(name)
    rng = np.random.default_rng(1)
    city = nav.city
    assert np.allclose(city.xy[city.goal] - city.xy[city.source], (150.0, 200.0), atol=6.0)
    for _ in range(3):
        nav.reset(rng)
        actions = route_actions(nav, city.shortest_path(nav.node, city.goal), nav.heading)
        out = play(nav, actions)
        assert sum(r for r, _, _ in out) == 15.0 and out[-1][1] and nav.node == city.goal
        assert not any(te for _, te, _ in out[:-1])


def test_cities_are_deterministic_and_look_different():
    a, b = make_city("Allegheny"), make_city("Allegheny")
    assert np.array_equal(a.xy, b.xy) and np.array_equal(a.buildings.walls, b.buildings.walls)
    assert not np.array_equal(make_city("Allegheny", seed=7).xy, a.xy)
    means = []
    for name in CITY_STYLES:
        city = make_city(name)
        means.append(FacadeRenderer(city).panorama(city.source).reshape(3, -1).mean(1))
    means = np.stack(means)
    gaps = np.abs(means[:, None] - means[None]).sum(-1)[np.triu_indices(len(means), 1)]
    assert gaps.min() > 5.0, gaps  # every pair differs by > 5 grey levels of mean colour


def test_views_from_the_cache_equal_rendered_views_and_culling_is_exact():
    city = make_city("UnionSquare")
    direct, cached = FacadeRenderer(city), FacadeRenderer(city, cache=8)
    rng = np.random.default_rng(0)
    for node in rng.integers(0, len(city), 12):
        for heading in (0.0, 10.0, 170.0, 350.0):
            assert np.array_equal(direct.view(int(node), heading), cached.view(int(node), heading))
        # the visible walls give the nearest hit of every candidate wall (in range, facing)
        cols = np.arange(direct.pano_width)
        near = direct._walls_near(int(node))
        everything = direct._candidates(int(node))
        d_all, k_all, _ = direct._cast(int(node), cols, everything)
        d_vis, k_vis, _ = direct._cast(int(node), cols, near)
        assert np.array_equal(d_all, d_vis) and np.array_equal(everything[k_all][np.isfinite(d_all)], near[k_vis][np.isfinite(d_vis)])
    assert len(cached._cache) == 8
    with pytest.raises(ValueError, match="not on the panorama's grid"):
        direct.view(0, 0.5)


def test_torchrl_env_specs_seeding_and_odometry():
    env = StreetNavEnv("HudsonRiver", 3)
    check_env_specs(env)
    actions = torch.randint(0, 5, (3, 40), generator=torch.Generator().manual_seed(0))

    def run(seed):
        e = StreetNavEnv("HudsonRiver", 3)
        e.set_seed(seed)
        td = e.reset()
        out = []
        for t in range(40):
            td["action"] = actions[:, t]
            td = e.step(td)
            out.append(td["next"].clone())
            td = e.step_mdp(td)
        return torch.stack(out, 1), e

    first, e1 = run(5)
    second, _ = run(5)
    other, _ = run(6)
    assert (first == second).all()
    assert not (first["pixels"] == other["pixels"]).all()
    nav = e1.navs[0]
    expected = (nav.city.xy[nav.node] - nav.city.xy[nav.start]) / 100.0
    assert np.allclose(first["odometry"][0, -1].numpy(), expected, atol=1e-5)


def test_gymnasium_envs_are_registered_per_city():
    from gymnasium.utils.env_checker import check_env

    assert [f"vep/StreetNav-{name}-v0" for name in CITY_STYLES] == GYM_IDS
    env = gym.make("vep/StreetNav-SouthShore-v0")
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    again, _ = env.reset(seed=3)
    assert obs["pixels"].shape == (84, 84, 3) and np.array_equal(obs["pixels"], again["pixels"])


def test_demonstrations_respect_their_dials():
    nav = build_street_nav("WallStreet")
    rng = np.random.default_rng(0)
    for band in [(1, 400), (500, 800)]:
        episodes = RouteDemonstrator(nav, length=band, min_return=12).episodes(rng)
        for _ in range(4):
            views, rewards, reached, _ = next(episodes)
            assert band[0] <= len(views) == len(rewards) <= band[1]
            assert 12 <= sum(rewards) <= 15 and reached
    rng = np.random.default_rng(3)
    nav.reset(rng)
    route = RouteDemonstrator(nav)._route(rng)  # what the same draws give a full demonstration
    part = next(RouteDemonstrator(nav, completion=0.1).episodes(np.random.default_rng(3)))
    assert len(part[0]) == round(0.1 * len(route)) and not part[2]
    with pytest.raises(ValueError, match="exceeds the most"):
        RouteDemonstrator(nav, min_return=16)
    with pytest.raises(RuntimeError, match="widen the band"):
        next(RouteDemonstrator(nav, length=(1, 3), max_tries=5).episodes(rng))


def test_vep_collect_writes_navigation_demonstrations(tmp_path, capsys):
    import json

    from vep_torchrl.cli import main
    from vep_torchrl.data import OfflineDataset

    assert main(["collect", str(tmp_path / "d"), "--benchmark", "nav", "--cities", "WallStreet", "cmu", "--frames", "300",
                 "--policy", "{kind: route, length: [1, 200]}"]) == 0
    assert "value histogram of CMU" in capsys.readouterr().out
    ds = OfflineDataset.load(tmp_path / "d")
    assert ds.validate() == [] and ds.task_names == ["WallStreet", "CMU"]
    td = ds.data
    assert td["pixels"].shape[1:] == (3, 84, 84) and "action" not in td.keys()
    for episode in td["episode"].unique():
        rows = td["episode"] == episode
        rewards = td["next", "reward"][rows].reshape(-1)
        assert 1 <= rows.sum() <= 200
        assert bool(td["next", "terminated"][rows][-1]) and float(rewards.sum()) == 15.0  # every route reaches the goal
    summary = json.loads((tmp_path / "d" / "collect_summary.json").read_text())
    assert summary["policy"] == {"kind": "route", "length": [1, 200]}
    assert main(["collect", str(tmp_path / "e"), "--benchmark", "nav", "--policy", "{kind: teleport}"]) == 2
    assert "bad navigation policy" in capsys.readouterr().err and not (tmp_path / "e").exists()


def test_navigation_collection_resumes_and_random_play_truncates(tmp_path, monkeypatch):
    from vep_torchrl import collect
    from vep_torchrl.collect import nav
    from vep_torchrl.data import OfflineDataset

    path = str(tmp_path / "d")
    original = nav.nav_episodes

    def crash_in_cmu(nav, policy, rng):
        if nav.city.name == "CMU":
            raise OSError("killed")
        return original(nav, policy, rng)

    monkeypatch.setattr(nav, "nav_episodes", crash_in_cmu)
    kwargs = dict(policy={"kind": "random"}, env_kwargs={"max_steps": 40}, chunk_frames=80)
    with pytest.raises(OSError, match="killed"):
        collect.collect_street_nav(path, ["Allegheny", "CMU"], 200, **kwargs)
    monkeypatch.setattr(nav, "nav_episodes", original)
    collect.collect_street_nav(path, ["Allegheny", "CMU"], 200, resume=True, **kwargs)
    ds = OfflineDataset.load(path)
    assert ds.validate() == []
    counts = torch.bincount(ds.data["task"], minlength=2).tolist()
    assert counts == [200, 200]  # 40-step episodes fill 200 exactly, the first city once
    truncated = ds.data["next", "truncated"].reshape(-1)
    assert int(truncated.sum()) + int(ds.data["next", "terminated"].sum()) == 10


def test_the_ppo_pipeline_passes_odometry_next_to_the_embeddings():
    import functools

    from vep_torchrl.models import build_encoder
    from vep_torchrl.rl import PPO, PPOConfig
    from vep_torchrl.rl.ppo import make_pipeline

    torch.manual_seed(0)
    encoder = build_encoder({"class": "ConvEncoder", "embed_dim": 16}, (3, 84, 84))
    make_env = functools.partial(StreetNavEnv, "CMU")
    env = make_pipeline(make_env, 2, encoder, trainable=False, num_frames=4)
    check_env_specs(env)
    assert env.observation_spec["embedding_stack"].shape == (2, 64) and env.observation_spec["odometry"].shape == (2, 2)
    assert "pixels" not in env.observation_spec.keys()
    config = PPOConfig(num_envs=2, frames_per_batch=32, total_frames=32, epochs=1, minibatch=16, extra_keys=["odometry"])
    ppo = PPO(make_env, encoder, config, name="nav:CMU")
    assert ppo.policy_head.net.in_features == 64 + 2
    td = ppo.env(2).reset()
    td["odometry"] = torch.randn(2, 2)  # zero at a reset: make it count
    logits = ppo.actor(td)["logits"]
    head = ppo.policy_head.net
    expected = torch.cat([td["embedding_stack"], td["odometry"]], -1) @ head.weight.T + head.bias
    assert torch.allclose(logits, expected, atol=1e-6)
    with pytest.raises(ValueError, match=r"ppo.extra_keys \['compass'\] are not observed by nav:CMU"):
        PPO(make_env, encoder, PPOConfig(num_envs=2, frames_per_batch=32, extra_keys=["compass"]), name="nav:CMU")


def test_navigation_collection_in_worker_processes(tmp_path):
    from vep_torchrl.collect import collect_street_nav
    from vep_torchrl.data import OfflineDataset

    collect_street_nav(str(tmp_path / "d"), ["SouthShore"], 300, policy={"kind": "route", "length": [1, 120]}, workers=2)
    ds = OfflineDataset.load(tmp_path / "d")
    assert ds.validate() == [] and len(ds) >= 300 and ds.metadata.extra["workers"] == 2
    returns = [float(ds.data["next", "reward"][ds.data["episode"] == e].sum()) for e in ds.data["episode"].unique()]
    assert returns and all(r == 15.0 for r in returns)
