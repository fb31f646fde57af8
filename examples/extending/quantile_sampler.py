"""A plugin with a sampler of its own: triplets matched by value *quantile* (docs/extending.md).

VEP's sampler pairs an anchor with a positive of another task whose Monte Carlo value lies
within ``v_thresh`` of it (paper Sec. III-B). Where tasks' values differ in scale, matching
by rank may suit better: here the anchor and the positive share a quantile bucket of their
own task's values, the negative lies in another bucket. The triplets train with the
paper's Eq. 1 (``TripletLoss``).

    vep pretrain --plugin examples/extending/quantile_sampler.py method=vep_quantile \\
        dataset=runs/toy run_dir=runs/vep_quantile sampler.quantiles=5
"""

from __future__ import annotations

import torch

from vep_torchrl.data.schema import TASK, VALUE
from vep_torchrl.losses import TripletLoss
from vep_torchrl.pretrain import Method, register_method
from vep_torchrl.samplers import IndexedSampler


class ValueQuantileSampler(IndexedSampler):
    """Anchor and positive from one value quantile of their tasks (different tasks); the
    negative from any other quantile. Frames of value 0 are never drawn.

    Args:
        quantiles: buckets per task (10: deciles).
        **kwargs: the base's settings (``draw_ahead``), passed on so configs may set them.
    """

    def __init__(self, quantiles: int = 10, **kwargs):
        super().__init__(**kwargs)
        if isinstance(quantiles, bool) or not isinstance(quantiles, int) or quantiles < 2:
            raise ValueError(f"sampler.quantiles must be an integer >= 2, got {quantiles!r}.")
        self.quantiles = quantiles

    def config(self) -> dict:
        # the base's settings too: dumps/loads and run records compare the whole configuration
        return {**super().config(), "quantiles": self.quantiles}

    def _build(self, data, storage):
        # data: the storage's rows as one flat [N] TensorDict; under the online probe only the
        # training rows, without "pixels" (the rows returned by _draw index this data)
        value, task = data.get(VALUE).reshape(-1).float(), data.get(TASK).reshape(-1).long()
        rows = (value > 0).nonzero().squeeze(-1)  # value 0: no reward ahead, nothing to match
        value, task = value[rows], task[rows]
        bucket = torch.empty_like(task)
        for t in task.unique():
            mine = (task == t).nonzero().squeeze(-1)
            rank = value[mine].argsort().argsort()  # 0 .. n-1 within the task
            bucket[mine] = rank * self.quantiles // len(mine)
        # rows sorted by (bucket, task): each bucket and each (bucket, task) is one contiguous run
        order = (bucket * (int(task.max()) + 1) + task).argsort(stable=True)
        rows, task, bucket = rows[order], task[order], bucket[order]
        bucket_start = torch.searchsorted(bucket, bucket, side="left")
        bucket_size = torch.searchsorted(bucket, bucket, side="right") - bucket_start
        key = bucket * (int(task.max()) + 1) + task
        own_start = torch.searchsorted(key, key, side="left")
        own_size = torch.searchsorted(key, key, side="right") - own_start
        anchors = (bucket_size - own_size > 0).nonzero().squeeze(-1)  # a positive of another task exists
        if len(anchors) == 0:
            raise ValueError("no value quantile holds frames of two tasks: ValueQuantileSampler needs at least two "
                             "tasks with rewarded frames.")
        return {"rows": rows, "bucket": bucket, "bucket_start": bucket_start, "bucket_size": bucket_size,
                "own_start": own_start, "own_size": own_size, "anchors": anchors}

    def _draw(self, ix, batch_size, generator):
        u = torch.rand(3, batch_size, dtype=torch.float64, generator=generator)
        a = ix["anchors"][(u[0] * len(ix["anchors"])).long()]
        # positive: uniform over the anchor's bucket minus its own task's run
        start, size, own, own_size = ix["bucket_start"][a], ix["bucket_size"][a], ix["own_start"][a], ix["own_size"][a]
        k = (u[1] * (size - own_size)).long()
        p = start + k + torch.where(start + k >= own, own_size, 0)
        # negative: uniform over every other bucket
        k = (u[2] * (len(ix["rows"]) - size)).long()
        n = k + torch.where(k >= start, size, 0)
        index = torch.stack([ix["rows"][a], ix["rows"][p], ix["rows"][n]], -1)  # [B, 3]: anchor, positive, negative
        return index, {"quantile": ix["bucket"][a]}  # [B] info: the buffer broadcasts it over the triplet


register_method(Method(
    "vep_quantile", ValueQuantileSampler, TripletLoss, {"quantiles": 10}, {"margin": 1.0}, needs_values=True,
    description="triplets matched by value quantile across tasks + Eq. 1 (examples/extending/quantile_sampler.py)",
), replace=True)
