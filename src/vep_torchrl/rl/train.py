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
import functools
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from ..config import YamlConfig
from ..data.schema import PIXELS, package_versions, write_json_atomic
from ..envs import CITY_STYLES, SHOOTER_GAMES, AtariShooterEnv, StreetNavEnv, ToyClimbEnv, shooter_game
from ..envs.street_nav import canonical_city
from ..models import build_encoder, load_encoder
from ..runs import (
    COMPLETE,
    check_logger,
    checkpoint_dir,
    complete_checkpoints,
    finish_checkpoint,
    load_state,
    make_logger,
    open_run_dir,
    save_state,
)
from .ppo import PPO, PPOConfig, serial_envs

__all__ = ["ENV_FAMILIES", "TrainConfig", "load_trained", "run_training"]

#: env families: the defaults a run's ``env_kwargs`` and ``ppo`` settings start from (over
#: :class:`PPOConfig`'s). Atari collects with two worker processes, which overlap env
#: stepping with the encoder (benchmarks/bench_ppo.py: ~1.3x the in-process Collector on 2
#: cores); navigation passes the odometry to the heads next to the embeddings (paper Sec.
#: IV-C) and collects in two processes too (the renderer is numpy); the toy task learns in
#: seconds with a larger learning rate and smaller batches.
ENV_FAMILIES: dict[str, dict[str, dict[str, Any]]] = {
    "atari": {"env_kwargs": {"reward_clipping": True}, "ppo": {"collector_workers": 2}},  # returns stay unclipped
    "nav": {"env_kwargs": {}, "ppo": {"extra_keys": ["odometry"], "collector_workers": 2}},
    # the paper's ant policy (Sec. V): 2x256 MLP on a 64-d embedding of 3 stacked steps of
    # the 3 cameras (27 channels), 20 epochs per update, 1200-step horizon (4 envs x 1200)
    "ant": {
        "env_kwargs": {},
        "ppo": {"hidden": 256, "epochs": 20, "frame_stack": 3, "num_frames": 1, "num_envs": 4, "frames_per_batch": 4800,
                "minibatch": 600, "gamma": 0.99, "collector_workers": 2},
    },
    # the ant's state-based go-to-target policy (the waypoint follower, envs/ant_goto.py):
    # 16 envs x 256 steps per batch, 2x256 MLP heads on the 28-d observation
    "antgoto": {
        "env_kwargs": {},
        "ppo": {"extra_keys": ["observation"], "hidden": 256, "num_envs": 16, "frames_per_batch": 4096, "minibatch": 1024,
                "epochs": 10, "lr": 3e-4, "gamma": 0.99, "clip_epsilon": 0.2, "entropy_coeff": 0.0, "clip_value": None,
                "total_frames": 851_968, "collector_workers": 2},  # 208 batches
    },
    "toy": {
        "env_kwargs": {"track": 8, "max_steps": 12},
        "ppo": {"num_envs": 4, "frames_per_batch": 512, "total_frames": 12_288, "epochs": 4, "minibatch": 128, "lr": 1e-3, "clip_value": None},
    },
}
_ENV_HELP = (
    f"atari:<Game> (Game one of {', '.join(SHOOTER_GAMES)}), nav:<City> (City one of {', '.join(CITY_STYLES)}), "
    "ant:<maze> (e.g. ant:empty7x7, ant:medium7x7a), antgoto:<maze> (the state-based go-to-target task, with "
    "encoder=none) or toy:<task> (e.g. toy:1)"
)


