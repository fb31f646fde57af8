"""Triplet loss, paper Eq. 1 (Schroff et al. 2015): the loss of VEP and its baselines but VIP."""

from __future__ import annotations

import numbers
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from ..config_checks import check_number
from ..data.schema import EPISODE, PIXELS, STEP, VALUE
from .base import EmbeddingLoss, in_open_unit

__all__ = ["MINE_BY", "MINING", "VALUE_MATCH", "TripletLoss", "pair_distance", "pairwise_distance"]

#: the in-batch mining choices of :class:`TripletLoss` ("none": the sampler's triplets only)
MINING = ("none", "batch_all", "semi_hard", "hardest")
#: what makes two frames of a batch a positive pair when mining: near values, or near time steps
MINE_BY = ("value", "time")
#: how mining by value reads v_thresh: a fixed window, or a share of the larger value
VALUE_MATCH = ("absolute", "relative")


def pair_distance(a: torch.Tensor, b: torch.Tensor, distance: str) -> torch.Tensor:
    """Distance of paired embeddings along the last dimension."""
    if distance == "squared_euclidean":
        return (a - b).pow(2).sum(-1)
    if distance == "euclidean":
        return (a - b).norm(dim=-1)
    if distance == "cosine":
        return 1.0 - F.cosine_similarity(a, b, dim=-1)
    raise ValueError(f"distance must be 'squared_euclidean', 'euclidean' or 'cosine', got {distance!r}.")


def pairwise_distance(z: torch.Tensor, distance: str) -> torch.Tensor:
    """``[N, N]`` distances between all rows of ``z [N, D]``, as :func:`pair_distance` defines them.

    Never builds ``[N, N, D]``. Euclidean distances come from differences, not from the
    Gram matrix, whose cancellation loses the small distances between near frames (squared
    ones are within a rounding of :func:`pair_distance`'s); at a zero distance (a frame
    with itself) the gradient is 0, as for ``norm``.
    """
    if distance == "cosine":
        unit = F.normalize(z, dim=-1, eps=1e-8)
        return 1.0 - unit @ unit.T
    d = torch.cdist(z, z, compute_mode="donot_use_mm_for_euclid_dist")
    if distance == "squared_euclidean":
        return d.pow(2)
    if distance == "euclidean":
        return d
    raise ValueError(f"distance must be 'squared_euclidean', 'euclidean' or 'cosine', got {distance!r}.")


def _count_below(keys: torch.Tensor, member: torch.Tensor, queries: torch.Tensor, *, or_equal: bool) -> torch.Tensor:
    """``out[a, k]``: how many ``j`` with ``member[a, j]`` have ``keys[a, j] < queries[a, k]``
    (``<=`` with ``or_equal``), by binary search in each row's sorted keys: O(N^2 log N)."""
    ordered = torch.where(member, keys, torch.inf).sort(dim=1).values  # non-members sort last, never below
    return torch.searchsorted(ordered, queries.contiguous(), right=or_equal, out_int32=True)


@dataclass
class _Mined:
    """What a mining rule selected: the hinge sum (with its graph) and detached figures."""

    hinge_sum: torch.Tensor
    mined: torch.Tensor  # triplets selected
    active: torch.Tensor  # of those, with a hinge > 0
    positive_sum: torch.Tensor  # sum of d(a, p) over the selected triplets
    negative_sum: torch.Tensor


def _batch_all(d: torch.Tensor, pos: torch.Tensor, neg: torch.Tensor, margin: float) -> _Mined:
    """Every valid ``(a, p, n)``, without building them.

    The hinge is linear in ``d`` where it is positive, so the sum of the active hinges is
    ``sum_ap c_ap d_ap - sum_an c_an d_an + margin * K``: ``c_ap`` counts the negatives
    that make ``(a, p, n)`` active, ``c_an`` the positives. Both counts compare the same
    two floats, ``d_an < d_ap + margin``, so they add up to the same ``K``; the gradient is
    that of the cube's hinges.
    """
    dd = d.detach()
    upper = dd + margin
    n_pos, n_neg = pos.sum(1, keepdim=True), neg.sum(1, keepdim=True)
    per_positive = torch.where(pos, _count_below(dd, neg, upper, or_equal=False), 0)
    per_negative = torch.where(neg, n_pos - _count_below(upper, pos, dd, or_equal=True), 0)
    active = per_positive.sum()
    hinge_sum = ((per_positive - per_negative).to(d.dtype) * d).sum() + margin * active.to(d.dtype)
    # every positive pair meets every negative of its anchor
    return _Mined(hinge_sum, (n_pos * n_neg).sum(), active,
                  (dd * pos * n_neg).sum(), (dd * neg * n_pos).sum())


