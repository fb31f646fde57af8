"""PPO on top of an encoder, from TorchRL parts (docs/design.md, The frozen encoder in env pipelines; paper Sec. IV-C).

With a frozen encoder (the paper's setting) the env pipeline embeds every frame with
:class:`FrozenEncoder` and stacks the last four embeddings into ``"embedding_stack"``:
rollouts carry embeddings, not pixels, and the PPO epochs only train the small policy and
value heads. With a trainable encoder (the end-to-end baseline) the pipeline stacks the
last four *frames* into ``"pixels_stack"`` and the actor and critic share the encoder,
which embeds each frame and concatenates the four embeddings: the same function of the
same frames, with gradients. Without an encoder (``encoder=None``) the heads read the
``extra_keys`` observations alone: state-based policies such as the ant's go-to-target
waypoint follower. ``Collector`` (or ``MultiSyncCollector`` with worker processes) gathers
rollouts, ``GAE`` computes advantages, ``ClipPPOLoss`` trains.

On a GPU (``device``) the envs step on the CPU; the frozen encoder embeds their frames on
the GPU inside the env pipeline, the policy acts there (the collector moves each step's
data) and the rollouts are stored there for the updates. ``amp`` runs the updates' forward
passes under autocast (a ``GradScaler`` for float16, saved with the learner).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterator

import torch
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import Categorical
from torchrl.envs import (
    CatFrames,
    Compose,
    EnvBase,
    ExcludeTransform,
    ExplorationType,
    ObservationNorm,
    RewardSum,
    SerialEnv,
    TransformedEnv,
)
from torchrl.envs.utils import set_exploration_type
from torchrl.modules import ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from torchrl.weight_update import SharedMemWeightSyncScheme

from ..data.schema import PIXELS
from ..devices import autocast, grad_scaler
from ..transforms import encoder_transforms
from ..transforms.frozen_encoder import check_frame_shape
from .ppo_config import PPOConfig

__all__ = ["PPO", "ConcatHead", "FrameStackEncoder", "GaussianHead", "PPOConfig", "make_pipeline", "serial_envs", "train_ppo"]

EnvFactory = Callable[[int], EnvBase]  # num_envs -> a batch of that many envs


class FrameStackEncoder(nn.Module):
    """Embed each of ``num_frames`` stacked frames (``[..., F*C, H, W]``) and concatenate the
    embeddings (``[..., F*D]``, oldest first: the layout ``CatFrames`` gives embeddings).

    The end-to-end baseline's encoder: :class:`PPO` with ``trainable_encoder=True`` wraps
    its encoder in one, so that the heads read the same embedding stack as through a
    frozen encoder, with gradients.

    Args:
        encoder: an image encoder, ``[..., C, H, W] -> [..., D]``.
        num_frames: the frames ``F`` of each stack.

    Examples:
        >>> import torch
        >>> from vep_torchrl import ConvEncoder, FrameStackEncoder
        >>> _ = torch.manual_seed(0)
        >>> encoder = ConvEncoder(1, 36, 8)
        >>> stack = FrameStackEncoder(encoder, num_frames=4)
        >>> frames = torch.randint(0, 256, (5, 4, 36, 36), dtype=torch.uint8)  # 5 stacks of 4 gray frames
        >>> z = stack(frames)
        >>> z.shape
        torch.Size([5, 32])
        >>> torch.allclose(z[:, 8:16], encoder(frames[:, 1:2]))  # the second frame's embedding
        True
        >>> sequences = torch.randint(0, 256, (2, 6, 4, 36, 36), dtype=torch.uint8)  # [envs, time, F*C, H, W]
        >>> torch.allclose(stack.embed_sequences(sequences), stack(sequences), atol=1e-6)
        True
    """

    def __init__(self, encoder: nn.Module, num_frames: int):
        super().__init__()
        self.encoder, self.num_frames = encoder, int(num_frames)

    def forward(self, stack: torch.Tensor) -> torch.Tensor:
        *lead, fc, h, w = stack.shape
        return self.encoder(stack.reshape(*lead, self.num_frames, fc // self.num_frames, h, w)).flatten(-2)

    def embed_sequences(self, stack: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` of sequences ``[..., L, F*C, H, W]`` (the last batch dimension is
        time, as in the minibatches of :attr:`PPOConfig.sequence_length`), each distinct
        frame of a sequence embedded once: a stacked frame that is, byte for byte, the newest
        frame of an earlier step of its sequence reuses that step's embedding. Consecutive
        stacks share ``F - 1`` frames, so ``L`` steps cost about ``L + F - 1`` encoder passes
        instead of ``F * L``. The output and its gradients are :meth:`forward`'s (the encoder
        maps each frame alone, with no batch statistics), only cheaper."""
        *lead, fc, h, w = stack.shape
        if len(lead) < 2 or self.num_frames == 1:
            return self(stack)
        return self._along_time(stack.reshape(*lead, self.num_frames, fc // self.num_frames, h, w)).flatten(-2)

    def _along_time(self, frames: torch.Tensor) -> torch.Tensor:
        """``[..., L, F, C, H, W]`` -> ``[..., L, F, D]``, each distinct frame of a sequence embedded once."""
        *outer, length, count = frames.shape[:-3]
        x = frames.reshape(-1, length, count, *frames.shape[-3:])
        n = x.shape[0]
        newest = self.encoder(x[:, :, -1]).reshape(n * length, -1)
        # per stacked frame, its row of a table: the newest frames' embeddings, then the frames embedded anew
        index = torch.arange(n * length, device=x.device).reshape(n, length, 1).repeat(1, 1, count)
        anew = torch.zeros(n, length, count, dtype=torch.bool, device=x.device)
        for k in range(count - 1):
            # stacked frame k was the newest frame `count - 1 - k` steps earlier; fewer after a
            # reset, which pads the stack with the episode's first frame
            found = torch.zeros(n, length, dtype=torch.bool, device=x.device)
            for back in range(count - 1 - k, -1, -1):
                if back >= length:
                    continue
                same = torch.zeros(n, length, dtype=torch.bool, device=x.device)
                same[:, back:] = (x[:, back:, k] == x[:, : length - back, -1]).flatten(2).all(-1)
                same &= ~found
                index[:, :, k] -= back * same
                found |= same
            anew[:, :, k] = ~found
        rows = anew.nonzero(as_tuple=True)
        table = newest
        if rows[0].numel():
            index[rows] = n * length + torch.arange(rows[0].numel(), device=x.device)
            table = torch.cat([newest, self.encoder(x[rows]).reshape(rows[0].numel(), -1)])
        return table[index].reshape(*outer, length, count, -1)


def serial_envs(make_one: Callable[[], EnvBase], num_envs: int) -> EnvBase:
    """A batch of ``num_envs`` single envs in this process (for envs that do not batch
    themselves); use as ``functools.partial(serial_envs, make_one)``.

    Args:
        make_one: builds one env (batch size ``[]``).
        num_envs: how many.

    Returns:
        A TorchRL ``SerialEnv`` of batch size ``[num_envs]``: the ``make_env`` that
        :class:`PPO` and :func:`make_pipeline` take.

    Examples:
        >>> import functools
        >>> from vep_torchrl import ToyClimbEnv
        >>> from vep_torchrl.rl import serial_envs
        >>> make_env = functools.partial(serial_envs, functools.partial(ToyClimbEnv, 0, size=36))
        >>> env = make_env(2)
        >>> env.batch_size, env.observation_spec["pixels"].shape, env.observation_spec["pixels"].dtype
        (torch.Size([2]), torch.Size([2, 1, 36, 36]), torch.uint8)
        >>> env.rollout(3)["next", "reward"].shape
        torch.Size([2, 3, 1])
        >>> env.close()
    """
    return SerialEnv(num_envs, make_one)


def make_pipeline(
    make_env: EnvFactory, num_envs: int, encoder: nn.Module | None, trainable: bool, num_frames: int, frame_stack: int = 1,
    device: torch.device | str | None = None, norm: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> TransformedEnv:
    """``make_env(num_envs)`` seen through the encoder: ``"embedding_stack"`` when frozen,
    ``"pixels_stack"`` when trainable, the env's own observations without an encoder
    (``None``); always an ``"episode_return"`` (the env's own, for envs that report
    unclipped returns, else a ``RewardSum`` of the training reward). ``frame_stack > 1``
    stacks that many observations on channels into each encoder input. A frozen encoder
    runs on ``device`` (None: where it is); ``norm``, a frozen encoder's ``(loc, scale)``,
    standardises its embedding stack (TorchRL's ``ObservationNorm``: ``(z - loc) / scale``).

    Args:
        make_env: ``num_envs -> EnvBase`` of batch size ``[num_envs]`` observing ``"pixels"``.
        num_envs: the envs of the batch.
        encoder: the image encoder, or ``None``.
        trainable: stack frames for an encoder trained with the heads (``"pixels_stack"``)
            instead of embedding them with a frozen one (``"embedding_stack"``).
        num_frames: the embeddings (or frames) stacked.
        frame_stack: observations stacked on channels into each encoder input.
        device: where a frozen encoder runs.
        norm: ``(loc, scale)`` of a frozen encoder's embedding stack, or ``None``.

    Returns:
        The ``TransformedEnv``.

    Examples:
        >>> import functools
        >>> import torch
        >>> from vep_torchrl import ConvEncoder, ToyClimbEnv
        >>> from vep_torchrl.rl import make_pipeline, serial_envs
        >>> make_env = functools.partial(serial_envs, functools.partial(ToyClimbEnv, 0, size=36))
        >>> _ = torch.manual_seed(0)
        >>> encoder = ConvEncoder(1, 36, 8)
        >>> frozen = make_pipeline(make_env, 2, encoder, trainable=False, num_frames=4)
        >>> rollout = frozen.rollout(3)
        >>> rollout["next", "embedding_stack"].shape, rollout["next", "episode_return"].shape
        (torch.Size([2, 3, 32]), torch.Size([2, 3, 1]))
        >>> "pixels" in rollout.keys()  # rollouts carry embeddings, not frames
        False
        >>> e2e = make_pipeline(make_env, 2, encoder, trainable=True, num_frames=4)
        >>> e2e.observation_spec["pixels_stack"].shape, e2e.observation_spec["pixels_stack"].dtype
        (torch.Size([2, 4, 36, 36]), torch.uint8)
    """
    env = make_env(num_envs)
    if encoder is None:
        transform = Compose()
    elif trainable:
        transform = Compose(
            CatFrames(N=num_frames * frame_stack, dim=-3, in_keys=[PIXELS], out_keys=["pixels_stack"]),
            ExcludeTransform(PIXELS),
        )
    elif frame_stack > 1:
        transform = Compose(
            CatFrames(N=frame_stack, dim=-3, in_keys=[PIXELS], out_keys=["frames"]),
            ExcludeTransform(PIXELS),
            encoder_transforms(encoder, num_frames=num_frames, in_key="frames", device=device),
        )
    else:
        transform = encoder_transforms(encoder, num_frames=num_frames, device=device)
    if norm is not None and encoder is not None and not trainable:
        transform.append(ObservationNorm(loc=norm[0], scale=norm[1], in_keys=["embedding_stack"], standard_normal=True))
    env = TransformedEnv(env, transform)
    if trainable:
        shape = env.observation_spec["pixels_stack"].shape
        check_frame_shape(encoder, (*shape[:-3], shape[-3] // num_frames, *shape[-2:]), PIXELS)
    if "episode_return" not in env.observation_spec.keys():
        env.append_transform(RewardSum(in_keys=env.reward_keys, out_keys=["episode_return"]))
    return env


class ConcatHead(nn.Module):
    """A head over its inputs concatenated on the last dimension (the embedding stack,
    then any extra observations such as the odometry)."""

    def __init__(self, in_dim: int, out_dim: int, hidden: int):
        super().__init__()
        if hidden <= 0:
            self.net: nn.Module = nn.Linear(in_dim, out_dim)
        else:
            self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, out_dim))

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.net(inputs[0] if len(inputs) == 1 else torch.cat(inputs, dim=-1))


class GaussianHead(ConcatHead):
    """A :class:`ConcatHead` giving the ``loc`` and positive ``scale`` of a Gaussian over
    ``action_dim`` continuous actions (squashed into the action bounds by ``TanhNormal``)."""

    def __init__(self, in_dim: int, action_dim: int, hidden: int):
        super().__init__(in_dim, 2 * action_dim, hidden)
        self.split = NormalParamExtractor()

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.split(super().forward(*inputs))


class PPO:
    """A PPO learner over ``make_env`` envs seen through ``encoder``.

    Args:
        make_env: ``num_envs -> EnvBase`` with batch size ``[num_envs]`` (picklable when
            ``collector_workers > 0``).
        encoder: an image encoder (uint8 ``[..., C, H, W]`` -> ``[..., D]``), or None: the
            heads then read only ``config.extra_keys`` (a state-based policy).
        config: :class:`PPOConfig`.
        trainable_encoder: train the encoder with the heads (end to end) instead of
            freezing it.
        name: the env's name in error messages.
        device: where the encoder, the heads and the updates compute (the envs step on
            the CPU); ``vep_torchrl.devices.resolve_device`` reads a ``device`` key.
        amp: the autocast dtype of the updates (``None``: full precision;
            ``vep_torchrl.devices.resolve_amp`` reads an ``amp`` key).

    :meth:`train` collects rollouts and updates (GAE, then ``ClipPPOLoss``),
    :meth:`evaluate` plays whole episodes; ``state_dict`` holds the heads, the optimiser,
    the encoder and the counters.

    Examples:
        >>> import functools
        >>> import torch
        >>> from vep_torchrl import PPO, ConvEncoder, PPOConfig, ToyClimbEnv
        >>> from vep_torchrl.rl import serial_envs
        >>> make_env = functools.partial(serial_envs, functools.partial(ToyClimbEnv, 0, size=36, track=4,
        ...                                                             max_steps=8))
        >>> _ = torch.manual_seed(0)
        >>> encoder = ConvEncoder(1, 36, 8)  # frozen at its random initialisation
        >>> config = PPOConfig(num_envs=2, frames_per_batch=32, total_frames=32, epochs=1, minibatch=16,
        ...                    lr=1e-3)
        >>> ppo = PPO(make_env, encoder, config, name="toy:0")
        >>> ppo.policy_head.net  # a linear policy on the stack of 4 embeddings of 8
        Linear(in_features=32, out_features=2, bias=True)
        >>> ppo.train(32)
        >>> ppo.frames, ppo.updates  # one batch, two minibatches of 16
        (32, 2)
        >>> result = ppo.evaluate(2, max_steps=8)
        >>> result["episodes"], result["unfinished"], len(result["returns"])
        (2, 0, 2)
    """

    def __init__(self, make_env: EnvFactory, encoder: nn.Module | None, config: PPOConfig, *, trainable_encoder: bool = False,
                 name: str = "env", device: torch.device | str = "cpu", amp: torch.dtype | None = None):
        config.validate()
        if encoder is None and (trainable_encoder or not config.extra_keys):
            raise ValueError("without an encoder the heads read only ppo.extra_keys: name the observations to act on "
                             "(e.g. ppo.extra_keys=[observation]) and do not ask to train an encoder.")
        self.device, self.amp = torch.device(device), amp
        if self.device.type != "cpu" and config.collector_workers:
            raise ValueError(f"ppo.collector_workers={config.collector_workers} acts in worker processes on the CPU, and the "
                             f"device is {self.device}: use ppo.collector_workers=0 (the envs step in this process, the policy "
                             "acts on the device), or device=cpu.")
        self.config, self.name, self.trainable = config, name, bool(trainable_encoder)
        self.encoder = encoder
        torch.manual_seed(config.seed)
        self._pipeline = functools.partial(
            make_pipeline, make_env, encoder=encoder, trainable=self.trainable, num_frames=config.num_frames,
            frame_stack=config.frame_stack, device=None if self.trainable else self.device,
        )
        probe = self._pipeline(1)
        action_spec = probe.full_action_spec["action"]
        self.continuous = not isinstance(action_spec, Categorical)
        common: list[TensorDictModule] = []
        if self.trainable:
            encoder.train().requires_grad_(True)
            stack = FrameStackEncoder(encoder, config.num_frames)
            with torch.no_grad():
                in_dim = int(stack(probe.observation_spec["pixels_stack"].zero()).shape[-1])
            common = [TensorDictModule(stack, ["pixels_stack"], ["embedding_stack"])]
        elif encoder is None:
            in_dim = 0
        else:
            in_dim = int(probe.observation_spec["embedding_stack"].shape[-1])
        observed = list(probe.observation_spec.keys(True, True))
        missing = [k for k in config.extra_keys if k not in observed]
        if missing:
            probe.close(raise_if_closed=False)
            raise ValueError(f"ppo.extra_keys {missing} are not observed by {name}; its observations: {observed}.")
        in_dim += sum(int(probe.observation_spec[k].shape[-1]) for k in config.extra_keys)
        probe.close(raise_if_closed=False)
        inputs = [*([] if encoder is None else ["embedding_stack"]), *config.extra_keys]
        if self.continuous:  # a Gaussian squashed into the action bounds (ant maze)
            self.policy_head: nn.Module = GaussianHead(in_dim, int(action_spec.shape[-1]), config.hidden)
            params, distribution = ["loc", "scale"], TanhNormal
            dist_kwargs = {"low": action_spec.space.low[0], "high": action_spec.space.high[0]}
        else:
            self.policy_head = ConcatHead(in_dim, int(action_spec.space.n), config.hidden)
            params, distribution, dist_kwargs = ["logits"], torch.distributions.Categorical, {}
        self.value_head = ConcatHead(in_dim, 1, config.hidden)
        # on the device before the loss is built: ClipPPOLoss keeps its own view of the parameters
        self.policy_head.to(self.device)
        self.value_head.to(self.device)
        if self.trainable:
            encoder.to(self.device)
        if self.continuous:  # the action bounds, where the distribution is built
            dist_kwargs = {k: v.to(self.device) for k, v in dist_kwargs.items()}
        policy = TensorDictModule(self.policy_head, inputs, params)
        value = ValueOperator(self.value_head, in_keys=inputs)

        def actor(module: TensorDictModule) -> ProbabilisticActor:
            return ProbabilisticActor(module, in_keys=params, spec=action_spec.clone().to(self.device),
                                      distribution_class=distribution, distribution_kwargs=dist_kwargs, return_log_prob=True)

        # acting (collector, evaluation) and GAE embed the frames themselves
        self.actor = actor(TensorDictSequential(*common, policy))
        self.critic = TensorDictSequential(*common, value)
        # GAE and the loss read the embedding stacks that each update computes (GAE's once per
        # batch, each frame once; the loss's once per minibatch): a trainable encoder then runs
        # one pass for both heads, not one per head (the same gradients, half the cost)
        self._stack = stack if self.trainable else None
        self.advantage = GAE(gamma=config.gamma, lmbda=config.lmbda, value_network=value if common else self.critic,
                             average_gae=True)
        self.loss = ClipPPOLoss(
            actor(policy) if common else self.actor,
            value if common else self.critic,
            clip_epsilon=config.clip_epsilon,
            entropy_coeff=config.entropy_coeff,
            critic_coeff=config.critic_coeff,
            clip_value=config.clip_value,
        )
        self._params = [*self.loss.parameters(), *(encoder.parameters() if self.trainable else ())]
        self.optimizer = torch.optim.Adam(self._params, lr=config.lr)
        self.scaler = grad_scaler(self.device, self.amp)
        self.frames = 0
        self.updates = 0
        self.episode_returns: list[tuple[int, float]] = []  # (frames when it ended, return)
        self.norm: tuple[torch.Tensor, torch.Tensor] | None = None
        if config.embedding_norm and encoder is not None and not self.trainable:
            self._set_norm(self._embedding_stats(config.embedding_norm))

    def _embedding_stats(self, steps: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-dimension mean and standard deviation of the embedding stack over ``steps``
        agent steps of uniformly random actions in this env (its own seed): the frozen
        encoder's scale, whatever it is, before any learning. Standardising by them is an
        affine map of the heads' input, so the heads (linear layers) can express the same
        policies as without it: it conditions the optimisation only (a random encoder's
        embeddings vary by ~0.003 from frame to frame, far too little for Adam to move a
        linear policy within a CPU budget)."""
        env = self._pipeline(self.config.num_envs)
        try:
            env.set_seed(self.config.seed + 2)  # neither the training nor the evaluation envs' seeds
            with torch.no_grad():
                stack = env.rollout(max(1, steps // self.config.num_envs), break_when_any_done=False)["embedding_stack"]
        finally:
            env.close(raise_if_closed=False)
        flat = stack.reshape(-1, stack.shape[-1]).double()
        return flat.mean(0).float(), flat.std(0).clamp_min(1e-8).float()

    def _set_norm(self, norm: tuple[torch.Tensor, torch.Tensor]) -> None:
        self.norm = norm
        self._pipeline = functools.partial(self._pipeline, norm=norm)

    # -- state --------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            # the encoder too, frozen or not: a saved agent acts without its pretraining run
            "encoder": None if self.encoder is None else self.encoder.state_dict(),
            "policy_head": self.policy_head.state_dict(),
            "value_head": self.value_head.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scaler": self.scaler.state_dict(),
            "frames": self.frames,
            "updates": self.updates,
            "episode_returns": torch.tensor(self.episode_returns, dtype=torch.float64).reshape(-1, 2),
            # the embedding stack's standardisation, so that a resumed or loaded agent sees what it learned on
            "embedding_norm": None if self.norm is None else torch.stack(self.norm),
        }

    def load_state_dict(self, state: dict) -> None:
        if self.encoder is not None:
            self.encoder.load_state_dict(state["encoder"])
        self.policy_head.load_state_dict(state["policy_head"])
        self.value_head.load_state_dict(state["value_head"])
        self.optimizer.load_state_dict(state["optimizer"])
        if state.get("scaler"):  # checkpoints from before amp, and of runs without fp16, hold none
            self.scaler.load_state_dict(state["scaler"])
        self.frames, self.updates = int(state["frames"]), int(state["updates"])
        self.episode_returns = [(int(f), float(r)) for f, r in state["episode_returns"].tolist()]
        if state.get("embedding_norm") is not None:
            self._set_norm((state["embedding_norm"][0], state["embedding_norm"][1]))

    # -- collection and updates -----------------------------------------------------------
    def env(self, num_envs: int | None = None) -> TransformedEnv:
        """A fresh pipeline of ``num_envs`` envs (default ``config.num_envs``)."""
        return self._pipeline(num_envs or self.config.num_envs)

    def _collector(self, frames: int):
        cfg = self.config
        common = dict(frames_per_batch=cfg.frames_per_batch, total_frames=frames, auto_register_policy_transforms=False)
        if cfg.collector_workers == 0:
            env = self.env()
            env.set_seed(cfg.seed + self.frames)
            # the envs step on the CPU, the policy acts on the device, the rollouts are kept there for the updates
            return Collector(env, self.actor, env_device="cpu", policy_device=self.device, storing_device=self.device, **common)
        per_worker = functools.partial(self._pipeline, cfg.num_envs // cfg.collector_workers)
        collector = MultiSyncCollector(
            [per_worker] * cfg.collector_workers,
            self.actor,
            cat_results="stack",
            # workers act with the weights of the last update_policy_weights_(), never with a
            # mix of two optimiser steps
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
            **common,
        )
        try:
            collector.set_seed(cfg.seed + self.frames)  # the workers reset their envs here
        except BaseException:
            _shutdown(collector)  # or its worker processes outlive the error
            raise
        return collector

    def batches(self, frames: int) -> Iterator[TensorDictBase]:
        """Rollout batches ``[num_envs, frames_per_batch / num_envs]`` until ``frames`` more
        frames have been collected; the policy the collector runs follows every update.
        A failure in an env (when starting or stepping) is re-raised naming the env and
        the frame count."""
        collector = None
        try:
            collector = self._collector(frames)
            it = iter(collector)
            while True:
                data = next(it)
                self.frames += data.numel()
                yield data
                collector.update_policy_weights_()
        except StopIteration:
            return
        except Exception as err:
            raise RuntimeError(
                f"collecting rollouts from {self.name} ({self.config.num_envs} envs, "
                f"{self.config.collector_workers or 'no'} worker processes) failed after "
                f"{self.frames} frames: {type(err).__name__}: {err}"
            ) from err
        finally:
            if collector is not None:
                _shutdown(collector)

    def update(self, data: TensorDictBase) -> dict[str, float]:
        """GAE, then ``epochs`` passes of shuffled minibatches of ClipPPOLoss."""
        cfg = self.config
        with torch.no_grad():
            if self._stack is not None:
                for key in ((), ("next",)):
                    data.set((*key, "embedding_stack"), self._stack.embed_sequences(data[(*key, "pixels_stack")]))
            self.advantage(data)
        flat = data.reshape(-1)
        # minibatches of single steps, or of whole sequences of one env's consecutive steps
        length = cfg.sequence_length or 1
        units = flat.reshape(-1, length) if cfg.sequence_length else flat
        per_batch = max(1, cfg.minibatch // length)
        sums: dict[str, float] = {}
        for _ in range(cfg.epochs):
            order = torch.randperm(units.shape[0])
            for start in range(0, units.shape[0], per_batch):
                batch = units[order[start : start + per_batch]]
                with autocast(self.device, self.amp):
                    if self._stack is not None:  # one encoder pass for both heads (and each frame of a sequence once)
                        batch.set("embedding_stack", self._stack.embed_sequences(batch["pixels_stack"]))
                    out = self.loss(batch.reshape(-1))
                total = (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).float()
                if not torch.isfinite(total):
                    raise FloatingPointError(f"the PPO loss is {float(total)} after {self.frames} frames; lower ppo.lr.")
                self.optimizer.zero_grad(set_to_none=True)
                self.scaler.scale(total).backward()  # as is unless amp is float16
                self.scaler.unscale_(self.optimizer)  # the clip reads true gradients
                nn.utils.clip_grad_norm_(self._params, cfg.max_grad_norm)
                self.scaler.step(self.optimizer)
                self.scaler.update()
                self.updates += 1
                for key in ("loss_objective", "loss_critic", "loss_entropy", "entropy", "clip_fraction", "kl_approx"):
                    if key in out.keys():
                        sums[key] = sums.get(key, 0.0) + float(out[key].detach())
        steps = cfg.epochs * math.ceil(units.shape[0] / per_batch)
        return {key: value / steps for key, value in sums.items()}

    def train(self, frames: int, *, on_batch: Callable[[dict], None] | None = None) -> None:
        """Collect and learn from ``frames`` more frames. After each update ``on_batch``
        gets ``{"frames", "mean_return"`` (last 20 episodes) and the mean losses ``}``."""
        for data in self.batches(frames):
            done = _game_over(data["next"]).squeeze(-1)
            self.episode_returns += [(self.frames, r) for r in data["next", "episode_return"][done].reshape(-1).tolist()]
            losses = self.update(data)
            if on_batch is not None:
                recent = [r for _, r in self.episode_returns[-20:]]
                on_batch({"frames": self.frames, "mean_return": sum(recent) / len(recent) if recent else math.nan, **losses})

    @torch.no_grad()
    def evaluate(self, episodes: int, *, deterministic: bool = True, max_steps: int = 27_000, seed: int | None = None) -> dict:
        """One episode in each of ``episodes`` envs run side by side; the mean of their
        ``"episode_return"`` (unclipped game scores for Atari). Episodes still running after
        ``max_steps`` count with their return so far and are reported as ``unfinished``."""
        env = self.env(episodes)
        env.set_seed(self.config.seed + 1 if seed is None else seed)  # not the training envs' seeds
        returns = torch.zeros(episodes)
        finished = torch.zeros(episodes, dtype=torch.bool)
        mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
        try:
            td = env.reset()
            with set_exploration_type(mode):
                for _ in range(max_steps):
                    td, nxt = env.step_and_maybe_reset(self.actor(td.to(self.device)).to(env.device or "cpu"))
                    current = td["next", "episode_return"].reshape(episodes)
                    done = _game_over(td["next"]).reshape(episodes) & ~finished
                    returns[done] = current[done]
                    finished |= done
                    if bool(finished.all()):
                        break
                    td = nxt
                returns[~finished] = current[~finished]
        finally:
            env.close(raise_if_closed=False)
        return {
            "episodes": episodes,
            "mean_return": float(returns.mean()) if episodes else math.nan,
            "returns": returns.tolist(),
            "unfinished": int((~finished).sum()),
            "deterministic": deterministic,
        }


def _game_over(step: TensorDictBase) -> torch.Tensor:
    """Where an episode's score is final: ``"game_over"`` for envs whose training episodes
    end at each lost life (Atari's ``episodic_life``), else ``"done"``."""
    return step["game_over"] if "game_over" in step.keys() else step["done"]


def _shutdown(collector) -> None:
    collector.shutdown()  # closes the envs too
    # docs/reference.md, TorchRL 0.15 notes: MultiSyncCollector hangs at exit until its schemes are shut down
    for scheme in (getattr(collector, "_weight_sync_schemes", None) or {}).values():
        shutdown = getattr(scheme, "shutdown", None)
        if shutdown is not None:
            shutdown()


def train_ppo(
    make_env: EnvFactory,
    encoder: nn.Module,
    config: PPOConfig,
    *,
    trainable_encoder: bool = False,
    on_batch: Callable[[dict], None] | None = None,
) -> PPO:
    """Train PPO for ``config.total_frames`` frames and return the learner (its
    ``episode_returns`` hold ``(frames, return)`` for every finished episode).

    Args:
        make_env: ``num_envs -> EnvBase`` of batch size ``[num_envs]``.
        encoder: the image encoder (frozen unless ``trainable_encoder``), or ``None`` for
            heads on ``config.extra_keys``.
        config: :class:`PPOConfig`.
        trainable_encoder: train the encoder with the heads (end to end).
        on_batch: called after each update with ``{"frames", "mean_return"`` (last 20
            episodes) and the mean losses ``}``.

    Returns:
        The trained :class:`PPO`.

    Examples:
        >>> import functools
        >>> import torch
        >>> from vep_torchrl import ConvEncoder, PPOConfig, ToyClimbEnv
        >>> from vep_torchrl.rl import serial_envs, train_ppo
        >>> make_env = functools.partial(serial_envs, functools.partial(ToyClimbEnv, 0, size=36, track=4,
        ...                                                             max_steps=8))
        >>> _ = torch.manual_seed(0)
        >>> config = PPOConfig(num_envs=2, frames_per_batch=32, total_frames=64, epochs=1, minibatch=16,
        ...                    lr=1e-3)
        >>> logs = []
        >>> ppo = train_ppo(make_env, ConvEncoder(1, 36, 8), config, on_batch=logs.append)
        >>> ppo.frames, len(logs), logs[-1]["frames"]
        (64, 2, 64)
        >>> sorted(logs[-1])
        ['clip_fraction', 'entropy', 'frames', 'kl_approx', 'loss_critic', 'loss_entropy', 'loss_objective',
         'mean_return']
        >>> len(ppo.episode_returns) >= 8  # episodes of at most 8 steps, 32 steps per env
        True
    """
    ppo = PPO(make_env, encoder, config, trainable_encoder=trainable_encoder)
    ppo.train(config.total_frames, on_batch=on_batch)
    return ppo