@dataclass
class TrainConfig(YamlConfig):
    """A PPO run.

    ``env`` is ``atari:<Game>``, ``nav:<City>``, ``ant:<maze>``, ``antgoto:<maze>`` or
    ``toy:<task>``. ``env_kwargs`` and ``ppo`` override the family's defaults
    (:data:`ENV_FAMILIES`), which override :class:`PPOConfig`'s; for the env's arguments see
    :class:`AtariShooterEnv`, :class:`StreetNavEnv`, :class:`AntMaze`, :class:`AntGoToEnv`
    and :class:`ToyClimbEnv`. ``encoder`` is a checkpoint folder (frozen), ``random`` (frozen
    at a random initialisation), ``e2e`` (trained with the policy; these two build
    ``encoder_arch``) or ``none`` (no encoder: the heads read ``ppo.extra_keys``). ``eval_every`` and ``checkpoint_every``
    count frames (0: at the end only). Evaluation samples actions, as in training, unless
    ``eval_deterministic`` (greedy policies can stall in Atari games).
    """

    env: str = "atari:Phoenix"
    encoder: str = "random"
    encoder_arch: dict[str, Any] = field(default_factory=lambda: {"class": "ConvEncoder", "embed_dim": 64})
    run_dir: str = "runs/train"
    seed: int = 0
    ppo: dict[str, Any] = field(default_factory=dict)
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    eval_every: int = 0
    eval_episodes: int = 8
    eval_deterministic: bool = False
    eval_max_steps: int = 27_000
    checkpoint_every: int = 0
    keep_checkpoints: int = 2
    logger: str = "csv"
    threads: int | None = None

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
        check_logger(self.logger)
        family, arg = self.env_family()
        if family == "atari":
            shooter_game(arg)  # raises with the suite's games
        elif family == "nav" and "streetlearn" not in self.env_kwargs:
            canonical_city(arg)  # raises with the cities (real StreetLearn areas take any name)
        elif family in ("ant", "antgoto"):
            from ..envs.ant_maze import maze_name

            maze_name(arg)  # raises with the seven mazes
        elif family == "toy" and not arg.isdigit():
            raise ValueError(f"toy envs are toy:<task number>, got {self.env!r}.")
        extra = sorted(set(self.env_kwargs) - _env_arguments(family))
        if extra:
            raise ValueError(f"unknown env_kwargs {extra} for {family} envs; known: {sorted(_env_arguments(family))}.")
        ppo = self.ppo_config()
        ppo.validate()
        if self.encoder == "none" and not ppo.extra_keys:
            raise ValueError(f"encoder=none trains heads on ppo.extra_keys alone, and {self.env} sets none: "
                             "name the observations to act on (e.g. ppo.extra_keys=[observation]).")
        if family == "antgoto" and self.encoder != "none":
            raise ValueError(f"{self.env} observes states, not pixels: train it with encoder=none.")

    def env_family(self) -> tuple[str, str]:
        family, _, arg = self.env.partition(":")
        if family not in ENV_FAMILIES or not arg:
            raise ValueError(f"unknown env {self.env!r}; available: {_ENV_HELP}.")
        return family, arg

    def ppo_config(self) -> PPOConfig:
        family, _ = self.env_family()
        return PPOConfig(**{**ENV_FAMILIES[family]["ppo"], **self.ppo, "seed": self.seed})

    def env_config(self) -> dict[str, Any]:
        family, _ = self.env_family()
        return {**ENV_FAMILIES[family]["env_kwargs"], **self.env_kwargs}


def _env_arguments(family: str) -> set[str]:
    import inspect

    if family == "ant":  # AntMazeEnv passes its keyword arguments on to AntMaze
        from ..envs.ant_maze import AntMaze, AntMazeEnv

        classes = [AntMazeEnv, AntMaze]
    elif family == "antgoto":
        from ..envs.ant_goto import AntGoToEnv
        from ..envs.ant_maze import AntMaze

        classes = [AntGoToEnv, AntMaze]
    else:
        classes = [{"atari": AtariShooterEnv, "nav": StreetNavEnv, "toy": ToyClimbEnv}[family]]
    skip = {"self", "game", "city", "task", "maze", "num_envs", "views", "device", "kwargs", "share"}
    if family == "antgoto":  # a state task with its own targets
        skip |= {"render", "start_goal", "goal_radius", "goal_jitter"}
    return {p for cls in classes for p in inspect.signature(cls.__init__).parameters if p not in skip}


def _env_factory(config: TrainConfig, encoder) -> tuple[Any, dict[str, Any]]:
    """``num_envs -> env`` and the env's resolved keyword arguments."""
    family, arg = config.env_family()
    kwargs = config.env_config()
    if family == "atari":
        return functools.partial(AtariShooterEnv, shooter_game(arg).name, **kwargs), kwargs
    if family == "nav" and "streetlearn" in kwargs:
        # read the LevelDB once, here: it admits one process, and collector workers get
        # the city and its memory-mapped panoramas by pickling
        from ..envs.street_nav.streetlearn import read_streetlearn

        rest = {k: v for k, v in kwargs.items() if k != "streetlearn"}
        city, views = read_streetlearn(kwargs["streetlearn"], name=arg, **({"displacement": rest["displacement"]} if "displacement" in rest else {}))
        return functools.partial(StreetNavEnv, city, views=views, **rest), kwargs
    if family == "nav":
        return functools.partial(StreetNavEnv, canonical_city(arg), **kwargs), kwargs
    if family == "ant":
        from ..envs.ant_maze import AntMazeEnv, maze_name

        return functools.partial(AntMazeEnv, maze_name(arg), **kwargs), kwargs
    if family == "antgoto":
        from ..envs.ant_goto import AntGoToEnv
        from ..envs.ant_maze import maze_name

        return functools.partial(AntGoToEnv, maze_name(arg), **kwargs), kwargs
    if encoder is not None:  # toy frames are drawn at any size: match the checkpoint's
        kwargs.setdefault("size", encoder.image_size)
    return functools.partial(serial_envs, functools.partial(ToyClimbEnv, int(arg), **kwargs)), kwargs