def _semi_hard(d: torch.Tensor, pos: torch.Tensor, neg: torch.Tensor, margin: float) -> _Mined:
    """FaceNet's semi-hard negatives, ``d_ap < d_an < d_ap + margin``, of every positive
    pair; a pair with none takes its anchor's nearest negative.

    Semi-hard triplets are active by definition, so their hinges sum as in
    :func:`_batch_all`, with counts from two binary searches per side.
    """
    dd = d.detach()
    upper = dd + margin
    # where d_ap + margin rounds to d_ap the band is empty; leaving such pairs out of both
    # sides keeps each side's count of a triplet exact, so both sides count the same ones
    banded = pos & (upper > dd)
    per_positive = torch.where(
        banded, _count_below(dd, neg, upper, or_equal=False) - _count_below(dd, neg, dd, or_equal=True), 0
    )
    per_negative = torch.where(
        neg, _count_below(dd, banded, dd, or_equal=False) - _count_below(upper, banded, dd, or_equal=True), 0
    )
    semi_hard = per_positive.sum()
    hinge_sum = ((per_positive - per_negative).to(d.dtype) * d).sum() + margin * semi_hard.to(d.dtype)
    alone = pos & (per_positive == 0) & neg.any(1, keepdim=True)
    nearest = torch.where(neg, d, torch.inf).min(1, keepdim=True).values
    fallback_ap, fallback_an = d[alone], nearest.expand_as(d)[alone]
    fallback = (fallback_ap - fallback_an + margin).clamp_min(0.0)
    return _Mined(
        hinge_sum + fallback.sum(),
        semi_hard + alone.sum(),
        semi_hard + (fallback > 0).sum(),
        (dd * per_positive).sum() + fallback_ap.detach().sum(),
        (dd * per_negative).sum() + fallback_an.detach().sum(),
    )


def _hardest(d: torch.Tensor, pos: torch.Tensor, neg: torch.Tensor, margin: float) -> _Mined:
    """Batch-hard (Hermans et al. 2017): per anchor, its farthest positive and nearest negative."""
    anchors = pos.any(1) & neg.any(1)
    farthest = torch.where(pos, d, -torch.inf).max(1).values[anchors]
    nearest = torch.where(neg, d, torch.inf).min(1).values[anchors]
    hinge = (farthest - nearest + margin).clamp_min(0.0)
    return _Mined(hinge.sum(), anchors.sum(), (hinge > 0).sum(), farthest.detach().sum(), nearest.detach().sum())


_MINERS = {"batch_all": _batch_all, "semi_hard": _semi_hard, "hardest": _hardest}


def _check_radii(d_thresh, neg_radius) -> None:
    def whole(x) -> bool:
        return isinstance(x, numbers.Integral) and not isinstance(x, bool)

    if not (whole(d_thresh) and d_thresh >= 1):
        raise ValueError(f"mine_by='time' needs d_thresh, the largest step distance of a positive pair, an integer >= 1; got {d_thresh!r}.")
    if neg_radius is not None and not (whole(neg_radius) and neg_radius >= d_thresh):
        raise ValueError(f"neg_radius must be an integer >= d_thresh={d_thresh} (negatives lie farther than the positives) "
                         f"or None (= d_thresh); got {neg_radius!r}.")


