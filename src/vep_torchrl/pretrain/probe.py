"""Online linear evaluation: does the encoder's embedding carry value, while it trains?

Self-supervised libraries fit a linear classifier on frozen features during pretraining;
here the question is value (paper Eq. 3), so :class:`OnlineProbe` holds out whole
episodes of the pretraining dataset (seeded, per task; the training sampler never draws
them, see :class:`~vep_torchrl.samplers.SubsetSampler`) and, when called, embeds a fixed
set of their valued frames and measures what ``vep evaluate`` measures offline:

- ``probe_r2``: R² of the ridge value probe (:func:`~vep_torchrl.diagnostics.value_probe`),
  fit on part of the held-out episodes and scored on the others;
- ``probe_nn_ratio``: the cross-task nearest-neighbour value-error ratio
  (:func:`~vep_torchrl.diagnostics.cross_task_alignment`; < 1 when equal values embed
  together across tasks, about 1 when they do not);

- ``probe_triplet_acc`` (``_cos``): the held-out triplet accuracy
  (:func:`~vep_torchrl.diagnostics.triplet_accuracy`), the share of a fixed set of
  value-matched triplets drawn among the held-out episodes whose anchor embeds closer to
  its positive than to its negative, in the raw (Eq. 1) and the L2-normalised geometry:
  whether the VEP objective is being learned beyond the frames it trains on (0.5: chance);
- ``probe_state_ceiling`` and ``probe_r2_of_ceiling``: where the dataset records the
  simulator ``state``, the R² of gradient-boosted trees on it, scored on the same frames as
  ``probe_r2`` (:func:`~vep_torchrl.diagnostics.state_ceiling`, fit once on the training
  episodes), and ``probe_r2`` as a fraction of it;

and, given a dataset of ``unseen`` tasks, the same on them: ``probe_r2_unseen`` from the
probe fit on the held-out source episodes; ``probe_r2_unseen_own``, a probe fit on part of
the unseen tasks' own episodes and scored on the others (are the frozen features useful on
a new task?), with ``probe_state_ceiling_unseen`` and ``probe_r2_unseen_own_of_ceiling``
where the unseen dataset records ``state`` (trees fit on its other episodes);
``probe_nn_ratio_unseen`` among the unseen tasks.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

from ..data.dataset import OfflineDataset
from ..diagnostics import (
    ceiling_fraction,
    cross_task_alignment,
    embed_rows,
    held_out_triplets,
    probe_split,
    split_episodes,
    state_ceiling,
    triplet_accuracy,
    value_probe,
)

__all__ = ["OnlineProbe"]

# the state ceiling depends on the data, the rows and the seed only: runs of one process
# (a study's sweep) on the same probe frames fit the trees once
_CEILINGS: dict[tuple, dict[str, Any]] = {}


def _ceiling(dataset: OfflineDataset, fit_rows: torch.Tensor, score_rows: torch.Tensor, seed: int) -> dict[str, Any]:
    if dataset.path is None:  # an in-memory dataset has no name to key it by
        return state_ceiling(dataset.data, fit_rows, score_rows, seed=seed)
    key = (str(dataset.path.resolve()), len(dataset), seed, fit_rows.numpy().tobytes(), score_rows.numpy().tobytes())
    if key not in _CEILINGS:
        _CEILINGS[key] = state_ceiling(dataset.data, fit_rows, score_rows, seed=seed)
    return _CEILINGS[key]


def _valued_frames(data, mask: torch.Tensor, per_task: int, generator: torch.Generator) -> torch.Tensor:
    """Up to ``per_task`` rows per task among ``mask & (mc_value > 0)``, drawn without
    replacement, in storage order."""
    mask = mask & (data["mc_value"] > 0)
    task = data["task"]
    picked = []
    for t in torch.unique(task[mask]).tolist():
        rows = (mask & (task == t)).nonzero().squeeze(1)
        picked.append(rows[torch.randperm(rows.numel(), generator=generator)[:per_task]])
    return torch.sort(torch.cat(picked)).values if picked else torch.empty(0, dtype=torch.long)


class OnlineProbe:
    """Held-out episodes of ``dataset`` and the value measures of an encoder on them.

    Args:
        dataset: the pretraining dataset, with values.
        held_out: the share of each task's episodes held out (at least two episodes of
            every task with three or more, one of a task with two).
        frames_per_task: valued frames embedded per task at each measurement.
        seed: seeds the split and the frames (not the training seed: runs with different
            seeds are measured on the same episodes).
        unseen: an optional dataset (with values) of tasks the encoder is not trained on.
        triplets: value-matched triplets drawn once among the held-out episodes for the
            triplet accuracy (0: not measured).
        v_thresh: their value window (the pretraining method's, where it has one).

    Calling the probe with an encoder embeds the held-out frames and returns the measures
    of the module docstring (``probe_r2``, ``probe_nn_ratio``, ``probe_triplet_acc``, ...)
    as floats; ``train_rows`` are the rows the training sampler may draw
    (:class:`~vep_torchrl.pretrain.Pretrainer` wraps its sampler in a
    :class:`~vep_torchrl.samplers.SubsetSampler` of them).

    Examples:
        >>> import torch
        >>> from vep_torchrl import ConvEncoder, OnlineProbe, make_toy_dataset
        >>> data = make_toy_dataset(num_tasks=2, episodes_per_task=6, track=5, max_steps=20, size=36)
        >>> data = data.add_values(gamma=0.95)
        >>> probe = OnlineProbe(data, held_out=0.5, frames_per_task=10, triplets=16)
        >>> probe.held_out_episodes, probe.rows.numel(), len(probe.triplets)
        (6, 20, 16)
        >>> bool(torch.isin(probe.rows, probe.train_rows).any())  # held-out frames are never trained on
        False
        >>> _ = torch.manual_seed(0)
        >>> figures = probe(ConvEncoder(1, 36, 8))
        >>> sorted(figures)  # the toy dataset records its state: the trees' ceiling is measured too
        ['probe_nn_ratio', 'probe_r2', 'probe_r2_of_ceiling', 'probe_state_ceiling',
         'probe_triplet_acc', 'probe_triplet_acc_cos']
        >>> 0.0 <= figures["probe_triplet_acc"] <= 1.0
        True
    """

    def __init__(self, dataset: OfflineDataset, *, held_out: float = 0.1, frames_per_task: int = 1000,
                 seed: int = 0, unseen: OfflineDataset | None = None, triplets: int = 2048, v_thresh: float = 0.1):
        if not 0.0 < float(held_out) < 1.0:
            raise ValueError(f"probe.held_out is the share of episodes held out, in (0, 1); got {held_out!r}.")
        if int(frames_per_task) != frames_per_task or frames_per_task < 10:
            raise ValueError(f"probe.frames_per_task must be an integer >= 10, got {frames_per_task!r}.")
        if int(triplets) != triplets or triplets < 0:
            raise ValueError(f"probe.triplets is how many held-out triplets to score (0: none), got {triplets!r}.")
        for name, ds in (("the pretraining dataset", dataset), ("probe.unseen", unseen)):
            if ds is not None and not ds.has_values:
                raise ValueError(f"the online probe measures how embeddings carry mc_value, and {name} has none: "
                                 "add values (`vep values PATH --gamma 0.95 --reset-on-reward`) or set probe.every=0.")
        data = dataset.data
        generator = torch.Generator().manual_seed(int(seed))
        # two held-out episodes per task at least: the probe is fit on some and scored on others
        held = split_episodes(data["episode"], data["task"], generator, float(held_out), minimum=2)
        if not held.any():
            raise ValueError("the online probe holds out whole episodes, and no task of the dataset has two or more: "
                             "collect more episodes or set probe.every=0.")
        self.dataset, self.unseen, self.seed = dataset, unseen, int(seed)
        self.train_rows = (~held).nonzero().squeeze(1)
        self.rows = _valued_frames(data, held, int(frames_per_task), generator)
        self.unseen_rows = None
        if unseen is not None:
            everything = torch.ones(len(unseen), dtype=torch.bool)
            self.unseen_rows = _valued_frames(unseen.data, everything, int(frames_per_task), generator)
        self.held_out_episodes = int(torch.unique(data["episode"][held]).numel())
        self.v_thresh, self.triplets, self.triplet_problem = float(v_thresh), None, None
        if triplets:
            try:
                self.triplets = held_out_triplets(dataset, held.nonzero().squeeze(1), int(triplets), v_thresh=self.v_thresh, seed=self.seed)
            except ValueError as err:  # e.g. too few held-out values for the window: said in the summary
                self.triplet_problem = str(err)
        # the state ceiling: fit once on the training episodes' valued frames, scored where probe_r2 is
        _, scored = probe_split(data["task"][self.rows], data["episode"][self.rows], torch.unique(data["task"][self.rows]).tolist(), seed=self.seed)
        self._ceiling_rows = (self.train_rows[data["mc_value"][self.train_rows] > 0], self.rows[scored])
        self.ceiling: dict[str, Any] | None = None
        if unseen is not None:
            u = unseen.data
            # unseen tasks and episodes get ids of their own, after the sources'
            self._unseen_ids = (u["task"][self.unseen_rows] + int(data["task"][self.rows].max()) + 1,
                                u["episode"][self.unseen_rows] + int(data["episode"][self.rows].max()) + 1)
            # the unseen ceiling: trees fit on every valued frame outside the episodes the probe scores
            _, scored = probe_split(*self._unseen_ids, torch.unique(self._unseen_ids[0]).tolist(), seed=self.seed)
            outside = ~torch.isin(u["episode"], u["episode"][self.unseen_rows[scored]]) & (u["mc_value"] > 0)
            self._unseen_ceiling_rows = (outside.nonzero().squeeze(1), self.unseen_rows[scored])
        self.unseen_ceiling: dict[str, Any] | None = None

    def config(self) -> dict[str, Any]:
        return {"held_out_episodes": self.held_out_episodes, "frames": int(self.rows.numel()),
                "unseen_frames": 0 if self.unseen_rows is None else int(self.unseen_rows.numel()), "seed": self.seed,
                "triplets": 0 if self.triplets is None else len(self.triplets), "v_thresh": self.v_thresh,
                "triplet_problem": self.triplet_problem, "state_ceiling": self.state_ceiling(),
                **({"state_ceiling_unseen": self.state_ceiling_unseen()} if self.unseen is not None else {})}

    def state_ceiling(self) -> dict[str, Any]:
        """The state ceiling on the probe's scored frames (computed at the first call)."""
        if self.ceiling is None:
            self.ceiling = _ceiling(self.dataset, *self._ceiling_rows, self.seed)
        return self.ceiling

    def state_ceiling_unseen(self) -> dict[str, Any]:
        """The state ceiling on the frames that ``probe_r2_unseen_own`` scores."""
        if self.unseen_ceiling is None:
            self.unseen_ceiling = _ceiling(self.unseen, *self._unseen_ceiling_rows, self.seed)
        return self.unseen_ceiling

    def __call__(self, encoder: nn.Module) -> dict[str, float]:
        data = self.dataset.data
        z = embed_rows(encoder, data, self.rows)
        value, task, episode = data["mc_value"][self.rows].float(), data["task"][self.rows], data["episode"][self.rows]
        sources = torch.unique(task).tolist()
        out = {"probe_nn_ratio": cross_task_alignment(z, value, task, seed=self.seed)["mean_ratio"]}
        if self.triplets is not None:
            rows, where = torch.unique(self.triplets, return_inverse=True)
            accuracy = triplet_accuracy(embed_rows(encoder, data, rows), where)
            out["probe_triplet_acc"], out["probe_triplet_acc_cos"] = accuracy["euclidean"], accuracy["cosine"]
        if self.unseen_rows is not None:
            u = self.unseen.data
            zu = embed_rows(encoder, u, self.unseen_rows)
            tu, eu = self._unseen_ids
            vu = u["mc_value"][self.unseen_rows].float()
            out["probe_nn_ratio_unseen"] = cross_task_alignment(zu, vu, tu, seed=self.seed)["mean_ratio"]
            own = value_probe(zu, vu, tu, eu, torch.unique(tu).tolist(), seed=self.seed)["r2_fit_tasks"]
            out["probe_r2_unseen_own"] = own
            ceiling = self.state_ceiling_unseen()
            if ceiling.get("available"):
                out["probe_state_ceiling_unseen"] = ceiling["r2"]
                out["probe_r2_unseen_own_of_ceiling"] = ceiling_fraction(own, ceiling)
            z, value, task, episode = torch.cat([z, zu]), torch.cat([value, vu]), torch.cat([task, tu]), torch.cat([episode, eu])
        probe = value_probe(z, value, task, episode, sources, seed=self.seed)
        out["probe_r2"] = probe["r2_fit_tasks"]
        ceiling = self.state_ceiling()
        if ceiling.get("available"):
            out["probe_state_ceiling"], out["probe_r2_of_ceiling"] = ceiling["r2"], ceiling_fraction(probe["r2_fit_tasks"], ceiling)
        if self.unseen_rows is not None:
            out["probe_r2_unseen"] = probe["r2_unseen_tasks"]
        return {k: float(v) if v is not None else math.nan for k, v in out.items()}
