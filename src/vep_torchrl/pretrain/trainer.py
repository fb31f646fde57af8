"""The pretraining engine: sample, encode, loss, update, log, checkpoint, resume, DDP.

Checkpoints are folders ``RUN/checkpoints/step_XXXXXXXX/`` (:mod:`vep_torchrl.runs`)
holding the encoder (``encoder.safetensors`` + ``config.json``, loadable with
:func:`load_encoder`) and, per rank, ``trainer_rankN.pt``: the loss module (encoder and any
head), optimiser, sampler and random-number states. A ``COMPLETE`` marker is written last,
so a run killed mid-checkpoint resumes from the previous one.

Under ``torchrun`` (``WORLD_SIZE > 1``) the loss module is wrapped in
``DistributedDataParallel`` (NCCL on CUDA, each rank on its ``LOCAL_RANK`` GPU; gloo
otherwise) and each rank draws its own samples from a generator seeded with ``(seed,
rank)``; rank 0 writes the encoder, logs and progress.

The run computes on ``config.device`` (:func:`~vep_torchrl.devices.resolve_device`):
batches are drawn on the CPU from the memmap dataset (augmented there, with their own
generator), then pinned and copied to a CUDA device without blocking. ``config.amp`` runs
the forward pass under autocast; fp16 scales the loss with a ``GradScaler`` whose state is
in the checkpoints, so a resumed run goes on exactly as an uninterrupted one.
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from tensordict import TensorDictBase
from tqdm import tqdm

from ..data.dataset import OfflineDataset, check_fingerprint
from ..data.schema import EPISODE, PIXELS, package_versions, write_json_atomic
from ..devices import (
    autocast,
    check_amp,
    cuda_rng_state,
    grad_scaler,
    resolve_amp,
    resolve_device,
    restore_cuda_rng_state,
    to_device,
)
from ..files import read_json
from ..models.checkpoint import save_encoder
from ..models.encoders import ImageEncoder, build_encoder, encoder_parameters
from ..plugins import check_plugins_unchanged, plugin_records
from ..runs import (
    check_memory,
    check_run_dir,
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
from ..samplers.frame_stack import FrameStackSampler, StackFrames
from ..samplers.subset import SubsetSampler
from ..transforms.augment import make_augmentation
from .collapse import CollapseMonitor, CollapseWarning
from .config import PROBE_DEFAULTS, PretrainConfig
from .methods import get_method
from .probe import OnlineProbe

__all__ = ["Pretrainer"]

def _rank_world() -> tuple[int, int]:
    return int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))


def _check_ddp_device(device: torch.device, spec: str, world: int) -> None:
    """Refuse a device that DDP's process group cannot reduce on, before it is set up."""
    if device.type == "mps":
        raise ValueError(f"device={spec} under torchrun ({world} processes): torch.distributed has no backend for MPS "
                         "tensors (gloo reduces CPU and CUDA ones, NCCL CUDA ones): use device=cpu for DDP on this machine.")
    local = int(os.environ.get("LOCAL_WORLD_SIZE", 1))
    if device.type == "cuda" and ":" in spec and local > 1:
        raise ValueError(f"device={spec} under torchrun puts the {local} processes of this node on one GPU, which NCCL "
                         "refuses: use device=cuda (each process on its LOCAL_RANK GPU).")


