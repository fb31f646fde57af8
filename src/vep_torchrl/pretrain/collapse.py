"""Collapse detection: notice when every frame embeds to nearly one point.

A contrastive objective whose matched frames cannot be told apart from its unmatched ones
(value-matched frames of different games whose value the frames do not show) has a
constant embedding as its optimum: the triplet loss (Eq. 1) then sits at its margin and
InfoNCE (Eq. 2) at the log of its candidate count, while the run looks healthy. The
:class:`CollapseMonitor` measures the spread of a batch's embeddings at every logging step,
relative to the spread of the first batch before any update, in two geometries: raw
(the squared-Euclidean triplet loss) and L2-normalised (cosine losses, InfoNCE, the
authors' pair loss). A run has collapsed when either ratio stays below ``min_spread`` for
``patience`` consecutive measurements.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F

__all__ = ["CollapseMonitor", "CollapseWarning", "embedding_spread"]


class CollapseWarning(UserWarning):
    """Pretraining embeds every frame to nearly the same point.

    :class:`~vep_torchrl.pretrain.Pretrainer` warns it once, when its
    :class:`CollapseMonitor` fires (with ``on_collapse="stop"`` the run also ends there);
    the standard :mod:`warnings` filters select it by class.

    Examples:
        >>> import warnings
        >>> from vep_torchrl import CollapseWarning
        >>> issubclass(CollapseWarning, UserWarning)
        True
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     warnings.warn("pretraining collapsed at step 50", CollapseWarning)
        >>> caught[0].category.__name__, str(caught[0].message)
        ('CollapseWarning', 'pretraining collapsed at step 50')
        >>> with warnings.catch_warnings():
        ...     warnings.simplefilter("error", CollapseWarning)  # a collapse raises instead
        ...     warnings.warn("pretraining collapsed at step 50", CollapseWarning)
        Traceback (most recent call last):
        ...
        vep_torchrl.pretrain.collapse.CollapseWarning: pretraining collapsed at step 50
    """


def embedding_spread(z: torch.Tensor) -> dict[str, float]:
    """Spread figures of ``[..., D]`` embeddings: the mean per-dimension standard deviation
    (``embedding_std``), the mean pairwise Euclidean distance (``pairwise_distance``) and the
    same between L2-normalised embeddings (``direction_distance``, in ``[0, 2]``), in float64
    on the CPU whatever device ``z`` is on (MPS has no float64)."""
    z = z.detach().reshape(-1, z.shape[-1]).to("cpu", torch.float64)
    if z.shape[0] < 2:
        raise ValueError(f"the spread of embeddings needs at least two of them, got {z.shape[0]}.")
    return {
        "embedding_std": float(z.std(0).mean()),
        "pairwise_distance": float(torch.pdist(z).mean()),
        "direction_distance": float(torch.pdist(F.normalize(z, dim=-1)).mean()),
    }


class CollapseMonitor:
    """Tracks embedding spread against its value at the start of the run.

    Args:
        min_spread: the ratio (to the first batch's spread) below which a measurement
            counts as collapsed, in either geometry.
        patience: consecutive collapsed measurements before the run is declared collapsed.

    ``update`` returns the logged figures: the raw ones of :func:`embedding_spread` and
    ``spread_ratio`` / ``direction_ratio``, the pairwise distances over the reference's.
    ``set_reference`` measures the first batch (before any update); ``collapsed`` and
    ``collapsed_at`` say whether and at which step the rule fired.

    Examples:
        >>> import torch
        >>> from vep_torchrl import CollapseMonitor
        >>> z = torch.randn(64, 8, generator=torch.Generator().manual_seed(0))
        >>> monitor = CollapseMonitor(min_spread=0.2, patience=2)
        >>> monitor.set_reference(z)
        >>> figures = monitor.update(10, z)
        >>> figures["spread_ratio"], figures["direction_ratio"], monitor.collapsed
        (1.0, 1.0, False)
        >>> near_one_point = z.mean(0) + 0.01 * z  # the batch shrunk 100 times around its mean
        >>> figures = monitor.update(20, near_one_point)
        >>> round(figures["spread_ratio"], 3), monitor.collapsed
        (0.01, False)
        >>> figures = monitor.update(30, near_one_point)  # the second low measurement in a row
        >>> monitor.collapsed, monitor.collapsed_at
        (True, 30)
    """

    def __init__(self, min_spread: float = 0.2, patience: int = 5):
        if not 0.0 < float(min_spread) < 1.0:
            raise ValueError(f"collapse_spread must lie in (0, 1) (a ratio to the starting spread), got {min_spread!r}.")
        if int(patience) != patience or patience < 1:
            raise ValueError(f"collapse_patience must be an integer >= 1, got {patience!r}.")
        self.min_spread, self.patience = float(min_spread), int(patience)
        self.reference: dict[str, float] | None = None
        self.streak = 0
        self.collapsed_at: int | None = None  # the step the rule fired at
        self.figures_at_collapse: dict[str, float] | None = None

    @property
    def collapsed(self) -> bool:
        return self.collapsed_at is not None

    def set_reference(self, z: torch.Tensor) -> None:
        self.reference = embedding_spread(z)

    def update(self, step: int, z: torch.Tensor) -> dict[str, float]:
        """Measure ``z``; returns the figures. Fires (once) when the rule holds."""
        if self.reference is None:
            raise RuntimeError("CollapseMonitor.update before set_reference: measure the first batch first.")
        figures = embedding_spread(z)
        figures["spread_ratio"] = _ratio(figures["pairwise_distance"], self.reference["pairwise_distance"])
        figures["direction_ratio"] = _ratio(figures["direction_distance"], self.reference["direction_distance"])
        low = min(figures["spread_ratio"], figures["direction_ratio"]) < self.min_spread
        self.streak = self.streak + 1 if low else 0
        if self.streak >= self.patience and not self.collapsed:
            self.collapsed_at, self.figures_at_collapse = int(step), figures
        return figures

    def message(self, loss: dict[str, float]) -> str:
        f = self.figures_at_collapse or {}
        losses = ", ".join(f"{k} {v:.4g}" for k, v in loss.items() if k.startswith("loss"))
        return (
            f"pretraining collapsed at step {self.collapsed_at}: the embeddings' mean pairwise distance is "
            f"{f.get('spread_ratio', math.nan):.3g}x and their directions' {f.get('direction_ratio', math.nan):.3g}x "
            f"what they were at step 0 ({self.patience} measurements in a row below {self.min_spread}; {losses}). "
            "Every frame embeds to nearly one point, the optimum of a contrastive loss whose matched frames look "
            "like its unmatched ones. Check that the frames show what the sampler matches (the online probe: "
            "probe.every=...), try data from agents that play, frame stacks, another value definition or a lower "
            "learning rate; docs/pretraining.md lists what was measured."
        )

    def summary(self) -> dict[str, Any]:
        return {"collapsed": self.collapsed, "step": self.collapsed_at, "figures": self.figures_at_collapse,
                "reference": self.reference, "min_spread": self.min_spread, "patience": self.patience}

    def state_dict(self) -> dict[str, Any]:
        return {"reference": self.reference, "streak": self.streak, "collapsed_at": self.collapsed_at,
                "figures_at_collapse": self.figures_at_collapse}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.reference = state.get("reference")
        self.streak = int(state.get("streak", 0))
        self.collapsed_at = state.get("collapsed_at")
        self.figures_at_collapse = state.get("figures_at_collapse")


def _ratio(value: float, reference: float) -> float:
    return value / reference if reference > 0 else math.inf
