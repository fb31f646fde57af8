"""``import vep_torchrl`` registers every ``vep/*`` gymnasium id, lazily: no MuJoCo, no
dm_control, and an import that costs no more than TorchRL's own."""

import json
import os
import subprocess
import sys

import gymnasium as gym

from vep_torchrl.envs.registration import GYM_FAMILIES, gym_ids, register_envs, register_family


def _python(code: str, timeout: float = 300) -> str:
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout.strip().splitlines()[-1]


def test_import_registers_every_id_without_importing_the_simulators():
    out = json.loads(_python(
        "import json, sys\n"
        "import vep_torchrl\n"
        "heavy = [m for m in ('mujoco', 'dm_control', 'labmaze', 'ale_py') if m in sys.modules]\n"
        "import gymnasium as gym\n"
        "print(json.dumps({'heavy': heavy, 'ids': sorted(k for k in gym.registry if k.startswith('vep/'))}))\n"
    ))
    assert out["heavy"] == []
    assert out["ids"] == sorted(gym_ids()) and len(out["ids"]) == 13


def test_gym_make_works_after_importing_only_the_package():
    out = json.loads(_python(
        "import json\n"
        "import vep_torchrl  # nothing else of the package\n"
        "import gymnasium as gym\n"
        "shapes = {}\n"
        "for env_id in ('vep/AntMaze-medium7x7a-v0', 'vep/StreetNav-WallStreet-v0'):\n"
        "    env = gym.make(env_id)\n"
        "    obs, _ = env.reset(seed=0)\n"
        "    env.step(env.action_space.sample())\n"
        "    shapes[env_id] = {k: list(v.shape) for k, v in obs.items()}\n"
        "    env.close()\n"
        "print(json.dumps(shapes))\n"
    ))
    assert out["vep/AntMaze-medium7x7a-v0"] == {"state": [33], "pixels": [64, 64, 9]}
    assert out["vep/StreetNav-WallStreet-v0"] == {"pixels": [84, 84, 3], "odometry": [2]}


def test_import_costs_at_most_a_fifth_more_than_torchrl():
    """Best of several fresh interpreters each (the machine is shared): the package's
    import against TorchRL's alone."""
    timer = "import time; t = time.perf_counter(); import {}; print(time.perf_counter() - t)"
    best = {"torchrl": float("inf"), "vep_torchrl": float("inf")}
    for _ in range(3):
        for module in best:  # interleaved, so that a busy spell hits both
            best[module] = min(best[module], float(_python(timer.format(module))))
    assert best["vep_torchrl"] <= 1.2 * best["torchrl"], best


def test_listed_names_are_the_modules_names():
    from vep_torchrl.envs.ant_maze import MAZES, AntMazeGymEnv
    from vep_torchrl.envs.street_nav import CITY_STYLES, StreetNavGymEnv

    assert GYM_FAMILIES["AntMaze"].names == tuple(MAZES)
    assert GYM_FAMILIES["StreetNav"].names == tuple(CITY_STYLES)
    for family, cls in (("AntMaze", AntMazeGymEnv), ("StreetNav", StreetNavGymEnv)):
        spec = GYM_FAMILIES[family]
        module, _, name = spec.entry_point.partition(":")
        assert getattr(sys.modules[module], name) is cls
        env_id = f"vep/{family}-{spec.names[0]}-v0"
        assert gym.spec(env_id).entry_point == spec.entry_point
        assert gym.spec(env_id).kwargs == {spec.argument: spec.names[0]}


def test_registering_again_keeps_the_ids():
    before = {k: gym.spec(k).entry_point for k in gym_ids()}
    assert register_envs() == gym_ids()
    # the env modules register their own families on import, by class: the lazy ids stay
    from vep_torchrl.envs.street_nav import StreetNavGymEnv

    assert register_family(StreetNavGymEnv, "StreetNav", ["WallStreet"], "city") == ["vep/StreetNav-WallStreet-v0"]
    assert {k: gym.spec(k).entry_point for k in gym_ids()} == before
    assert gym_ids("AntMaze")[0] == "vep/AntMaze-empty7x7-v0"
