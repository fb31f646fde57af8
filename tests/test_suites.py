"""The benchmark-suite registry: the built-in suites, and a user's own suite registered
from outside the package running through collect, pretrain, train and report."""

import functools
import json

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, SerialEnv

from vep_torchrl.cli import main
from vep_torchrl.collect import collect_tasks
from vep_torchrl.rl import TrainConfig
from vep_torchrl.suite import Suite, get_suite, register_suite, suite_names


class Lamp(EnvBase):
    """A user's env: a lamp whose brightness is the distance to the goal; action 1 steps
    towards it (reward 1 on arrival), 0 away."""

    def __init__(self, room: int = 0, *, length: int = 6, size: int = 36, device=None):
        super().__init__(device=device, batch_size=torch.Size([]))
        self.room, self.length, self.size = room, length, size
        self.observation_spec = Composite(pixels=Bounded(0, 255, shape=(1, size, size), dtype=torch.uint8))
        self.action_spec = Categorical(2, shape=())
        self.reward_spec = Unbounded(shape=(1,))
        flag = Categorical(2, shape=(1,), dtype=torch.bool)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone())
        self._at, self._steps = 0, 0

    def _frame(self) -> torch.Tensor:
        level = int(255 * self._at / self.length) // (self.room + 1)
        return torch.full((1, self.size, self.size), level, dtype=torch.uint8)

    def _reset(self, td=None):
        self._at, self._steps = 0, 0
        return TensorDict({"pixels": self._frame(), **self._flags(False, False)}, [])

    def _flags(self, terminated: bool, truncated: bool) -> dict:
        t, u = torch.tensor([terminated]), torch.tensor([truncated])
        return {"done": t | u, "terminated": t, "truncated": u}

    def _step(self, td):
        self._at = max(0, self._at + (1 if int(td["action"]) == 1 else -1))
        self._steps += 1
        arrived = self._at >= self.length
        return TensorDict({"pixels": self._frame(), "reward": torch.tensor([float(arrived)]),
                           **self._flags(arrived, self._steps >= 4 * self.length and not arrived)}, [])

    def _set_seed(self, seed):
        return seed


def _lamp_episodes(task: str, policy: dict, env_kwargs: dict, seed):
    """Episodes of a random walker leaning towards the goal, forever."""
    rng = np.random.default_rng(seed)
    env = Lamp(int(task[-1]), **env_kwargs)
    while True:
        td, frames, rewards = env.reset(), [], []
        while True:
            frames.append(td["pixels"])
            td = env.step(td.set("action", torch.tensor(int(rng.random() < policy.get("lean", 0.7)))))["next"]
            rewards.append(float(td["reward"]))
            if bool(td["done"]):
                break
        yield torch.stack(frames), torch.tensor(rewards), bool(td["terminated"])


def collect_lamps(path, tasks, frames_per_task, *, policy=None, env_kwargs=None, workers=1, chunk_frames=1000, seed=0, resume=False):
    return collect_tasks(path, list(tasks), frames_per_task, _lamp_episodes, env="Lamp", benchmark="lamps",
                         policy=policy or {"lean": 0.7}, env_kwargs=env_kwargs or {}, workers=workers,
                         chunk_frames=chunk_frames, seed=seed, resume=resume)


def _lamp_name(name: str) -> str:
    if name not in ("room0", "room1", "room2"):
        raise ValueError(f"unknown room {name!r}; the lamps suite has room0, room1, room2.")
    return name


LAMPS = Suite(
    name="lamps",
    description="a user's lamp rooms",
    tasks=("room0", "room1", "room2"),
    task_name=_lamp_name,
    make_env=lambda task, env_kwargs, encoder: functools.partial(SerialEnv, create_env_fn=functools.partial(Lamp, int(task[-1]), **env_kwargs)),
    env_classes=lambda: [Lamp],
    env_skip=frozenset({"room"}),
    ppo_defaults={"num_envs": 2, "frames_per_batch": 64, "total_frames": 128, "minibatch": 32, "epochs": 1},
    collect=collect_lamps,
    collect_defaults={"frames_per_task": 200, "policy": {"lean": 0.7}},
    held_out_keys=("policy",),
    default_tasks=("room0", "room1"),
)


