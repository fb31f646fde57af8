"""PPO through a frozen or an end-to-end encoder, and ``vep train``: learning, the two
policy-input layouts agreeing, multi-process collection, failures, evaluation, resume."""

import functools
import json

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from vep_torchrl.cli import main
from vep_torchrl.envs import ToyClimbEnv
from vep_torchrl.models import ConvEncoder, save_encoder
from vep_torchrl.rl import FrameStackEncoder, PPOConfig, make_pipeline, serial_envs, train_ppo
from vep_torchrl.rl.ppo import PPO

# track 8 in 12 steps: a random policy needs >= 10 ups out of 12 (p ~ 2%); "always up" wins
TOY = functools.partial(serial_envs, functools.partial(ToyClimbEnv, 0, size=36, track=8, max_steps=12))
FAST = dict(num_envs=4, frames_per_batch=512, epochs=4, minibatch=128, lr=1e-3, clip_value=None, seed=0)


def test_ppo_with_a_frozen_encoder_learns_to_climb():
    torch.manual_seed(0)
    encoder = ConvEncoder(1, 36, 16)  # frozen at its random initialisation
    before = [p.clone() for p in encoder.parameters()]
    ppo = train_ppo(TOY, encoder, PPOConfig(total_frames=12_288, **FAST))
    returns = [r for _, r in ppo.episode_returns]
    first, last = returns[:40], returns[-40:]
    assert sum(first) / len(first) < 0.2
    assert sum(last) / len(last) >= 0.9
    assert all(torch.equal(a, b) for a, b in zip(before, encoder.parameters(), strict=True))  # stayed frozen
    assert ppo.frames == 12_288
    greedy = ppo.evaluate(6)
    assert greedy["episodes"] == 6 and greedy["unfinished"] == 0 and greedy["mean_return"] == 1.0


def test_frozen_and_end_to_end_pipelines_feed_the_heads_the_same_embedding_stack():
    torch.manual_seed(0)
    encoder = ConvEncoder(1, 36, 16).eval()
    frozen = make_pipeline(TOY, 3, encoder, trainable=False, num_frames=4)
    e2e = make_pipeline(TOY, 3, encoder, trainable=True, num_frames=4)
    check_env_specs(frozen)
    check_env_specs(e2e)
    assert "pixels" not in e2e.observation_spec.keys() and e2e.observation_spec["pixels_stack"].shape == (3, 4, 36, 36)
    actions = torch.randint(0, 2, (30, 3))
    stacks = []
    for env in (frozen, e2e):
        td, out = env.reset(), []
        for a in actions:
            td["action"] = a
            td, td_next = env.step_and_maybe_reset(td)
            out.append(td["next"].clone())
            td = td_next
        stacks.append(torch.stack(out))
    with torch.no_grad():
        recomputed = FrameStackEncoder(encoder, 4)(stacks[1]["pixels_stack"])
    torch.testing.assert_close(recomputed, stacks[0]["embedding_stack"])
    assert torch.equal(stacks[0]["episode_return"], stacks[1]["episode_return"])


def test_end_to_end_trains_the_encoder_and_multisync_collection_matches_the_frame_budget():
    torch.manual_seed(0)
    encoder = ConvEncoder(1, 36, 16)
    before = [p.clone() for p in encoder.parameters()]
    ppo = train_ppo(TOY, encoder, PPOConfig(total_frames=1024, **{**FAST, "collector_workers": 2}), trainable_encoder=True)
    assert ppo.frames == 1024 and ppo.updates == 2 * 4 * 4
    assert not all(torch.equal(a, b) for a, b in zip(before, encoder.parameters(), strict=True))


def _e2e_rollout(steps: int = 30, envs: int = 3) -> torch.Tensor:
    """``[envs, steps, 4, 36, 36]`` frame stacks of the e2e pipeline, episodes of 12 steps (resets inside)."""
    env = make_pipeline(TOY, envs, ConvEncoder(1, 36, 16), trainable=True, num_frames=4)
    td, out = env.reset(), []
    for a in torch.randint(0, 2, (steps, envs), generator=torch.Generator().manual_seed(0)):
        td["action"] = a
        td, td_next = env.step_and_maybe_reset(td)
        out.append(td["pixels_stack"].clone())
        td = td_next
    return torch.stack(out, 1)


class _Counting(ConvEncoder):
    def forward(self, x):
        self.frames = getattr(self, "frames", 0) + x[..., 0, 0, 0].numel()
        return super().forward(x)


