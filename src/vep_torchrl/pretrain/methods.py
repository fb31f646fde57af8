"""Pretraining methods: a sampler, a loss and their defaults, registered by name.

``vep`` (paper Sec. IV, Eq. 1 over every value-matched triplet of the batch), ``vep_eq1``
(Eq. 1 over the sampler's triplets, as written), ``vep_infonce`` (Eq. 2), ``vep_temporal``
(the authors' code), ``tcn``, ``vip``, ``som`` and ``vr`` (value regression). Add one with :func:`register_method`; every default can be overridden from a
config (``sampler:`` and ``loss:`` sections, e.g. ``loss.mining=batch_all`` for any method
built on :class:`~vep_torchrl.losses.TripletLoss`, ``loss.mine_by=time`` for TCN,
``loss.match=value`` for ``vep_temporal``) and is recorded in the checkpoint.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from torchrl.data import RandomSampler
from torchrl.data.replay_buffers import Sampler
from torchrl.objectives import LossModule

from ..losses import ContrastiveLoss, InfoNCELoss, TripletLoss, ValueRegressionLoss, VIPLoss
from ..models.encoders import ImageEncoder
from ..samplers import (
    OccupancySampler,
    TemporalValueSampler,
    TimeContrastiveSampler,
    ValueTripletSampler,
    VIPSampler,
)

__all__ = ["METHODS", "Method", "get_method", "register_method"]


@dataclass(frozen=True)
class Method:
    """How to pretrain: ``sampler(**sampler_kwargs)`` feeds ``loss(encoder, **loss_kwargs)``.

    Attributes:
        name: the registry key (``method:`` in configs, ``--method`` on the command line).
        sampler: a callable building the replay-buffer sampler from keyword arguments.
        loss: a callable ``(encoder, **kwargs) -> LossModule``.
        sampler_kwargs, loss_kwargs: the defaults.
        needs_values: whether the dataset must hold Monte Carlo values.
        description: one line for ``vep pretrain --list``.

    ``make_sampler(**overrides)`` and ``make_loss(encoder, **overrides)`` build the two
    over the defaults (a config's ``sampler:`` and ``loss:`` sections are the overrides).

    Examples:
        >>> from vep_torchrl import ConvEncoder, Method, TripletLoss, ValueTripletSampler
        >>> method = Method("vep_margin", ValueTripletSampler, TripletLoss, {"v_thresh": 0.05},
        ...                 {"margin": 0.5}, needs_values=True, description="Eq. 1, margin 0.5")
        >>> method.make_sampler().v_thresh, method.make_sampler(v_thresh=0.1).v_thresh
        (0.05, 0.1)
        >>> loss = method.make_loss(ConvEncoder(1, 36, 8))
        >>> type(loss).__name__, loss.margin
        ('TripletLoss', 0.5)
    """

    name: str
    sampler: Callable[..., Sampler]
    loss: Callable[..., LossModule]
    sampler_kwargs: dict[str, Any] = field(default_factory=dict)
    loss_kwargs: dict[str, Any] = field(default_factory=dict)
    needs_values: bool = False
    description: str = ""

    def make_sampler(self, **overrides: Any) -> Sampler:
        return self.sampler(**{**self.sampler_kwargs, **overrides})

    def make_loss(self, encoder: ImageEncoder, **overrides: Any) -> LossModule:
        return self.loss(encoder, **{**self.loss_kwargs, **overrides})


METHODS: dict[str, Method] = {}


def register_method(method: Method, *, replace: bool = False) -> Method:
    """Add ``method`` to the registry (``replace=True`` to redefine an existing name).

    A registered method is known to every command by its name (``method=NAME``, an
    experiment's ``methods:``); a plugin module registers it when imported
    (docs/extending.md).

    Args:
        method: the :class:`Method` to add, under ``method.name``.
        replace: redefine a method of that name instead of refusing it.

    Returns:
        ``method``.

    Examples:
        >>> from vep_torchrl.pretrain import METHODS, Method, get_method, register_method
        >>> vep = get_method("vep")
        >>> wide = Method("vep_wide", vep.sampler, vep.loss, {"v_thresh": 0.2},
        ...               {**vep.loss_kwargs, "v_thresh": 0.2}, needs_values=True)
        >>> register_method(wide, replace=True) is wide  # replace=True: the example can run twice
        True
        >>> get_method("vep_wide") is wide
        True
        >>> register_method(wide)
        Traceback (most recent call last):
        ...
        ValueError: a method named 'vep_wide' exists already; pass replace=True to redefine it.
        >>> del METHODS["vep_wide"]  # unregistered again
    """
    if method.name in METHODS and not replace:
        raise ValueError(f"a method named {method.name!r} exists already; pass replace=True to redefine it.")
    METHODS[method.name] = method
    return method


def get_method(name: str) -> Method:
    """The registered :class:`Method` ``name``; raises ``KeyError`` listing the known ones.

    Args:
        name: a method's name (``vep``, ``vep_eq1``, ``vep_infonce``, ``vep_temporal``,
            ``tcn``, ``vip``, ``som``, ``vr`` or one added with :func:`register_method`).

    Returns:
        The method.

    Examples:
        >>> from vep_torchrl.pretrain import get_method
        >>> vep = get_method("vep")
        >>> vep.sampler.__name__, vep.loss.__name__, vep.needs_values, vep.sampler_kwargs
        ('ValueTripletSampler', 'TripletLoss', True, {'v_thresh': 0.1})
        >>> get_method("tcn").needs_values
        False
        >>> get_method("vepp")
        Traceback (most recent call last):
        ...
        KeyError: "unknown method 'vepp'; known: ..."
    """
    if name not in METHODS:
        raise KeyError(f"unknown method {name!r}; known: {', '.join(sorted(METHODS))} (add one with register_method in a "
                       "module and load it with --plugin MODULE or plugins: [MODULE]; docs/extending.md).")
    return METHODS[name]


for _method in (
    # v_thresh 0.1: the authors' Oct 2023 runs, inside the paper's ablation range 0.03-0.15.
    # Eq. 1 over the sampler's 32 triplets barely learned its own objective on Atari frames
    # (held-out triplet accuracy 53%); Eq. 1 over every value-matched triplet among the
    # batch's frames, on FaceNet's normalised embeddings and margin, overtook value
    # regression on the same budget. Unsquared distances (Hermans et al. 2017) learned as
    # well and, unlike squared ones, did not collapse on a few thousand frames with Adam at
    # beta1 0.5 (docs/study_atari.md has the search)
    Method("vep", ValueTripletSampler, TripletLoss, {"v_thresh": 0.1},
           {"mining": "batch_all", "distance": "euclidean", "normalize": True, "margin": 0.2, "v_thresh": 0.1}, True,
           "value-matched triplets + Eq. 1 over every value-matched triplet among the batch's frames (mined by value)"),
    Method("vep_eq1", ValueTripletSampler, TripletLoss, {"v_thresh": 0.1}, {"margin": 1.0}, True,
           "paper Eq. 1 as written: the sampler's value-matched triplets + squared-Euclidean triplet loss, margin 1"),
    Method("vep_infonce", ValueTripletSampler, InfoNCELoss, {"v_thresh": 0.1}, {"temperature": 0.1}, True,
           "value-matched triplets across tasks + InfoNCE with in-batch negatives (paper Eq. 2)"),
    Method("vep_temporal", TemporalValueSampler, ContrastiveLoss, {"v_thresh": 0.1, "max_len": 1}, {}, True,
           "the authors' code: temporal value-matched tuples + margin pair loss"),
    Method("tcn", TimeContrastiveSampler, TripletLoss, {"d_thresh": 2}, {"margin": 1.0}, False,
           "time-contrastive triplets (positive within d_thresh steps) + triplet loss"),
    Method("vip", VIPSampler, VIPLoss, {}, {}, False, "VIP's (start, goal, t, t+1) tuples + VIP objective"),
    Method("som", OccupancySampler, TripletLoss, {"gamma": 0.9}, {"margin": 1.0}, False,
           "state-occupancy triplets (truncated geometric positive) + triplet loss"),
    Method("vr", RandomSampler, ValueRegressionLoss, {}, {}, True,
           "value regression: encoder + linear head on mc_value (head dropped)"),
):
    register_method(_method)
