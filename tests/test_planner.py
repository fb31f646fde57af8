"""The planner behaviour policy: it looks ahead in the emulators but leaves the real
trajectory untouched, is seeded, plays far above random, and mixes with other policies."""

import numpy as np
import pytest
import torch

from vep_torchrl.collect import BehaviourPolicy, collect_atari, make_policy, play_episodes
from vep_torchrl.collect import atari as atari_collect
from vep_torchrl.data import OfflineDataset
from vep_torchrl.envs import AtariShooterPlayer


class _Replay(BehaviourPolicy):
    """Plays back recorded actions (one env)."""

    def __init__(self, actions):
        super().__init__(1, np.random.default_rng(0))
        self.actions = iter(actions)

    def act(self, pixels, players=None, playing=None):
        return np.array([next(self.actions)])


def test_the_dataset_holds_the_real_trajectory_as_if_nobody_had_looked_ahead(monkeypatch):
    # sticky actions: the restore must bring back their generator and the previous action too
    settings = {"sticky_actions": 0.25, "max_episode_frames": 240}
    planner = make_policy({"kind": "planner", "horizon": 6}, 1, np.random.default_rng(0))
    taken, searched = [], []
    act, advance = type(planner).act, AtariShooterPlayer.advance

    def recording(self, pixels, players=None, playing=None):
        taken.extend(act(self, pixels, players, playing).tolist())
        return np.array(taken[-1:])

    def counted(self, action):
        searched.append(action)
        return advance(self, action)

    monkeypatch.setattr(type(planner), "act", recording)
    monkeypatch.setattr(AtariShooterPlayer, "advance", counted)
    planned = next(play_episodes("DemonAttack", 1, {"kind": "planner", "horizon": 6}, 5, **settings))
    assert len(searched) >= 6 * len(taken)  # it did look ahead: each action at least one step, at every step
    monkeypatch.setattr(atari_collect, "make_policy", lambda *args, **kwargs: _Replay(taken))
    replayed = next(play_episodes("DemonAttack", 1, {"kind": "random"}, 5, **settings))  # the same seed: the same players
    assert torch.equal(planned[0], replayed[0]) and torch.equal(planned[1], replayed[1])
    assert planned[2] == replayed[2] and torch.equal(planned[3]["state"], replayed[3]["state"])


def test_the_planner_is_seeded_and_breaks_ties_with_its_generator():
    spec = {"kind": "planner", "horizon": 4}
    a, b = (next(play_episodes("Phoenix", 1, spec, 1, max_episode_frames=100)) for _ in range(2))
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]) and torch.equal(a[3]["state"], b[3]["state"])
    player = AtariShooterPlayer("Phoenix", 0)
    player.reset()  # no reward within reach of the first steps: every action ties

    def choices(seed):  # act leaves the player where it was, so each call decides from the same state
        planner = make_policy(spec, 1, np.random.default_rng(seed))
        return [int(planner.act(None, [player])[0]) for _ in range(12)]

    first = choices(0)
    assert choices(0) == first and choices(1) != first and len(set(first)) > 2


def test_the_planner_outscores_random_play():
    def mean_return(spec, games):  # the first 100 agent steps of DemonAttack games (its shooting pays at once)
        return float(np.mean([next(play_episodes("DemonAttack", 1, spec, [seed, 7], max_episode_frames=400))[1].sum()
                              for seed in range(games)]))

    planned, random = mean_return({"kind": "planner", "horizon": 8}, 3), mean_return({"kind": "random"}, 12)
    assert planned > 1.5 * random, (planned, random)  # measured: 23.3 against 12.5


class _Untouchable:
    """A player that fails the test if anyone looks ahead in it."""

    def clone(self):
        raise AssertionError("looked ahead in an env the planner does not play")


def test_a_mixture_plans_only_the_episodes_of_its_planner_and_epsilon_skips_the_search():
    players = [_Untouchable()] * 4
    spec = {"kind": "mixture", "components": [{"kind": "planner"}, {"kind": "random"}], "weights": [0, 1]}
    never = make_policy(spec, 4, np.random.default_rng(0))
    never.begin(np.ones(4, dtype=bool))
    assert never.act(None, players).shape == (4,)
    always = make_policy({**spec, "weights": [1, 0]}, 4, np.random.default_rng(0))
    always.begin(np.ones(4, dtype=bool))
    with pytest.raises(AssertionError, match="looked ahead"):
        always.act(None, players)
    explore = make_policy({"kind": "planner", "epsilon": 1.0}, 4000, np.random.default_rng(0))
    counts = np.bincount(explore.act(None, [_Untouchable()] * 4000), minlength=6)
    assert counts.min() > 550  # uniform over the six actions, without any search


@pytest.mark.parametrize(("spec", "message"), [
    ({"kind": "planner", "horizon": 0}, r"a planner's horizon is a whole number of agent steps from 1 to 10,000 \(e.g. horizon: 12; each action costs "
                                         r"horizon x rollouts emulator steps\), got 0"),
    ({"kind": "planner", "rollouts": 1.5}, r"a planner's rollouts is a whole number .* got 1.5"),
    ({"kind": "planner", "epsilon": 2}, r"a planner's epsilon is a probability in \[0, 1\] \(e.g. epsilon: 0.1\), got 2"),
    ({"kind": "planner", "depth": 3}, r"bad behaviour policy .*\{kind: planner, horizon: 12, rollouts: 1, epsilon: 0.0\}"),
])
def test_bad_planner_specs_say_how_to_fix_them(spec, message):
    with pytest.raises(ValueError, match=message):
        make_policy(spec, 1, np.random.default_rng(0))


def test_a_spec_checks_without_players_but_acting_needs_them():
    planner = make_policy({"kind": "planner", "horizon": 3, "rollouts": 2, "epsilon": 0.1}, 1, np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"pass the envs' players to act\(\)"):
        planner.act(None)


def test_a_mixture_with_a_planner_collects_in_worker_processes(tmp_path):
    spec = {"kind": "mixture", "components": [{"kind": "planner", "horizon": 3}, {"kind": "random"}], "weights": [1, 1]}
    collect_atari(str(tmp_path / "d"), ["Phoenix"], 150, policy=spec, num_envs=2, workers=2, max_episode_frames=200)
    ds = OfflineDataset.load(tmp_path / "d")
    assert ds.validate() == [] and len(ds) >= 150
    assert ds.data["state"].dtype == torch.uint8 and ds.data["state"].shape == (len(ds), 128)