def test_embedding_sequences_gives_every_frames_embedding_and_gradient_from_fewer_passes():
    torch.manual_seed(0)
    stacks = _e2e_rollout()
    encoder = _Counting(1, 36, 16)
    stack = FrameStackEncoder(encoder, 4)
    weights = torch.randn(3, 30, 64)
    grads = []
    for embed in (stack, stack.embed_sequences):
        encoder.zero_grad()
        encoder.frames = 0
        out = embed(stacks)
        (out * weights).sum().backward()
        grads.append((out.detach(), [p.grad.clone() for p in encoder.parameters()], encoder.frames))
    (plain, plain_grads, plain_frames), (seq, seq_grads, seq_frames) = grads
    torch.testing.assert_close(seq, plain)
    for a, b in zip(seq_grads, plain_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    assert plain_frames == 3 * 30 * 4
    # the rollout starts at a reset and resets pad the stack with the episode's first frame:
    # every stacked frame is the newest frame of a step of its sequence, embedded once
    assert seq_frames == 3 * 30
    encoder.frames = 0
    # sequences that begin inside episodes: also their first 3 stacks' older frames (3 + 2 + 1),
    # but for those that happen to equal a frame already embedded (the toy's frames repeat)
    torch.testing.assert_close(stack.embed_sequences(stacks[:, 5:]), plain[:, 5:])
    assert 3 * 25 < encoder.frames <= 3 * 25 + 3 * 6
    with torch.no_grad():  # one step (no time dimension): the plain forward
        torch.testing.assert_close(stack.embed_sequences(stacks[:, 0]), stack(stacks[:, 0]))


def test_the_shared_encoder_pass_gives_the_gradients_of_one_pass_per_head():
    from torchrl.objectives import ClipPPOLoss

    torch.manual_seed(0)
    encoder = ConvEncoder(1, 36, 16)
    ppo = PPO(TOY, encoder, PPOConfig(**FAST), trainable_encoder=True)
    data = next(ppo.batches(512))
    with torch.no_grad():
        ppo.advantage(data.set("embedding_stack", ppo._stack(data["pixels_stack"]))
                      .set(("next", "embedding_stack"), ppo._stack(data["next", "pixels_stack"])))
    batch = data.reshape(-1)[:64].exclude("embedding_stack", ("next", "embedding_stack"))
    reference = ClipPPOLoss(ppo.actor, ppo.critic, clip_epsilon=0.1, entropy_coeff=0.01, critic_coeff=0.5, clip_value=None)
    grads = []
    for run in (lambda b: reference(b), lambda b: ppo.loss(b.set("embedding_stack", ppo._stack(b["pixels_stack"])))):
        for p in ppo._params:
            p.grad = None
        out = run(batch.clone())
        (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
        grads.append([p.grad.clone() for p in ppo._params])
    assert any(p is q for p in ppo._params for q in encoder.parameters())
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_end_to_end_trains_on_sequences():
    torch.manual_seed(0)
    encoder = ConvEncoder(1, 36, 16)
    before = [p.clone() for p in encoder.parameters()]
    ppo = train_ppo(TOY, encoder, PPOConfig(total_frames=1024, sequence_length=16, **FAST), trainable_encoder=True)
    # 512 frames a batch: 32 sequences of 16 steps, 8 per minibatch of 128 frames
    assert ppo.frames == 1024 and ppo.updates == 2 * 4 * 4
    assert not all(torch.equal(a, b) for a, b in zip(before, encoder.parameters(), strict=True))


def test_embedding_norm_standardises_the_frozen_stack_and_travels_with_the_agent():
    torch.manual_seed(0)
    encoder = ConvEncoder(1, 36, 16).eval()
    ppo = PPO(TOY, encoder, PPOConfig(**FAST, embedding_norm=256))
    loc, scale = ppo.norm
    assert loc.shape == scale.shape == (4 * 16,) and bool((scale > 0).all())
    actions = torch.randint(0, 2, (20, 4), generator=torch.Generator().manual_seed(1))
    stacks = []
    for env in (make_pipeline(TOY, 4, encoder, trainable=False, num_frames=4), ppo.env()):
        env.set_seed(3)
        td, out = env.reset(), []
        for a in actions:
            td["action"] = a
            td, td_next = env.step_and_maybe_reset(td)
            out.append(td["next", "embedding_stack"].clone())
            td = td_next
        stacks.append(torch.stack(out))
    torch.testing.assert_close(stacks[1], (stacks[0] - loc) / scale)
    # over random play, the standardised stack is centred and of unit spread (the statistics' own kind of data)
    flat = stacks[1].reshape(-1, 64)
    assert float(flat.mean(0).abs().mean()) < 0.5 and 0.5 < float(flat.std(0).mean()) < 1.5
    # a learner without the setting, loaded from this one's state, sees the same stack
    loaded = PPO(TOY, encoder, PPOConfig(**FAST))
    assert loaded.norm is None
    loaded.load_state_dict(ppo.state_dict())
    assert all(torch.equal(a, b) for a, b in zip(loaded.norm, ppo.norm, strict=True))
    # an end-to-end encoder learns its own scale: the setting leaves it alone
    assert PPO(TOY, ConvEncoder(1, 36, 16), PPOConfig(**FAST, embedding_norm=256), trainable_encoder=True).norm is None
    with pytest.raises(ValueError, match=r"ppo.embedding_norm must be an integer >= 0 \(0: no standardisation\), got -1"):
        PPOConfig(embedding_norm=-1).validate()


class _BrokenToy(ToyClimbEnv):
    def _step(self, tensordict):
        self.calls = getattr(self, "calls", 0) + 1
        if self.calls > 40:
            raise OSError("emulator crashed")
        return super()._step(tensordict)


def test_a_failing_env_is_reported_with_the_env_and_the_frame_count():
    make_env = functools.partial(serial_envs, functools.partial(_BrokenToy, 0, size=36))
    ppo = PPO(make_env, ConvEncoder(1, 36, 16), PPOConfig(num_envs=2, frames_per_batch=32, total_frames=256), name="toy:broken")
    with pytest.raises(RuntimeError, match=r"collecting rollouts from toy:broken \(2 envs, no worker processes\) failed after 64 frames: OSError: emulator crashed"):
        ppo.train(256)


def test_ppo_config_errors():
    with pytest.raises(ValueError, match=r"ppo.frames_per_batch \(100\) must be a multiple of ppo.num_envs \(8\)"):
        PPOConfig(frames_per_batch=100).validate()
    with pytest.raises(ValueError, match=r"ppo.collector_workers must be 0 or divide ppo.num_envs \(8\), got 3"):
        PPOConfig(collector_workers=3).validate()
    with pytest.raises(ValueError, match=r"ppo.sequence_length must be 0 or divide both the steps per env of a batch "
                       r"\(ppo.frames_per_batch / ppo.num_envs = 512\) and ppo.minibatch \(512\), got 100"):
        PPOConfig(sequence_length=100).validate()
    with pytest.raises(ValueError, match=r"ppo.minibatch \(100\), got 8"):
        PPOConfig(minibatch=100, sequence_length=8).validate()
    with pytest.raises(ValueError, match="takes frames of shape"):
        PPO(TOY, ConvEncoder(1, 84, 16), PPOConfig(**FAST), trainable_encoder=True)


def _train(tmp_path, *extra):
    return main(["train", "env=toy:2", f"run_dir={tmp_path / 'run'}", "ppo.frames_per_batch=256", "eval_episodes=2", *extra])


def test_vep_train_writes_config_metrics_curve_logs_and_checkpoints(tmp_path, capsys):
    torch.manual_seed(0)
    checkpoint = save_encoder(ConvEncoder(1, 36, 16), tmp_path / "enc")
    assert _train(tmp_path, f"encoder={checkpoint}", "ppo.total_frames=1024", "eval_every=512", "checkpoint_every=512") == 0
    run = tmp_path / "run"
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["frames"] == 1024 and [c["frames"] for c in metrics["curve"]] == [256, 512, 768, 1024]
    assert [e["frames"] for e in metrics["evaluations"]] == [512, 1024] and metrics["evaluation"]["episodes"] == 2
    assert all(r in (0.0, 1.0) for _, r in metrics["episode_returns"])  # the toy reward: 1 at the goal
    assert {"loss_objective", "loss_critic", "frames_per_s"} <= set(metrics["curve"][0])
    config = json.loads((run / "config.json").read_text())
    assert config["config"]["ppo"] == {"frames_per_batch": 256, "total_frames": 1024}
    assert config["resolved"]["ppo"]["lr"] == 1e-3 and config["resolved"]["env_kwargs"] == {"track": 8, "max_steps": 12, "size": 36}
    assert "torch" in config["versions"]
    assert (run / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["step_00000512", "step_00001024"]
    evaluated = (run / "logs" / "scalars" / "eval" / "mean_return.csv").read_text().splitlines()
    assert [int(line.split(",")[0]) for line in evaluated] == [512, 1024]
    assert len((run / "logs" / "scalars" / "train" / "loss_critic.csv").read_text().splitlines()) == 4
    assert "evaluation over 2 episodes" in capsys.readouterr().out


def test_vep_train_resume_continues_the_learner_and_the_curve(tmp_path):
    assert _train(tmp_path, "encoder=e2e", "ppo.total_frames=512", "eval_episodes=0") == 0
    first = json.loads((tmp_path / "run" / "metrics.json").read_text())
    state = torch.load(tmp_path / "run" / "checkpoints" / "step_00000512" / "state.pt", weights_only=True)
    assert _train(tmp_path, "encoder=e2e", "ppo.total_frames=1024", "eval_episodes=0", "--resume") == 0
    resumed = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert [c["frames"] for c in resumed["curve"]] == [256, 512, 768, 1024]
    assert resumed["curve"][:2] == first["curve"] and resumed["episode_returns"][: len(first["episode_returns"])] == first["episode_returns"]
    later = torch.load(tmp_path / "run" / "checkpoints" / "step_00001024" / "state.pt", weights_only=True)
    assert later["ppo"]["updates"] == 2 * state["ppo"]["updates"]


def test_vep_train_resume_refuses_a_changed_run(tmp_path, capsys):
    assert _train(tmp_path, "encoder=random", "ppo.total_frames=256", "eval_episodes=0") == 0
    assert _train(tmp_path, "encoder=random", "ppo.total_frames=512", "ppo.lr=0.01", "--resume") == 2
    assert "--resume: ppo settings ['lr'] differ" in capsys.readouterr().err
    assert _train(tmp_path, "encoder=random", "ppo.total_frames=512", "amp=bf16", "--resume") == 2
    assert f"--resume: amp was 'off' in {tmp_path / 'run' / 'checkpoints' / 'step_00000256'}, now 'bf16'." in capsys.readouterr().err
    assert main(["train", "env=toy:2", f"run_dir={tmp_path / 'empty'}", "--resume"]) == 2
    assert f"--resume: {tmp_path / 'empty'} holds no train run to continue; drop --resume to start one." in capsys.readouterr().err


@pytest.mark.parametrize(
    "overrides, message",
    [
        (["env=atari:Pong"], "'Pong' is not in the Atari shooter suite; the games are AirRaid, Carnival"),
        (["env=gym:CartPole"], "unknown env 'gym:CartPole'; give <suite>:<task> with a suite of"),
        (["ppo.learning_rate=0.1"], "unknown ppo setting(s) ['learning_rate']"),
        (["env=toy:1", "env_kwargs.speed=2"], "unknown env_kwargs ['speed'] for toy envs"),
        (["env=toy:1", "eval_every=-1"], "eval_every must be an integer >= 0"),
    ],
)
def test_vep_train_errors_write_nothing(tmp_path, capsys, overrides, message):
    assert main(["train", *overrides, f"run_dir={tmp_path / 'r'}"]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


def test_vep_train_names_an_encoder_that_does_not_fit_the_frames(tmp_path, capsys):
    checkpoint = save_encoder(ConvEncoder(1, 36, 16), tmp_path / "enc36")
    assert main(["train", "env=atari:Phoenix", f"encoder={checkpoint}", f"run_dir={tmp_path / 'r'}"]) == 2
    assert "the encoder takes frames of shape (1, 36, 36) but the env's 'pixels' are (1, 84, 84)" in capsys.readouterr().err


def test_vep_train_on_an_atari_shooter_smoke(tmp_path):
    run = tmp_path / "atari"
    code = main(["train", "env=atari:Phoenix", "encoder=random", f"run_dir={run}", "ppo.num_envs=2", "ppo.frames_per_batch=128",
                 "ppo.total_frames=256", "ppo.collector_workers=0", "eval_episodes=2", "eval_max_steps=40"])
    assert code == 0
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["frames"] == 256 and len(metrics["curve"]) == 2
    assert metrics["evaluation"]["episodes"] == 2 and metrics["evaluation"]["unfinished"] == 2  # 40 steps end no game
    config = json.loads((run / "config.json").read_text())
    assert config["resolved"]["env_kwargs"] == {"reward_clipping": True}