class TripletLoss(EmbeddingLoss):
    """``mean(max(0, d(z_an, z_ps) - d(z_an, z_ng) + margin))`` over ``[B, 3]`` triplets (Eq. 1).

    Eq. 1 sums over the batch; the mean keeps the learning rate independent of the batch
    size. ``distance``: ``"squared_euclidean"`` (Eq. 1, default), ``"euclidean"`` or
    ``"cosine"`` (``1 - cos``, the "other metrics" the paper mentions). A ``[B, S, 3]``
    batch counts as ``B * S`` triplets. ``normalize=True`` L2-normalises the embeddings
    first (FaceNet's choice, which bounds squared distances by 4, so a margin of 0.2 means
    the same on every encoder).

    **In-batch mining by value** (``mining`` other than ``"none"``). Eq. 1 over the sampler's
    ``B`` triplets gives ``B`` terms a step, and on Atari frames it barely learned its own
    objective (held-out triplet accuracy 53%, chance 50%). Mining forms Eq. 1's terms among
    *all* frames of the batch (about 130,000 for ``B = 32``), matched by their Monte Carlo
    values (``"mc_value"``, which the samplers' batches carry) rather than by the sampler's
    roles: ``(a, p)`` is a positive pair when ``|v_a - v_p| <= v_thresh`` (``a != p``), ``n``
    a negative of ``a`` when ``|v_a - v_n| > v_thresh`` (Hermans et al. 2017, "In defense
    of the triplet loss", with value distance in place of labels). The sampler's own triplet
    need not be one: its anchor and positive lie within ``v_thresh`` of ``g``, so up to
    ``2 * v_thresh`` of each other.

    ``value_match="relative"`` reads ``v_thresh`` as a share of the larger value instead:
    ``|v_a - v_p| <= v_thresh * max(v_a, v_p)``. Most frames lie far from a reward, so most
    values are small, and a window of fixed width spans very different frames there: with
    values ``gamma^k`` (``k`` steps to the next reward, per reward segment) a window of 0.1
    around 0.15 holds frames 27 to 58 steps from a reward at gamma 0.95, around 0.9 frames 0
    to 4 steps from it. A relative window is the same number of steps wide at every value
    (``v_thresh=0.3``: within 7 steps at gamma 0.95).

    - ``"batch_all"``: every valid ``(a, p, n)``; the loss is the mean hinge over the
      *active* ones (hinge > 0, Hermans et al.'s BA+), so the gradient does not fade as most
      triplets become easy. ``mean_hinge`` is the mean over all valid ones.
    - ``"semi_hard"``: for each positive pair, its negatives with
      ``d(a, p) < d(a, n) < d(a, p) + margin`` (FaceNet), each a triplet, or, when it has
      none, its anchor's nearest negative; the loss is the mean hinge over these triplets.
    - ``"hardest"``: per anchor, its farthest positive and nearest negative (batch-hard);
      the loss is the mean hinge over the anchors that have both.

    ``mine_by="time"`` mines the same way for the time-contrastive baseline (TCN), so it can
    be compared with mined VEP on equal terms: ``(a, p)`` is a positive pair when both lie in
    one episode at most ``d_thresh`` steps apart, ``n`` a negative of ``a`` when it lies in
    another episode or more than ``neg_radius`` steps away in the same one (Sermanet et al.'s
    TCN mines semi-hard negatives the same way, with ``pos_radius`` 6 and ``neg_radius`` 12).

    Memory is O(N^2) for ``N`` frames, in the forward and the backward pass: the ``N x N``
    distances are computed once, and the cube of ``(a, p, n)`` is never built. The active
    hinges sum to a linear function of the distances whose weights (how many active triplets
    each pair takes part in) come from binary searches in each anchor's sorted distances,
    O(N^2 log N); the loss and its gradient equal those of the cube's hinges.

    Returns ``loss_triplet``, the mean anchor-positive / anchor-negative distances and the
    share of triplets that still violate the margin. With mining, these are over the mined
    triplets, and the outputs add ``valid_triplets`` (valid ``(a, p, n)`` in the batch),
    ``mined_triplets``, ``active_triplets`` (mined with hinge > 0) and ``mean_hinge`` (over
    the mined triplets). A batch with no triplet to mine gives a zero loss that keeps its
    graph (a zero gradient, so the optimiser step runs), ``mined_triplets`` 0 and NaN for
    the means and the share.

    Args:
        encoder: the :class:`~vep_torchrl.models.ImageEncoder` (any module mapping frames
            to embeddings).
        margin: the hinge's margin (>= 0).
        distance: see above.
        mining: ``"none"`` (the sampler's triplets, default), ``"batch_all"``,
            ``"semi_hard"`` or ``"hardest"``.
        mine_by: ``"value"`` (default) or ``"time"``, see above.
        value_match: mining by value: ``"absolute"`` (default) or ``"relative"``, see above.
        v_thresh: the largest value distance of a positive pair, in (0, 1); used by mining
            by value only. 0.1 is the VEP sampler's window in the registered methods; set it
            with the sampler's (``loss.v_thresh`` beside ``sampler.v_thresh``), they do not
            follow each other.
        d_thresh: mining by time: the largest step distance of a positive pair (>= 1).
        neg_radius: mining by time: negatives in the anchor's episode lie farther than this
            many steps (``None``: ``d_thresh``).
        normalize: L2-normalise the embeddings before distances.

    Examples:
        Two triplets of 2-d embeddings (an identity "encoder" takes them as its frames):
        the first is easy (``d_ap = 1``, ``d_an = 4``: hinge 0), the second violates the
        margin (``d_ap = 4``, ``d_an = 1``: hinge ``4 - 1 + 1 = 4``), so the mean is 2.

        >>> import torch
        >>> import torch.nn.functional as F
        >>> from tensordict import TensorDict
        >>> from vep_torchrl import TripletLoss
        >>> loss = TripletLoss(torch.nn.Identity(), margin=1.0)
        >>> batch = TensorDict({"pixels": torch.tensor([[[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]],
        ...                                             [[0.0, 0.0], [0.0, 2.0], [1.0, 0.0]]])}, [2, 3])
        >>> out = loss(batch)
        >>> out["loss_triplet"].item(), out["active_share"].item()
        (2.0, 0.5)

        With ``distance="euclidean"`` it is torch's own triplet margin loss:

        >>> z = torch.randn(8, 3, 16, generator=torch.Generator().manual_seed(0))
        >>> out = TripletLoss(torch.nn.Identity(), distance="euclidean")(TensorDict({"pixels": z}, [8, 3]))
        >>> expected = F.triplet_margin_loss(z[:, 0], z[:, 1], z[:, 2], margin=1.0)
        >>> bool(torch.isclose(out["loss_triplet"], expected, atol=1e-4))
        True

        On a sampler's batch of frames, mining every valid triplet by value
        (``|v_a - v_p| <= v_thresh < |v_a - v_n|``):

        >>> from vep_torchrl import ConvEncoder, ValueTripletSampler, make_toy_dataset
        >>> data = make_toy_dataset(num_tasks=2, episodes_per_task=5)
        >>> data = data.add_values(gamma=0.95, reset_on_reward=True)
        >>> rb = data.as_replay_buffer(ValueTripletSampler(v_thresh=0.1), batch_size=16,
        ...                            generator=torch.Generator().manual_seed(0))
        >>> batch = rb.sample()
        >>> _ = torch.manual_seed(0)
        >>> loss = TripletLoss(ConvEncoder(embed_dim=8), mining="batch_all", v_thresh=0.1, normalize=True)
        >>> out = loss(batch)
        >>> v = batch["mc_value"].reshape(-1)
        >>> near = (v[:, None] - v[None, :]).abs() <= 0.1
        >>> valid = ((near.sum(1) - 1) * (~near).sum(1)).sum()  # positives (not itself) x negatives
        >>> out["valid_triplets"].item() == valid.item(), out["loss_triplet"].item() > 0
        (True, True)
        >>> out["loss_triplet"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        pixels: NestedKey = PIXELS
        value: NestedKey = VALUE
        episode: NestedKey = EPISODE
        step: NestedKey = STEP

    def __init__(
        self,
        encoder,
        *,
        margin: float = 1.0,
        distance: Literal["squared_euclidean", "euclidean", "cosine"] = "squared_euclidean",
        mining: Literal["none", "batch_all", "semi_hard", "hardest"] = "none",
        mine_by: Literal["value", "time"] = "value",
        value_match: Literal["absolute", "relative"] = "absolute",
        v_thresh: float = 0.1,
        d_thresh: int = 1,
        neg_radius: int | None = None,
        normalize: bool = False,
    ):
        super().__init__(encoder)
        check_number("margin", margin, low=0)  # nan or inf was a loss of nan at step 0
        pair_distance(torch.zeros(1, 1), torch.zeros(1, 1), distance)  # validates the name
        if mining not in MINING:
            raise ValueError(f"mining must be one of {MINING}, got {mining!r}.")
        if mine_by not in MINE_BY:
            raise ValueError(f"mine_by must be one of {MINE_BY}, got {mine_by!r}.")
        if value_match not in VALUE_MATCH:
            raise ValueError(f"value_match must be one of {VALUE_MATCH}, got {value_match!r}.")
        if mining != "none" and mine_by == "time":
            _check_radii(d_thresh, neg_radius)
        if mining != "none" and mine_by == "value" and not in_open_unit(v_thresh):
            raise ValueError(
                f"mining={mining!r} needs v_thresh in (0, 1): frames within v_thresh of each other in value "
                f"are positives, frames farther apart negatives (values lie in (0, 1]). Set it, e.g. "
                f"v_thresh=0.1 (loss.v_thresh=0.1 in a config); got {v_thresh!r}."
            )
        if not isinstance(normalize, bool):
            raise ValueError(f"normalize must be true or false, got {normalize!r}.")
        self.margin = float(margin)
        self.distance = distance
        self.mining = mining
        self.mine_by = mine_by
        self.value_match = value_match
        self.v_thresh = v_thresh
        self.d_thresh = d_thresh
        self.neg_radius = d_thresh if neg_radius is None else neg_radius
        self.normalize = normalize

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        z = self.embed(tensordict, 3)
        if self.normalize:
            z = F.normalize(z, dim=-1)
        if self.mining != "none":
            return self._mine(z, *self._pairs(tensordict, z.shape[:-1].numel()))
        anchor, positive, negative = z.unbind(-2)
        d_pos = pair_distance(anchor, positive, self.distance)
        d_neg = pair_distance(anchor, negative, self.distance)
        hinge = (d_pos - d_neg + self.margin).clamp_min(0.0)
        return TensorDict(
            {
                "loss_triplet": hinge.mean(),
                "distance_positive": d_pos.mean().detach(),
                "distance_negative": d_neg.mean().detach(),
                "active_share": (hinge > 0).float().mean().detach(),
            },
            batch_size=[],
        )

    def _entry(self, tensordict: TensorDictBase, key: NestedKey, frames: int, why: str) -> torch.Tensor:
        if key not in tensordict.keys(include_nested=True):
            raise ValueError(f"TripletLoss(mining={self.mining!r}, mine_by={self.mine_by!r}) {why} and the batch has no {key!r}: {self._missing_hint(key)}")
        return tensordict.get(key).reshape(frames)

    def _missing_hint(self, key: NestedKey) -> str:
        if self.mine_by == "value":
            return ("the dataset holds no values. Add them (`vep values DATA --gamma 0.95 --reset-on-reward`, or "
                    "OfflineDataset.add_values(gamma=0.95, reset_on_reward=True)), or train with mining='none' (loss.mining=none).")
        return f"batches must carry each frame's {key!r} (an OfflineDataset's do), or train with mining='none' (loss.mining=none)."

    def _pairs(self, tensordict: TensorDictBase, frames: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``[N, N]`` masks of the batch's positive pairs and of each anchor's negatives."""
        if self.mine_by == "value":
            values = self._entry(tensordict, self.tensor_keys.value, frames, "matches the batch's frames by their Monte Carlo values")
            gap = (values[:, None] - values[None, :]).abs()
            width = self.v_thresh * torch.maximum(values[:, None], values[None, :]) if self.value_match == "relative" else self.v_thresh
            near = gap <= width
            far = ~near
        else:
            why = "matches the batch's frames by their episodes and time steps"
            episode = self._entry(tensordict, self.tensor_keys.episode, frames, why)
            step = self._entry(tensordict, self.tensor_keys.step, frames, why)
            same = episode[:, None] == episode[None, :]
            gap = (step[:, None] - step[None, :]).abs()
            near, far = same & (gap <= self.d_thresh), ~same | (gap > self.neg_radius)
        itself = torch.eye(frames, dtype=torch.bool, device=near.device)
        return near & ~itself, far

    def _mine(self, z: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor) -> TensorDict:
        z = z.reshape(-1, z.shape[-1])
        d = pairwise_distance(z, self.distance)
        found = _MINERS[self.mining](d, positive, negative, self.margin)
        # an empty selection divides a zero sum (with its graph) by 1
        terms = found.active if self.mining == "batch_all" else found.mined
        mined = found.mined.to(d.dtype)
        return TensorDict(
            {
                "loss_triplet": found.hinge_sum / terms.clamp_min(1),
                "distance_positive": found.positive_sum / mined,
                "distance_negative": found.negative_sum / mined,
                "active_share": found.active / mined,
                "mean_hinge": found.hinge_sum.detach() / mined,
                "valid_triplets": (positive.sum(1) * negative.sum(1)).sum(),
                "mined_triplets": found.mined,
                "active_triplets": found.active,
            },
            batch_size=[],
        )