class Pretrainer:
    """Pretrain an encoder with one of the registered methods.

    Args:
        config: the run's :class:`PretrainConfig`.
        resume: continue from the newest complete checkpoint in ``config.run_dir`` (the
            run then ends with the same weights as an uninterrupted one, on CPU with the
            same seed and ``prefetch=0``).

    Building it loads and checks the dataset, builds the encoder, the method's loss and
    sampler, the optimiser and the replay buffer, and locks ``config.run_dir``;
    :meth:`run` trains and returns the summary, and the encoder it saves in
    ``RUN/encoder`` loads with :func:`~vep_torchrl.models.load_encoder`.

    Examples:
        >>> import os, tempfile
        >>> import torch
        >>> from vep_torchrl import PretrainConfig, Pretrainer, load_encoder, make_toy_dataset
        >>> root = tempfile.mkdtemp()
        >>> data = make_toy_dataset(num_tasks=2, episodes_per_task=4, track=5, max_steps=20, size=36,
        ...                         path=os.path.join(root, "toy"))
        >>> data = data.add_values(gamma=0.95)
        >>> config = PretrainConfig(dataset=str(data.path), run_dir=os.path.join(root, "vep"), method="vep",
        ...                         steps=3, batch_size=8, encoder={"class": "ConvEncoder", "embed_dim": 16},
        ...                         log_every=1, logger="none", device="cpu")
        >>> summary = Pretrainer(config).run()
        >>> summary["steps"], summary["stopped"], summary["collapse"]["collapsed"]
        (3, None, False)
        >>> "loss_triplet" in summary["final"], "spread_ratio" in summary["final"]
        (True, True)
        >>> encoder = load_encoder(summary["encoder"])
        >>> encoder(torch.zeros(2, 1, 36, 36, dtype=torch.uint8)).shape
        torch.Size([2, 16])
    """

    def __init__(self, config: PretrainConfig, *, resume: bool = False):
        self.config = config
        self.rank, self.world = _rank_world()
        self.device = resolve_device(config.device)
        self.amp = resolve_amp(config.amp, self.device)
        if self.world > 1:
            _check_ddp_device(self.device, config.device, self.world)
        if self.world > 1 and not dist.is_initialized():
            if self.device.type == "cuda":
                torch.cuda.set_device(self.device)  # NCCL's collectives run on the current GPU
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
        if config.threads:
            torch.set_num_threads(int(config.threads))
        self.run_dir = Path(config.run_dir)
        self.method = get_method(config.method)
        # every rank refuses a folder holding another run (so every rank exits with the
        # message), before anything is built; rank 0 then owns it, locked until run() ends
        check_run_dir(self.run_dir, "pretrain", resume=resume, in_use=self.rank == 0)  # rank 0 holds it, soon
        self._lock, self._tracker = None, None
        self._setup()
        if self.rank == 0:
            self._lock = open_run_dir(self.run_dir, "pretrain", resume=resume)
        self.step, self.metrics = 0, {}
        if resume:
            try:
                self._resume()
            except BaseException:
                self._release()
                raise

    def _setup(self) -> None:
        config = self.config
        self.dataset = self._load_dataset()
        torch.manual_seed(config.seed)  # the same initial weights on every rank
        self.encoder = self._build_encoder()
        self.loss_module = self.method.make_loss(self.encoder, **config.loss).to(self.device)
        self.model = self.loss_module
        if self.world > 1:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.model = torch.nn.parallel.DistributedDataParallel(self.loss_module, device_ids=ids)
        self.optimizer = self._build_optimizer()
        self.scaler = grad_scaler(self.device, self.amp)
        self.generator = torch.Generator().manual_seed(config.seed * 1_000_003 + self.rank)
        self.sampler = self.method.make_sampler(**config.sampler)
        drawing, transform = self.sampler, None
        self.probe, self.probe_curve = None, []
        probe = config.probe_settings
        if probe["every"]:
            unseen = OfflineDataset.load(probe["unseen"]).check().check_other_than(self.dataset, "probe.unseen") if probe["unseen"] else None
            self.probe = OnlineProbe(self.dataset, held_out=probe["held_out"], frames_per_task=probe["frames_per_task"],
                                     seed=probe["seed"], unseen=unseen, triplets=probe["triplets"], v_thresh=config.triplet_v_thresh)
            drawing = SubsetSampler(drawing, self.probe.train_rows)  # held-out episodes are never drawn
        self.monitor = CollapseMonitor(config.collapse_spread, config.collapse_patience)
        # a generator of its own: the sampler draws the same batches with augmentation on or off
        self.augment = make_augmentation(config.augment, seed=config.seed * 1_000_003 + self.rank + 7919)
        if config.frame_stack > 1:
            drawing, transform = FrameStackSampler(drawing, config.frame_stack), StackFrames(config.frame_stack)
        self.buffer = self.dataset.as_replay_buffer(
            drawing, batch_size=config.batch_size, generator=self.generator, prefetch=config.prefetch or None, transform=transform
        )

    def _release(self) -> None:
        if self._lock is not None:
            self._lock.release()

    # -- construction -----------------------------------------------------------------
    def _load_dataset(self) -> OfflineDataset:
        if not self.config.dataset:
            raise ValueError("no dataset given: set dataset=PATH (an OfflineDataset folder).")
        dataset = OfflineDataset.load(self.config.dataset).check()  # what vep inspect would reject is refused
        # mining by value (loss.mining) reads values too, whatever the method's sampler
        mining = self.config.loss.get("mining", "none") != "none" and self.config.loss.get("mine_by", "value") == "value"
        if (self.method.needs_values or mining) and not dataset.has_values:
            what = f"method {self.method.name!r}" + ("" if self.method.needs_values else f" with loss.mining={self.config.loss['mining']}")
            raise ValueError(
                f"{what} needs Monte Carlo values, and {self.config.dataset} has none: "
                f"run `vep values {self.config.dataset} --gamma 0.95 --reset-on-reward` "
                "(or OfflineDataset.add_values(gamma=0.95, reset_on_reward=True))."
            )
        return dataset

    def _build_encoder(self) -> ImageEncoder:
        c, h, w = self.dataset.frame_shape
        self._check_sizes((c * self.config.frame_stack, h, w))  # before anything is allocated
        return build_encoder(self.config.encoder, (c * self.config.frame_stack, h, w), source="the dataset")

    def _check_sizes(self, shape: tuple[int, int, int]) -> None:
        """Refuse settings the dataset cannot feed (a batch larger than its frames, a frame
        stack longer than its episodes) or the machine cannot hold (the estimate: 16 bytes
        per parameter for weights, gradients and Adam's moments, plus a batch of triplets of
        float frames)."""
        cfg, frames = self.config, len(self.dataset)
        if cfg.batch_size > frames:
            raise ValueError(f"batch_size={cfg.batch_size} is more than the {frames} frames of {cfg.dataset}: lower batch_size "
                             f"(at most {frames}), or pretrain on more data.")
        if cfg.frame_stack > 1:
            longest = int(torch.bincount(self.dataset.data.get(EPISODE)).max())
            if cfg.frame_stack > longest:
                raise ValueError(f"frame_stack={cfg.frame_stack} is longer than every episode of {cfg.dataset} (the longest "
                                 f"has {longest} frames), so no stack could be drawn: lower frame_stack to at most {longest}.")
        params = encoder_parameters(cfg.encoder, shape, source="the dataset")
        check_memory(16 * params + cfg.batch_size * 3 * math.prod(shape) * 4,
                     f"encoder {cfg.encoder} ({params:,} parameters, 16 bytes each to train) with batch_size={cfg.batch_size} "
                     f"(3 x {list(shape)} float frames a sample)", "lower encoder.embed_dim or batch_size")

    def _build_optimizer(self) -> torch.optim.Optimizer:
        spec = dict(self.config.optimizer)
        name = str(spec.pop("name", "adam")).lower()
        classes = {"adam": torch.optim.Adam, "adamw": torch.optim.AdamW}
        if name not in classes:
            raise ValueError(f"optimizer name must be one of {sorted(classes)}, got {name!r}.")
        if "betas" in spec:
            spec["betas"] = tuple(spec["betas"])
        return classes[name](self.loss_module.parameters(), **spec)

    # -- state ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "model": self.loss_module.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "sampler": self.sampler.state_dict(),
            "generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "collapse": self.monitor.state_dict(),
            "probe_curve": list(self.probe_curve),
            "metrics": dict(self.metrics),
            "augment": None if self.augment is None else self.augment.state_dict(),
            "scaler": self.scaler.state_dict(),
            # the losses' own draws on the GPU (the sampler's and torch's CPU ones are above)
            "cuda_rng": cuda_rng_state(self.device),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.loss_module.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.sampler.load_state_dict(state["sampler"])
        self.generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        self.step = int(state["step"])
        self.monitor.load_state_dict(state.get("collapse", {}))  # checkpoints from before the monitor lack both
        self.probe_curve = list(state.get("probe_curve", []))
        self.metrics = dict(state.get("metrics", {}))
        if self.augment is not None and state.get("augment") is not None:
            self.augment.load_state_dict(state["augment"])
        if state.get("scaler"):  # checkpoints from before amp, and of runs without fp16, hold none
            self.scaler.load_state_dict(state["scaler"])
        restore_cuda_rng_state(state.get("cuda_rng"), self.device)

    def checkpoints(self) -> list[Path]:
        """Complete checkpoints of this run, oldest first."""
        return complete_checkpoints(self.run_dir)

    def _resume(self) -> None:
        found = self.checkpoints()
        if not found:  # killed before its first checkpoint: it starts over
            return
        latest = found[-1]
        file = latest / f"trainer_rank{self.rank}.pt"
        if not file.exists():
            raise FileNotFoundError(f"{latest} has no state for rank {self.rank}: resume with the same number of processes.")
        provenance = read_json(latest / "config.json", what="checkpoint config")
        check_fingerprint(provenance.get("dataset", {}).get("fingerprint"), self.dataset.fingerprint,
                          f"--resume: {self.run_dir} trained on {self.config.dataset} up to step {provenance.get('step')}",
                          "restore the values it trained on (or recompute them with the same settings), or start a new run_dir")
        check_plugins_unchanged(provenance.get("plugins"), self.config.plugins, f"--resume: {latest}")
        saved = provenance.get("training", {})
        if "probe" in saved:  # checkpoints from before the probe had none: it was off
            saved["probe"] = {**PROBE_DEFAULTS, **saved["probe"]}
        saved.setdefault("probe", dict(PROBE_DEFAULTS))
        now = {**self.config.to_dict(), "probe": self.config.probe_settings}
        saved.setdefault("augment", {"kind": "none"})  # checkpoints from before augmentation had none
        # the device may change (checkpoints load anywhere), the precision may not: it changes the numbers
        saved["amp"], now["amp"] = check_amp(saved.get("amp", "off")), check_amp(now["amp"])
        for key in ("method", "seed", "batch_size", "encoder", "sampler", "loss", "optimizer", "probe", "augment",
                    "amp", "on_collapse", "collapse_spread", "collapse_patience"):
            if key in saved and saved[key] != json.loads(json.dumps(now[key])):
                raise ValueError(f"--resume: {key} was {saved[key]!r} in {latest}, now {now[key]!r}.")
        state = load_state(file)
        with checkpoint_contents(file):  # an entry missing names the file
            self.load_state_dict(state)

    def _any_rank(self, flag: bool) -> bool:
        """Whether ``flag`` holds on any rank (every rank must leave the loop together)."""
        if self.world == 1:
            return flag
        t = torch.tensor([float(flag)], device=self.device)  # NCCL reduces GPU tensors only
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item())

    def _barrier(self) -> None:
        if self.world > 1:
            dist.barrier(device_ids=[self.device.index] if self.device.type == "cuda" else None)

    def save_checkpoint(self) -> Path:
        path = checkpoint_dir(self.run_dir, self.step)
        if self.rank == 0:
            save_encoder(self.encoder, path, **self._provenance())
        self._barrier()
        save_state(self.state_dict(), path / f"trainer_rank{self.rank}.pt")
        self._barrier()
        if self.rank == 0:
            finish_checkpoint(path, self.step, self.config.keep_checkpoints)
        return path

    def _provenance(self) -> dict[str, Any]:
        return {
            "method": self.method.name,
            "step": self.step,
            "training": self.config.to_dict(),
            "sampler": {"class": type(self.sampler).__name__, "config": getattr(self.sampler, "config", dict)()},
            "loss": type(self.loss_module).__name__,
            "dataset": {
                "path": str(self.config.dataset),
                "frames": len(self.dataset),
                "tasks": self.dataset.task_names,
                "values": self.dataset.value_config,
                "fingerprint": self.dataset.fingerprint,  # what --resume compares
            },
            "world_size": self.world,
            "plugins": plugin_records(self.config.plugins),  # what --resume compares
        }

    # -- training ---------------------------------------------------------------------
    def _logger(self):
        return make_logger(self.config.logger, self.run_dir, self.config.to_dict()) if self.rank == 0 else None

    def train_step(self, batch) -> dict[str, float]:
        with autocast(self.device, self.amp):
            out = self.model(batch)
        losses = [v.float() for k, v in out.items() if k.startswith("loss_")] if isinstance(out, TensorDictBase) else []
        if not losses:
            got = f"entries {list(out.keys())}" if isinstance(out, TensorDictBase) else f"a {type(out).__name__}"
            raise TypeError(f"{type(self.loss_module).__name__}.forward must return a TensorDict whose loss_* entries sum "
                            f"to the objective (EmbeddingLoss's contract, docs/extending.md); got {got}.")
        total = torch.stack(losses).sum()
        if not torch.isfinite(total):
            raise FloatingPointError(f"the loss is {float(total)} at step {self.step}; lower the learning rate.")
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(total).backward()  # as is unless amp=fp16
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.step += 1
        return {"loss": float(total.detach()), **{k: float(v.detach()) for k, v in out.items()}}

    @torch.no_grad()
    def _embed(self, batch) -> torch.Tensor:
        return self.encoder(batch.get(PIXELS))

    def _run_probe(self, bar) -> None:
        figures = {"step": self.step, **self.probe(self.encoder)}
        self.probe_curve.append(figures)
        self._postfix.update({k.removeprefix("probe_"): f"{v:.3f}" for k, v in figures.items() if k != "step"})
        bar.set_postfix(self._postfix)

    def _probe_summary(self) -> dict[str, Any] | None:
        if self.probe is None:
            return None
        scored = [p for p in self.probe_curve if math.isfinite(p.get("probe_r2", math.nan))]
        best = max(scored, key=lambda p: p["probe_r2"]) if scored else None
        return {**self.probe.config(), "every": self.config.probe_settings["every"], "curve": self.probe_curve,
                "last": self.probe_curve[-1] if self.probe_curve else None, "best": best}

    def run(self) -> dict[str, Any]:
        """Train to ``config.steps``; returns the summary also written to ``RUN/summary.json``.

        Every logging step also measures the embeddings' spread (:class:`CollapseMonitor`):
        a collapse warns once (:class:`CollapseWarning`) or, with ``on_collapse="stop"``,
        ends the run there. With ``probe.every`` the :class:`OnlineProbe` measures the
        encoder at step 0, every ``probe.every`` steps and at the end. The run folder's lock
        is released when it returns."""
        try:
            return self._run()
        except Exception:  # failed before its first checkpoint: nothing is left that asks for --resume
            close_logger(self._tracker)  # before its files are removed
            self._tracker = None
            if self._lock is not None:
                forget_unstarted(self._lock, "pretrain")
            raise
        finally:
            close_logger(self._tracker)
            self._tracker = None
            self._release()

    def _run(self) -> dict[str, Any]:
        cfg = self.config
        finished = self.run_dir / "summary.json"
        if finished.exists():  # resuming a run that had ended, at its last step or stopped on a collapse
            summary = read_json(finished, what="pretraining summary")
            if self.step >= cfg.steps or summary.get("stopped"):
                return summary
        if self.rank == 0:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            write_json_atomic(self.run_dir / "config.json", {"kind": "pretrain", "config": cfg.to_dict(), "versions": package_versions(),
                                                             "dataset_fingerprint": self.dataset.fingerprint,
                                                             "plugins": plugin_records(cfg.plugins)})
        logger = self._tracker = self._logger()
        bar = tqdm(total=cfg.steps, initial=self.step, desc=f"pretrain {self.method.name}", disable=self.rank != 0)
        start, t0 = self.step, time.perf_counter()
        probe_every = cfg.probe_settings["every"]
        self._postfix: dict[str, str] = {}
        self.loss_module.train()
        if self.rank == 0 and self.probe is not None and self.step == 0 and not self.probe_curve:
            self._run_probe(bar)
        # a run killed after stopping on a collapse, before its summary, stays stopped
        stopped = "collapse" if cfg.on_collapse == "stop" and self.monitor.collapsed else None
        while self.step < cfg.steps and not stopped:
            batch = self.buffer.sample()
            if self.augment is not None:
                batch = self.augment(batch)
            batch = to_device(batch, self.device)
            if self.monitor.reference is None:  # the spread before any update
                self.monitor.set_reference(self._embed(batch))
            metrics = self.train_step(batch)
            bar.update(1)
            logging = self.step % cfg.log_every == 0 or self.step == cfg.steps
            if logging:
                fired = self.monitor.collapsed
                metrics.update(self.monitor.update(self.step, self._embed(batch)))
                rate = (self.step - start) * cfg.batch_size * self.world / max(time.perf_counter() - t0, 1e-9)
                self._postfix.update(loss=f"{metrics['loss']:.4f}", spread=f"{metrics['spread_ratio']:.3f}", samples_per_s=f"{rate:.0f}")
                bar.set_postfix(self._postfix)
                if logger is not None:
                    for key, value in metrics.items():
                        logger.log_scalar(key, value, step=self.step)
                    logger.log_scalar("samples_per_s", rate, step=self.step)
                if self.monitor.collapsed and not fired and self.rank == 0:
                    warnings.warn(self.monitor.message(metrics), CollapseWarning, stacklevel=2)
                if cfg.on_collapse == "stop" and self._any_rank(self.monitor.collapsed):
                    stopped = "collapse"
            self.metrics = metrics  # the summary's "final", kept in checkpoints for a resume at the end
            if self.rank == 0 and self.probe is not None and (self.step % probe_every == 0 or self.step == cfg.steps or stopped):
                self._run_probe(bar)
                if logger is not None:
                    for key, value in self.probe_curve[-1].items():
                        if key != "step":
                            logger.log_scalar(key, value, step=self.step)
            if self.step % cfg.checkpoint_every == 0 or self.step == cfg.steps or stopped:
                self.save_checkpoint()
            if stopped:
                break
        bar.close()
        elapsed = time.perf_counter() - t0
        summary = {
            "steps": self.step,
            "final": self.metrics,
            "seconds": elapsed,  # of this process; steps_per_s is None when it trained no step
            "steps_per_s": (self.step - start) / elapsed if self.step > start else None,
            "encoder": str(self.run_dir / "encoder"),
            "stopped": stopped,
            "collapse": self.monitor.summary(),
            "probe": self._probe_summary(),
            "dataset_fingerprint": self.dataset.fingerprint,  # the frames and values it trained on
        }
        if self.rank == 0:
            save_encoder(self.encoder, self.run_dir / "encoder", **self._provenance())
            write_json_atomic(self.run_dir / "summary.json", summary)
        self._barrier()
        return summary