def _build(config: TrainConfig) -> tuple[PPO, dict[str, Any]]:
    pretrained = config.encoder not in ("random", "e2e", "none")
    encoder = load_encoder(config.encoder) if pretrained else None
    make_env, env_kwargs = _env_factory(config, encoder)
    ppo_config = config.ppo_config()
    if encoder is None and config.encoder != "none":
        probe = make_env(1)
        c, h, w = probe.observation_spec[PIXELS].shape[-3:]
        probe.close(raise_if_closed=False)
        torch.manual_seed(config.seed)
        # the encoder sees frame_stack observations stacked on channels
        encoder = build_encoder(config.encoder_arch, (c * ppo_config.frame_stack, h, w), source=config.env)
    ppo = PPO(make_env, encoder, ppo_config, trainable_encoder=config.encoder == "e2e", name=config.env)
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
    locked while the run goes."""
    with open_run_dir(config.run_dir, "train", resume=resume):
        return _run_training(config, resume)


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
        },
    )
    logger = make_logger(config.logger, run_dir)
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
        state = {"ppo": ppo.state_dict(), "history": history, "config": config.to_dict(), "torch_rng": torch.get_rng_state()}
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


def load_trained(run_dir: str | Path, *, frames: int | None = None) -> tuple[PPO, TrainConfig]:
    """The learner of a ``vep train`` run at its checkpoint of ``frames`` frames (None: the
    newest), and the run's config."""
    run_dir = Path(run_dir)
    if not (run_dir / "config.json").exists():
        raise FileNotFoundError(f"{run_dir} is not a vep train run: it has no config.json.")
    config = TrainConfig.from_dict(_read_json(run_dir / "config.json")["config"])
    found = complete_checkpoints(run_dir)
    if not found:
        raise FileNotFoundError(f"{run_dir} holds no complete checkpoint: train it with checkpoint_every or to its end.")
    if frames is not None:
        kept = {int((p / COMPLETE).read_text()): p for p in found}
        if int(frames) not in kept:
            raise FileNotFoundError(f"{run_dir} has no checkpoint at {frames} frames; it keeps {sorted(kept)}.")
        found = [kept[int(frames)]]
    ppo, _ = _build(config)
    ppo.load_state_dict(load_state(found[-1] / "state.pt")["ppo"])
    return ppo, config


def _read_json(path: Path) -> dict:
    import json

    return json.loads(path.read_text())


def _resume(config: TrainConfig, ppo: PPO) -> dict[str, Any]:
    found = complete_checkpoints(config.run_dir)
    if not found:  # killed before its first checkpoint: it starts over
        return {"curve": [], "evaluations": [], "seconds": 0.0}
    state = load_state(found[-1] / "state.pt")
    saved = TrainConfig.from_dict(state["config"])
    for key in ("env", "encoder", "encoder_arch", "seed"):
        if getattr(saved, key) != getattr(config, key):
            raise ValueError(f"--resume: {key} was {getattr(saved, key)!r} in {found[-1]}, now {getattr(config, key)!r}.")
    if saved.env_config() != config.env_config():
        raise ValueError(f"--resume: env_kwargs were {saved.env_config()} in {found[-1]}, now {config.env_config()}.")
    before, now = dataclasses.asdict(saved.ppo_config()), dataclasses.asdict(config.ppo_config())
    changed = sorted(k for k in now if k != "total_frames" and before[k] != now[k])
    if changed:
        raise ValueError(f"--resume: ppo settings {changed} differ from {found[-1]}; only ppo.total_frames may change.")
    ppo.load_state_dict(state["ppo"])
    torch.set_rng_state(state["torch_rng"])
    return state["history"]
