"""The pieces the probe studies share (``atari_diagnostics.py``, ``transfer_diagnostics.py``):
a pretraining run with the online probe, the same probe on a frozen random encoder, the
state ceiling of a dataset, the study's variants, the executor its runs go through, a
results file several processes can add to, and the tables and curves of the study.

A stage's runs are jobs of a :class:`~vep_torchrl.jobs.JobGraph` (:class:`Jobs`):
``--executor local`` runs them one after another in this process, ``--executor ray`` in
parallel on Ray, on this machine or a cluster (docs/running_at_scale.md); either way each
run is recorded as soon as it ends, and a pretraining run whose ``summary.json`` exists is
not run again, so a retried or rerun job resumes from its checkpoints.

Imported by the scripts next to it (``python examples/studies/<script>.py`` puts this folder
on the path).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

from vep_torchrl.data import OfflineDataset
from vep_torchrl.data.schema import write_json_atomic
from vep_torchrl.diagnostics import split_episodes, state_ceiling, value_probe
from vep_torchrl.jobs import JobGraph, LocalExecutor, RayExecutor, Resources, import_ray, raise_for_failures
from vep_torchrl.models import build_encoder, load_encoder
from vep_torchrl.pretrain import PretrainConfig, Pretrainer
from vep_torchrl.pretrain.probe import OnlineProbe, embed_rows
from vep_torchrl.report import confidence_interval

#: the study's variants: variant -> PretrainConfig overrides ("random": the untrained encoder);
#: mined variants of the baselines mine as the default vep does, each by its own criterion
STUDY = {
    "random": None,
    "vep": {"method": "vep"},
    "vep_eq1": {"method": "vep_eq1"},
    "vep_l2": {"method": "vep_eq1", "loss": {"distance": "cosine", "margin": 0.1}},
    "vep_infonce": {"method": "vep_infonce"},
    "vep_temporal": {"method": "vep_temporal"},
    "vep_temporal_mined": {"method": "vep_temporal", "loss": {"match": "value", "v_thresh": 0.1}},
    "tcn": {"method": "tcn"},
    "tcn_mined": {"method": "tcn", "loss": {"mining": "batch_all", "mine_by": "time", "d_thresh": 2, "distance": "euclidean",
                                            "normalize": True, "margin": 0.2}},
    "vr": {"method": "vr"},
    "vep_shift": {"method": "vep", "augment": {"kind": "shift", "pad": 4}},
    # the default on stacks of the last 4 frames (the Atari levers' best source R², one seed)
    "vep_stack4": {"method": "vep", "frame_stack": 4},
    # value regression on the same stacks, so that the stacks' gain is compared on equal inputs
    "vr_stack4": {"method": "vr", "frame_stack": 4},
}
#: every variant of a study trains on batches of 64 (the Atari mining search's best batch size)
STUDY_BATCH = 64
#: the studies' pretraining settings under each run's own
TRAIN = {"batch_size": 32, "optimizer": {"name": "adam", "lr": 1e-3}, "log_every": 100, "checkpoint_every": 2000,
         "on_collapse": "warn"}
#: the online probe's held-out share and frames per task, for trained and random encoders alike
PROBE = {"held_out": 0.1, "frames_per_task": 2000}
#: the last probe figures a study table shows, with their column names
STUDY_FIGURES = {"probe_r2": "R² held-out sources", "probe_r2_of_ceiling": "of ceiling",
                 "probe_r2_unseen_own": "R² unseen (own probe)", "probe_r2_unseen_own_of_ceiling": "of unseen ceiling",
                 "probe_r2_unseen": "R² unseen (source probe)", "probe_nn_ratio_unseen": "NN ratio unseen",
                 "probe_triplet_acc": "triplet acc.", "probe_triplet_acc_cos": "(cosine)"}


def ceiling(path: Path, seed: int = 0, frames: int | None = None) -> dict:
    """Trees on the recorded state, fit on 80% of the episodes, R² on the other 20% (whole
    episodes); ``frames``: only the first whole episodes of each task, in a seeded order, up
    to that many frames per task (to compare datasets of different sizes at one size)."""
    data = OfflineDataset.load(path).data
    valued = data["mc_value"] > 0
    if frames is not None:
        keep = torch.zeros_like(valued)
        gen = torch.Generator().manual_seed(seed)
        for t in torch.unique(data["task"]).tolist():
            ids = torch.unique(data["episode"][data["task"] == t])
            lengths = torch.bincount(data["episode"], minlength=int(data["episode"].max()) + 1)[ids]
            order = torch.randperm(len(ids), generator=gen)
            taken = order[: int((lengths[order].cumsum(0) < frames).sum()) + 1]
            keep |= torch.isin(data["episode"], ids[taken])
        valued &= keep
    valued = valued.nonzero().squeeze(1)
    held = split_episodes(data["episode"][valued], data["task"][valued], torch.Generator().manual_seed(seed), 0.2)
    out = state_ceiling(data, valued[~held], valued[held], max_fit=200_000, seed=seed)
    return {k: v for k, v in out.items() if k != "model"}


def pretrain(dataset: Path, run: Path, method: str, steps: int, probe_every: int, augment: dict,
             unseen: Path | None = None, **overrides) -> dict:
    """A pretraining run with the online probe (on ``unseen`` tasks too, where given); its
    probe curve, best and last figures (``overrides``: further PretrainConfig fields, over
    the studies' TRAIN settings)."""
    if not (run / "summary.json").exists():
        probe = {"every": probe_every, **PROBE, "unseen": str(unseen or "")}
        config = PretrainConfig(dataset=str(dataset), method=method, run_dir=str(run), steps=steps, augment=augment,
                                probe=probe, **{**TRAIN, **overrides})
        config.validate()
        Pretrainer(config).run()
    summary = json.loads((run / "summary.json").read_text())
    probe = summary["probe"]
    return {"seconds": summary["seconds"], "collapsed": summary["collapse"].get("collapsed"), "curve": probe["curve"],
            "best": probe["best"], "last": probe["last"], "ceiling": probe.get("state_ceiling")}


def random_encoder(dataset: Path, unseen: Path | None = None, seed: int = 0) -> dict:
    """The online probe's figures for a frozen random encoder (the same held-out frames and triplets)."""
    ds = OfflineDataset.load(dataset)
    probe = OnlineProbe(ds, **PROBE, seed=0, v_thresh=0.1, unseen=OfflineDataset.load(unseen) if unseen else None)
    return probe(_untrained_encoder(ds, seed))


def _untrained_encoder(ds: OfflineDataset, seed: int):
    """The pretraining default encoder for ``ds``'s frames, initialised from ``seed``: the
    studies' random encoder."""
    torch.manual_seed(seed)
    return build_encoder(PretrainConfig.__dataclass_fields__["encoder"].default_factory(), ds.frame_shape, source="the dataset")


def probe_splits(dataset: Path, encoder: Path | None, seed: int = 0, splits: int = 4) -> list[float]:
    """The source probe's R² (the online probe's ``probe_r2``) of one frozen encoder over
    ``splits`` seeded partitions of the probe's held-out episodes into fitted and scored ones
    (split 0 is the online probe's own): how much of a figure is the draw of the scored
    episodes, where a dataset holds few long episodes. ``encoder``: a run's ``encoder``
    folder, or None for the random encoder of ``seed`` (as :func:`random_encoder` draws it)."""
    ds = OfflineDataset.load(dataset)
    probe = OnlineProbe(ds, **PROBE, seed=0, v_thresh=0.1)
    net = _untrained_encoder(ds, seed) if encoder is None else load_encoder(encoder)
    data, rows = ds.data, probe.rows
    z = embed_rows(net.eval(), data, rows)
    value, task, episode = data["mc_value"][rows].float(), data["task"][rows], data["episode"][rows]
    sources = torch.unique(task).tolist()
    return value_probe(z, value, task, episode, sources, splits=splits)["r2_fit_tasks_splits"]


def add_executor_args(parser: argparse.ArgumentParser) -> None:
    """The options of :meth:`Jobs.from_args`: where a stage's runs go."""
    group = parser.add_argument_group("executor", "where a stage's runs go (docs/running_at_scale.md)")
    group.add_argument("--executor", choices=["local", "ray"], default="local",
                       help="local: one after another in this process; ray: in parallel on Ray")
    group.add_argument("--ray-address", default=None,
                       help="a Ray cluster to join (auto, ray://HOST:PORT; --out absolute, on storage every node sees); "
                            "default: an embedded Ray on this machine")
    group.add_argument("--ray-num-cpus", type=int, default=None, help="the embedded Ray's CPUs (default: the machine's)")
    group.add_argument("--ray-max-parallel", type=int, default=None, help="the most runs at once (default: as the CPUs allow)")
    group.add_argument("--retries", type=int, default=2, help="how many times Ray runs a failed or killed run again")
    group.add_argument("--job-cpus", type=float, default=1.0, help="the CPUs (and torch threads) of each run on Ray")


@dataclass(frozen=True)
class Jobs:
    """Where a stage's runs go: an executor of :mod:`vep_torchrl.jobs` and what each run
    asks of a machine (read by Ray only)."""

    executor: LocalExecutor | RayExecutor = field(default_factory=LocalExecutor)
    resources: Resources = field(default_factory=Resources)

    @classmethod
    def from_args(cls, args: argparse.Namespace, log_dir: Path) -> Jobs:
        """From :func:`add_executor_args`' options; a Ray executor writes each run's output
        to ``log_dir/<job>.log``."""
        if args.executor == "local":
            return cls()
        if args.ray_address is not None and not log_dir.is_absolute():
            raise SystemExit(f"--out {log_dir.parent} is relative, and the runs of a Ray cluster (--ray-address) run on "
                             "other nodes, in other folders: give --out as an absolute path on storage every node sees.")
        # Ray's workers import vep_torchrl but not this folder: the jobs' functions (this
        # module's and a script's) travel by value instead of by name
        import_ray().cloudpickle.register_pickle_by_value(sys.modules[__name__])
        executor = RayExecutor(log_dir, address=args.ray_address, num_cpus=args.ray_num_cpus,
                               max_parallel=args.ray_max_parallel, retries=args.retries)
        return cls(executor, Resources.from_dict({"cpus": args.job_cpus}, "the runs' resources (--job-cpus)"))

    def run(self, runs: dict[str, tuple[Callable[..., Any], dict[str, Any]]], record: Callable[[str, Any], None],
            where: str) -> None:
        """``fn(**kwargs)`` of each ``runs[job]``, independent jobs, each result handed to
        ``record(job, result)`` as soon as it ends (locally: in ``runs``' order, each before
        the next starts); ``JobsFailedError`` naming ``where`` once the others have ended
        if one failed for good on Ray (locally the first failure propagates)."""
        graph = JobGraph()
        for name, (fn, kwargs) in runs.items():
            graph.add(name, fn, kwargs, resources=self.resources)
        results = self.executor.run(graph, on_done=lambda result: record(result.name, result.value))
        raise_for_failures(results, where, "the stage")


def study_run(dataset: Path, unseen: Path | None, runs: Path, name: str, seed: int, steps: int, probe_every: int) -> dict:
    """Variant ``name`` of ``STUDY`` at ``seed``: a pretraining run into
    ``runs/study_<variant>_seed<s>`` (or the random encoder's probe figures)."""
    if STUDY[name] is None:
        return {"last": random_encoder(dataset, unseen, seed), "seconds": 0.0, "collapsed": False}
    spec = json.loads(json.dumps(STUDY[name]))
    method, augment = spec.pop("method"), spec.pop("augment", {"kind": "none"})
    return pretrain(dataset, runs / f"study_{name}_seed{seed}", method, steps, probe_every, augment, unseen,
                    seed=seed, batch_size=STUDY_BATCH, **spec)


def run_study(dataset: Path, unseen: Path | None, runs: Path, variants: list[str], seeds: list[int], steps: int,
              probe_every: int, record: Callable[[str, int, dict], None], jobs: Jobs | None = None) -> None:
    """Every variant of ``STUDY`` in ``variants`` for each of ``seeds`` (:func:`study_run`;
    the local executor runs the seeds in turn, each over the variants), each handed to
    ``record(variant, seed, run)`` as soon as it ends; ``jobs``: where they run (default:
    one after another in this process)."""
    keys = {f"study/{name}/seed_{seed}": (name, seed) for seed in seeds for name in variants}
    plan = {job: (study_run, {"dataset": dataset, "unseen": unseen, "runs": runs, "name": name, "seed": seed,
                              "steps": steps, "probe_every": probe_every}) for job, (name, seed) in keys.items()}
    (jobs or Jobs()).run(plan, lambda job, run: record(*keys[job], run), str(runs))


class Results:
    """A study's ``results.json``: sections merged into the file as it is at each write, so
    several processes may run parts of one stage side by side."""

    def __init__(self, file: Path):
        self.file = file
        self.data = json.loads(file.read_text()) if file.exists() else {}

    def save(self) -> None:
        write_json_atomic(self.file, self.data)

    def merge(self, section: list[str], value) -> None:
        """Record ``value`` at ``data[section[0]][section[1]]...``, over the file's current content
        (this process's config kept)."""
        current = json.loads(self.file.read_text()) if self.file.exists() else {}
        self.data = {**current, **({"config": self.data["config"]} if "config" in self.data else {})}
        node = self.data
        for key in section[:-1]:
            node = node.setdefault(key, {})
        node[section[-1]] = value
        self.save()


def study_table(study: dict) -> list[str]:
    """Mean ± 95% interval over seeds of each variant's last probe figures."""
    lines = ["| variant | seeds | collapsed | " + " | ".join(STUDY_FIGURES.values()) + " | minutes |",
             "|---" * (len(STUDY_FIGURES) + 4) + "|"]
    for name, seeds in study.items():
        runs = list(seeds.values())
        cells = []
        for key in STUDY_FIGURES:
            mean, half, _ = confidence_interval([r["last"].get(key, float("nan")) for r in runs])
            cells.append(f"{mean:.3f}" + (f" ± {half:.3f}" if half == half else ""))
        collapsed = sum(bool(r.get("collapsed")) for r in runs)
        minutes = confidence_interval([r.get("seconds", float("nan")) / 60 for r in runs])[0]
        lines.append(f"| {name} | {len(runs)} | {collapsed} | " + " | ".join(cells) + f" | {minutes:.1f} |")
    return lines


def plot_curves(panels: dict[str, dict], path: Path) -> None:
    """One panel per title of the held-out probe R² of each run (``{"curve": [{step, probe_r2}...]}``) over steps."""
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4.5), sharey=True, squeeze=False)
    for ax, (title, runs) in zip(axes[0], panels.items(), strict=True):
        for name, r in runs.items():
            ax.plot([p["step"] for p in r["curve"]], [p["probe_r2"] for p in r["curve"]], marker="o", label=name)
        ax.set_title(title)
        ax.set_xlabel("pretraining step")
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("held-out probe R²")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
