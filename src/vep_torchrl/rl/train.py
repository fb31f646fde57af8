"""``vep train``: PPO on one env through a pretrained (frozen), random (frozen) or
end-to-end (trainable) encoder, or on state observations alone (``encoder=none``), writing a
run directory.

    RUN/config.json        the full config, the env's resolved arguments and package versions
    RUN/metrics.json       the learning curve (frames, mean return of the last 20 episodes,
                           losses, frames/s), every evaluation, every episode return
    RUN/curve.png          the learning curve, with the evaluations
    RUN/logs/              CSV (or TensorBoard) scalars
    RUN/checkpoints/       step_XXXXXXXX/state.pt: heads, optimiser, (e2e) encoder, counters

``--resume`` continues from the newest checkpoint: the learner, its optimiser, the curve
and the frame count are restored exactly; the envs start new episodes (emulator states are
not saved), so a resumed run is a faithful continuation, not a bitwise replay.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from ..config import YamlConfig
from ..config_checks import MAX_COUNT, MAX_SEED, MAX_WIDTH, check_at_most, check_number, check_threads
from ..data.schema import PIXELS, package_versions, write_json_atomic
from ..devices import (
    check_amp,
    check_device,
    cuda_rng_state,
    resolve_amp,
    resolve_device,
    restore_cuda_rng_state,
)
from ..files import read_json, read_text_bounded
from ..models import build_encoder, load_encoder
from ..models.encoders import encoder_parameters
from ..plugins import check_plugins_unchanged, plugin_records
from ..runs import (
    COMPLETE,
    check_logger,
    check_memory,
    checkpoint_contents,
    checkpoint_dir,
    close_logger,
    complete_checkpoints,
    finish_checkpoint,
    forget_unstarted,
    load_state,
    make_logger,
    open_run_dir,
    save_state,
)
from ..suite import Suite, get_suite, suite_names
from .ppo import PPO, PPOConfig

__all__ = ["TrainConfig", "load_trained", "run_training"]

@dataclass
class TrainConfig(YamlConfig):
    """A PPO run.

    ``env`` is ``<suite>:<task>``: ``atari:<Game>``, ``nav:<City>``, ``ant:<maze>``,
    ``antgoto:<maze>``, ``toy:<task>`` or a suite of your own (:func:`~vep_torchrl.suite.register_suite`).
    ``env_kwargs`` and ``ppo`` override the suite's defaults (``Suite.env_defaults``,
    ``Suite.ppo_defaults``), which override :class:`PPOConfig`'s; the env's arguments are
    those of the suite's env classes (``Suite.env_classes``). ``encoder`` is a checkpoint
    folder (frozen), ``random`` (frozen at a random initialisation), ``e2e`` (trained with
    the policy; these two build ``encoder_arch``) or ``none`` (no encoder: the heads read
    ``ppo.extra_keys``). ``eval_every`` and ``checkpoint_every`` count frames (0: at the end
    only). Evaluation samples actions, as in training, unless ``eval_deterministic``
    (greedy policies can stall in Atari games).

    Args:
        plugins, env, encoder, encoder_arch, run_dir, seed, ppo, env_kwargs, eval_every,
        eval_episodes, eval_deterministic, eval_max_steps, checkpoint_every,
        keep_checkpoints, logger, threads, device, amp: the fields below, each documented
        where it is declared (``vep train --help`` lists them with their defaults).

    ``ppo_config()`` and ``env_config()`` resolve the run's :class:`PPOConfig` and env
    arguments over the suite's defaults; :func:`run_training` runs the config.

    Examples:
        >>> from vep_torchrl import TrainConfig
        >>> config = TrainConfig.load(None, ["env=toy:1", "encoder=e2e", "ppo.total_frames=2048"])
        >>> config.env_family(), config.suite().name
        (('toy', '1'), 'toy')
        >>> ppo = config.ppo_config()  # the toy suite's defaults, then the overrides
        >>> ppo.total_frames, ppo.num_envs, ppo.frames_per_batch, ppo.lr
        (2048, 4, 512, 0.001)
        >>> config.env_config()
        {'track': 8, 'max_steps': 12}
        >>> TrainConfig.from_dict({"env": "toy:x"})
        Traceback (most recent call last):
        ...
        ValueError: toy tasks are numbers (toy:0, toy:1, ...), got 'x'.
        >>> TrainConfig.from_dict({"env": "toy:0", "ppo": {"total_frame": 2048}})
        Traceback (most recent call last):
        ...
        ValueError: unknown ppo setting(s) ['total_frame']; known: [...].
    """

    #: modules (or .py files) imported first, which register suites and encoders (docs/extending.md)
    plugins: list[str] = field(default_factory=list)
    #: <suite>:<task>: atari:<Game>, nav:<City>, ant:<maze>, antgoto:<maze>, toy:<n> or a registered suite's
    env: str = "atari:Phoenix"
    #: a checkpoint folder (frozen), random (frozen), e2e (trained with the policy) or none (heads on ppo.extra_keys)
    encoder: str = "random"
    #: the encoder that random and e2e build
    encoder_arch: dict[str, Any] = field(default_factory=lambda: {"class": "ConvEncoder", "embed_dim": 64})
    #: the run folder: new or empty, or this run with --resume
    run_dir: str = "runs/train"
    #: seeds the envs, the weights and PPO
    seed: int = 0
    #: PPOConfig settings over the suite's defaults (e.g. ppo.total_frames, ppo.lr)
    ppo: dict[str, Any] = field(default_factory=dict)
    #: the env's arguments over the suite's defaults
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    #: frames between evaluations (0: at the end only)
    eval_every: int = 0
    #: episodes per evaluation (0: none)
    eval_episodes: int = 8
    #: greedy actions in evaluation (default: sampled, as in training)
    eval_deterministic: bool = False
    #: steps after which an evaluation episode counts as unfinished
    eval_max_steps: int = 27_000
    #: frames between checkpoints (0: at the end only)
    checkpoint_every: int = 0
    #: complete checkpoints kept (the newest)
    keep_checkpoints: int = 2
    #: csv, tensorboard, wandb, mlflow or none (docs/devices.md, Trackers)
    logger: str = "csv"
    #: torch threads (null: torch's default)
    threads: int | None = None
    #: auto (CUDA when present, else cpu), cpu, cuda, cuda:N or mps: the encoder's forward, the heads, the updates
    device: str = "auto"
    #: mixed precision of the PPO updates: off, bf16 (bfloat16 autocast) or fp16 (float16 with a gradient scaler, CUDA only)
    amp: str | bool = "off"  # YAML reads a bare off as false: the same

    def validate(self) -> None:
        known = {f.name for f in dataclasses.fields(PPOConfig)}
        unknown = sorted(set(self.ppo) - known)
        if unknown:
            raise ValueError(f"unknown ppo setting(s) {unknown}; known: {sorted(known)}.")
        for name in ("eval_every", "eval_episodes", "checkpoint_every"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 0:
                raise ValueError(f"{name} must be an integer >= 0, got {getattr(self, name)!r}.")
        for name in ("eval_max_steps", "keep_checkpoints"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}.")
        for name, high in (("eval_every", 10**12), ("eval_episodes", 10**6), ("checkpoint_every", 10**12),
                           ("eval_max_steps", MAX_COUNT), ("keep_checkpoints", 1000)):
            check_at_most(name, getattr(self, name), high)
        check_number("seed", self.seed, low=0, high=MAX_SEED, integer=True)
        check_threads("threads", self.threads)
        embed_dim = self.encoder_arch.get("embed_dim")
        check_number("encoder_arch.embed_dim", embed_dim, low=1, high=MAX_WIDTH, integer=True, null=True)
        check_logger(self.logger)
        check_device(self.device)
        check_amp(self.amp)
        suite, task = self.suite(), self.env_family()[1]
        if not (suite.name == "nav" and "streetlearn" in self.env_kwargs):  # real StreetLearn areas take any name
            suite.task_name(task)  # raises with the suite's tasks
        extra = sorted(set(self.env_kwargs) - suite.env_arguments())
        if extra:
            raise ValueError(f"unknown env_kwargs {extra} for {suite.name} envs; known: {sorted(suite.env_arguments())}.")
        ppo = self.ppo_config()
        ppo.validate()
        if self.encoder == "none" and not ppo.extra_keys:
            raise ValueError(f"encoder=none trains heads on ppo.extra_keys alone, and {self.env} sets none: "
                             "name the observations to act on (e.g. ppo.extra_keys=[observation]).")
        suite.check_train(task, self.encoder)

    def env_family(self) -> tuple[str, str]:
        """``(suite name, task)`` of ``env``."""
        name, _, task = self.env.partition(":")
        if not task or name not in suite_names():
            raise ValueError(f"unknown env {self.env!r}; give <suite>:<task> with a suite of {_suites_help()}.")
        return name, task

    def suite(self) -> Suite:
        return get_suite(self.env_family()[0])

    def ppo_config(self) -> PPOConfig:
        return PPOConfig(**{**self.suite().ppo_defaults, **self.ppo, "seed": self.seed})

    def env_config(self) -> dict[str, Any]:
        return {**self.suite().env_defaults, **self.env_kwargs}


def _suites_help() -> str:
    return "; ".join(f"{n} ({get_suite(n).description}: {', '.join(get_suite(n).task_names())})" for n in suite_names())


def _build(config: TrainConfig, *, acting_only: bool = False) -> tuple[PPO, dict[str, Any]]:
    """The learner of ``config`` and its env settings; ``acting_only`` (a trained run loaded to
    act, :func:`load_trained`): without the updates' ``amp`` and the collector's worker
    processes, so a run trained with either loads on any device (fp16 on a GPU, then the CPU)."""
    device = resolve_device(config.device)
    amp = None if acting_only else resolve_amp(config.amp, device)
    pretrained = config.encoder not in ("random", "e2e", "none")
    encoder = load_encoder(config.encoder, map_location=device) if pretrained else None
    env_kwargs = config.env_config()
    make_env = config.suite().make_env(config.env_family()[1], env_kwargs, encoder)
    ppo_config = config.ppo_config()
    if device.type != "cpu" and (acting_only or "collector_workers" not in config.ppo):
        # a suite's worker processes spread the policy's CPU work; on a GPU it acts in this
        # process (config.json's resolved settings say so); asked for, workers are refused there
        ppo_config = dataclasses.replace(ppo_config, collector_workers=0)
    if encoder is None and config.encoder != "none":
        probe = make_env(1)
        c, h, w = probe.observation_spec[PIXELS].shape[-3:]
        probe.close(raise_if_closed=False)
        torch.manual_seed(config.seed)
        # the encoder sees frame_stack observations stacked on channels
        shape = (c * ppo_config.frame_stack, h, w)
        params = encoder_parameters(config.encoder_arch, shape, source=config.env)  # before anything is allocated
        check_memory(16 * params + ppo_config.frames_per_batch * math.prod(shape),
                     f"encoder_arch {config.encoder_arch} ({params:,} parameters, 16 bytes each to train) with "
                     f"ppo.frames_per_batch={ppo_config.frames_per_batch} ({list(shape)} uint8 frames each)",
                     "lower encoder_arch.embed_dim or ppo.frames_per_batch")
        encoder = build_encoder(config.encoder_arch, shape, source=config.env)
    ppo = PPO(make_env, encoder, ppo_config, trainable_encoder=config.encoder == "e2e", name=config.env, device=device, amp=amp)
    return ppo, env_kwargs


def _plot(metrics: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    curve = metrics["curve"]
    ax.plot([c["frames"] for c in curve], [c["mean_return"] for c in curve], label="training (last 20 episodes)")
    evals = metrics["evaluations"]
    if evals:
        ax.plot([e["frames"] for e in evals], [e["mean_return"] for e in evals], "o-", label=f"evaluation ({evals[-1]['episodes']} episodes)")
    ax.set_xlabel("env frames (agent steps)")
    ax.set_ylabel("episode return")
    ax.set_title(f"PPO on {metrics['env']}, encoder {Path(metrics['encoder']).name}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run_training(config: TrainConfig, *, resume: bool = False) -> dict[str, Any]:
    """Train, evaluate and write the run directory; returns what ``metrics.json`` holds.

    The run directory must be new or empty (or, with ``resume``, hold this run); it is
    locked while the run goes; one that fails before its first checkpoint leaves nothing
    behind (:func:`~vep_torchrl.runs.forget_unstarted`).

    Args:
        config: the run's :class:`TrainConfig`.
        resume: continue the run in ``config.run_dir`` from its newest checkpoint.

    Returns:
        The metrics: ``env``, ``encoder``, ``frames``, ``seconds``, the learning ``curve``
        (one entry per update), every evaluation and the last one (``evaluation``), and
        every ``(frames, return)`` of ``episode_returns``.

    Examples:
        >>> import os, tempfile
        >>> from vep_torchrl import TrainConfig
        >>> from vep_torchrl.rl import run_training
        >>> run = os.path.join(tempfile.mkdtemp(), "toy_random")
        >>> config = TrainConfig(env="toy:0", encoder="random",
        ...                      encoder_arch={"class": "ConvEncoder", "embed_dim": 8}, run_dir=run, ppo={"num_envs": 2, "frames_per_batch": 32, "total_frames": 64,
        ...                                        "epochs": 1, "minibatch": 16},
        ...                      eval_episodes=2, logger="none", device="cpu")
        >>> metrics = run_training(config)
        >>> metrics["frames"], len(metrics["curve"]), metrics["evaluation"]["episodes"]
        (64, 2, 2)
        >>> sorted(os.listdir(run))
        ['.lock', 'checkpoints', 'config.json', 'curve.png', 'metrics.json']
    """
    with open_run_dir(config.run_dir, "train", resume=resume) as lock:
        try:
            return _run_training(config, resume)
        except Exception:
            forget_unstarted(lock, "train")
            raise


def _run_training(config: TrainConfig, resume: bool) -> dict[str, Any]:
    if config.threads:
        torch.set_num_threads(config.threads)
    run_dir = Path(config.run_dir)
    ppo, env_kwargs = _build(config)
    total = ppo.config.total_frames
    history: dict[str, Any] = {"curve": [], "evaluations": [], "seconds": 0.0}
    if resume:
        history = _resume(config, ppo)
        if ppo.frames >= total and (run_dir / "metrics.json").exists():
            metrics = _read_json(run_dir / "metrics.json")
            if not (run_dir / "curve.png").exists():  # killed between the two
                _plot(metrics, run_dir / "curve.png")
            return metrics
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(
        run_dir / "config.json",
        {
            "kind": "train",
            "config": config.to_dict(),
            "resolved": {"env_kwargs": env_kwargs, "ppo": dataclasses.asdict(ppo.config)},
            "versions": package_versions(),
            "plugins": plugin_records(config.plugins),
        },
    )
    logger = make_logger(config.logger, run_dir, config.to_dict())
    try:
        bar = tqdm(total=total, initial=ppo.frames, desc=f"ppo {config.env}", unit="frame")
        clock = {"t0": time.perf_counter(), "frames0": ppo.frames, "seconds0": history["seconds"]}
        # a resumed run keeps the uninterrupted run's evaluation frames
        last = {"eval": history["evaluations"][-1]["frames"] if history["evaluations"] else 0, "checkpoint": ppo.frames}

        def evaluate() -> dict:
            result = {"frames": ppo.frames, **ppo.evaluate(config.eval_episodes, deterministic=config.eval_deterministic, max_steps=config.eval_max_steps)}
            history["evaluations"].append(result)
            if logger is not None:
                logger.log_scalar("eval/mean_return", result["mean_return"], step=ppo.frames)
            return result

        def checkpoint() -> None:
            history["seconds"] = clock["seconds0"] + time.perf_counter() - clock["t0"]
            path = checkpoint_dir(run_dir, ppo.frames)
            # the GPU's generator too: the policy samples its actions there (exact resume on the same device)
            state = {"ppo": ppo.state_dict(), "history": history, "config": config.to_dict(), "torch_rng": torch.get_rng_state(),
                     "plugins": plugin_records(config.plugins),
                     "cuda_rng": cuda_rng_state(ppo.device)}
            save_state(state, path / "state.pt")
            finish_checkpoint(path, ppo.frames, config.keep_checkpoints)

        def on_batch(metrics: dict) -> None:
            elapsed = time.perf_counter() - clock["t0"]
            metrics["frames_per_s"] = (ppo.frames - clock["frames0"]) / max(elapsed, 1e-9)
            history["curve"].append(metrics)
            bar.update(ppo.frames - bar.n)
            if not math.isnan(metrics["mean_return"]):
                bar.set_postfix(mean_return=f"{metrics['mean_return']:.3g}", fps=f"{metrics['frames_per_s']:.0f}")
            if logger is not None:
                for key, value in metrics.items():
                    if key != "frames" and not math.isnan(value):
                        logger.log_scalar(f"train/{key}", value, step=ppo.frames)
            if config.eval_every and ppo.frames - last["eval"] >= config.eval_every and ppo.frames < total:
                last["eval"] = ppo.frames
                evaluate()
            if config.checkpoint_every and ppo.frames - last["checkpoint"] >= config.checkpoint_every and ppo.frames < total:
                last["checkpoint"] = ppo.frames
                checkpoint()

        if ppo.frames < total:
            ppo.train(total - ppo.frames, on_batch=on_batch)
        bar.close()
        if config.eval_episodes and (not history["evaluations"] or history["evaluations"][-1]["frames"] != ppo.frames):
            evaluate()
        checkpoint()
        metrics = {
            "env": config.env,
            "encoder": config.encoder,
            "frames": ppo.frames,
            "seconds": history["seconds"],
            "curve": history["curve"],
            "evaluations": history["evaluations"],
            "evaluation": history["evaluations"][-1] if history["evaluations"] else None,
            "episode_returns": ppo.episode_returns,
        }
        write_json_atomic(run_dir / "metrics.json", metrics)
        _plot(metrics, run_dir / "curve.png")
        return metrics
    finally:
        close_logger(logger)


def load_trained(run_dir: str | Path, *, frames: int | None = None, device: str | None = None) -> tuple[PPO, TrainConfig]:
    """The learner of a ``vep train`` run at its checkpoint of ``frames`` frames (None: the
    newest), and the run's config; on ``device`` (a ``device`` key's value; None: the run's
    own), whatever device it trained on.

    Args:
        run_dir: the run folder (:func:`run_training`'s ``config.run_dir``).
        frames: the checkpoint to load, by its frame count (``None``: the newest).
        device: where the learner computes (``None``: the run's own ``device``).

    Returns:
        ``(ppo, config)``: the :class:`PPO` learner with the checkpoint's weights and
        counters, and the run's :class:`TrainConfig`.

    Examples:
        >>> import os, tempfile
        >>> from vep_torchrl import TrainConfig
        >>> from vep_torchrl.rl import load_trained, run_training
        >>> run = os.path.join(tempfile.mkdtemp(), "toy_random")
        >>> _ = run_training(TrainConfig(env="toy:0", encoder="random", run_dir=run, eval_episodes=0,
        ...                              encoder_arch={"class": "ConvEncoder", "embed_dim": 8},
        ...                              ppo={"num_envs": 2, "frames_per_batch": 32, "total_frames": 32,
        ...                                   "epochs": 1, "minibatch": 32},
        ...                              logger="none", device="cpu"))
        >>> ppo, config = load_trained(run)
        >>> ppo.frames, ppo.updates, config.env
        (32, 1, 'toy:0')
        >>> ppo.evaluate(2, max_steps=12)["episodes"]
        2
        >>> load_trained(run, frames=16)
        Traceback (most recent call last):
        ...
        FileNotFoundError: ... has no checkpoint at 16 frames; it keeps [32].
    """
    run_dir = Path(run_dir)
    if not (run_dir / "config.json").exists():
        raise FileNotFoundError(f"{run_dir} is not a vep train run: it has no config.json.")
    saved = _read_json(run_dir / "config.json")["config"]
    # acting logs nothing: a run tracked with W&B or MLflow loads where that package is absent
    config = dataclasses.replace(TrainConfig.from_dict({**saved, "logger": "none"}), logger=saved.get("logger", "csv"))
    if device is not None:
        config = dataclasses.replace(config, device=device)
    found = complete_checkpoints(run_dir)
    if not found:
        raise FileNotFoundError(f"{run_dir} holds no complete checkpoint: train it with checkpoint_every or to its end.")
    if frames is not None:
        kept = {int(read_text_bounded(p / COMPLETE, what="checkpoint marker", max_bytes=4096)): p for p in found}
        if int(frames) not in kept:
            raise FileNotFoundError(f"{run_dir} has no checkpoint at {frames} frames; it keeps {sorted(kept)}.")
        found = [kept[int(frames)]]
    ppo, _ = _build(config, acting_only=True)
    state = load_state(found[-1] / "state.pt")
    with checkpoint_contents(found[-1] / "state.pt"):
        ppo.load_state_dict(state["ppo"])
    return ppo, config


def _read_json(path: Path) -> dict:
    return read_json(path, what="run record")


def _resume(config: TrainConfig, ppo: PPO) -> dict[str, Any]:
    found = complete_checkpoints(config.run_dir)
    if not found:  # killed before its first checkpoint: it starts over
        return {"curve": [], "evaluations": [], "seconds": 0.0}
    state = load_state(found[-1] / "state.pt")
    with checkpoint_contents(found[-1] / "state.pt"):
        saved = TrainConfig.from_dict(state["config"])
    check_plugins_unchanged(state.get("plugins"), config.plugins, f"--resume: {found[-1]}")
    for key in ("env", "encoder", "encoder_arch", "seed"):
        if getattr(saved, key) != getattr(config, key):
            raise ValueError(f"--resume: {key} was {getattr(saved, key)!r} in {found[-1]}, now {getattr(config, key)!r}.")
    if check_amp(saved.amp) != check_amp(config.amp):  # the device may change, the precision may not
        raise ValueError(f"--resume: amp was {check_amp(saved.amp)!r} in {found[-1]}, now {check_amp(config.amp)!r}.")
    if saved.env_config() != config.env_config():
        raise ValueError(f"--resume: env_kwargs were {saved.env_config()} in {found[-1]}, now {config.env_config()}.")
    before, now = dataclasses.asdict(saved.ppo_config()), dataclasses.asdict(config.ppo_config())
    changed = sorted(k for k in now if k != "total_frames" and before[k] != now[k])
    if changed:
        raise ValueError(f"--resume: ppo settings {changed} differ from {found[-1]}; only ppo.total_frames may change.")
    with checkpoint_contents(found[-1] / "state.pt"):
        ppo.load_state_dict(state["ppo"])
        torch.set_rng_state(state["torch_rng"])
        restore_cuda_rng_state(state.get("cuda_rng"), ppo.device)  # checkpoints from before it hold none
        return state["history"]