@pytest.fixture
def lamps():
    suite = register_suite(LAMPS, replace=True)
    yield suite


def test_the_built_in_suites_are_registered_with_their_collectors():
    names = suite_names()
    assert {"atari", "nav", "ant", "antgoto", "toy"} <= set(names)
    for name in ("atari", "nav", "ant"):
        suite = get_suite(name)
        assert suite.collect is not None and suite.collect_arguments()[:1] == ["frames_per_task"]
        assert "frames_per_task" in suite.collect_defaults and all(suite.task_name(t) for t in suite.default_tasks)
    assert get_suite("toy").collect is None
    assert get_suite("atari").task_name("space_invaders") == "SpaceInvaders"
    with pytest.raises(ValueError, match=r"unknown benchmark suite 'nope'; known: \['ant', 'antgoto', 'atari'"):
        get_suite("nope")


def test_the_ant_suites_list_the_env_packages_mazes():
    from vep_torchrl.envs.ant_maze import MAZES

    assert get_suite("ant").task_names() == list(MAZES) == get_suite("antgoto").task_names()


def test_registering_a_second_suite_of_a_name_needs_replace(lamps):
    with pytest.raises(ValueError, match="already registered; pass replace=True"):
        register_suite(Suite(**{**LAMPS.__dict__, "description": "another"}))
    with pytest.raises(TypeError, match="register_suite takes a Suite"):
        register_suite("lamps")


def test_train_config_reads_the_suite(lamps):
    config = TrainConfig.from_dict({**TrainConfig().to_dict(), "env": "lamps:room1", "env_kwargs": {"length": 4}})
    assert config.ppo_config().frames_per_batch == 64 and config.env_config() == {"length": 4}
    with pytest.raises(ValueError, match=r"unknown env_kwargs \['colour'\] for lamps envs; known: \['length', 'size'\]"):
        TrainConfig.from_dict({**TrainConfig().to_dict(), "env": "lamps:room1", "env_kwargs": {"colour": 1}})
    with pytest.raises(ValueError, match="unknown room 'room9'"):
        TrainConfig.from_dict({**TrainConfig().to_dict(), "env": "lamps:room9"})
    with pytest.raises(ValueError, match=r"unknown env 'moon:1'; give <suite>:<task> with a suite of .*lamps \(a user's lamp rooms"):
        TrainConfig.from_dict({**TrainConfig().to_dict(), "env": "moon:1"})


def test_a_users_suite_runs_collect_pretrain_train_and_report_without_touching_the_package(lamps, tmp_path, capsys):
    assert main(["collect", str(tmp_path / "data"), "--benchmark", "lamps", "--frames", "120", "--chunk-frames", "60"]) == 0
    assert "room0" in capsys.readouterr().out
    assert main(["collect", str(tmp_path / "x"), "--benchmark", "lamps", "--envs", "2"]) == 2
    assert "--envs is not a setting of the lamps collector" in capsys.readouterr().err
    run = tmp_path / "exp"
    args = [
        "experiment", f"run_dir={run}", "benchmark=lamps", "train_games=[room0, room1]", "test_games=[room2]",
        "methods=[vep, random]", "seeds=[0]", "collect={frames_per_task: 150, chunk_frames: 80}",
        "pretrain={steps: 4, batch_size: 8, checkpoint_every: 2, log_every: 2, encoder: {class: ConvEncoder, image_size: 36}}",
        "train={eval_episodes: 1, eval_max_steps: 30}", "diagnostics={frames_per_game: 60, frames_per_task: 30}",
        "values={gamma: 0.9}",
    ]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "[collect] room0, room1" in out and "| vep |" in out and "| random |" in out
    report = json.loads((run / "report" / "report.json").read_text())
    assert report["methods"] == ["vep", "random"] and {c["game"] for c in report["cells"].values()} == {"room2"}
    metrics = json.loads((run / "train" / "vep" / "room2" / "seed_0" / "metrics.json").read_text())
    assert metrics["env"] == "lamps:room2" and metrics["frames"] == 128
