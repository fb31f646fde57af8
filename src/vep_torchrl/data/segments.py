"""Uniform draws from the union of two index ranges, shared by every sampler.

A "within v_thresh" bucket is one range of sorted positions; "beyond v_thresh" is the two
ranges on either side of it; "another episode" is the two ranges around an episode. One
function draws from all of them, so their edge cases are handled in one place.
"""

from __future__ import annotations

import numpy as np

__all__ = ["draw_from_segments"]


def draw_from_segments(
    start1: np.ndarray,
    count1: np.ndarray,
    start2: np.ndarray,
    count2: np.ndarray | int,
    u: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Draw uniformly from ``[start1, start1 + count1) U [start2, start2 + count2)``.

    Args:
        start1, count1, start2, count2: int64 arrays broadcasting to one shape; counts are
            ``>= 0`` and the two ranges must not overlap.
        u: float64 uniforms in ``[0, 1)`` of that shape (drawn from the buffer's torch
            generator). float64 keeps ``u * total`` exact enough to reach each of up to
            ``2**31`` positions with equal probability.

    Returns:
        ``(position, found)``: where ``found`` is ``False`` (both ranges empty) ``position``
        is ``start1 - 1``, which may be out of range: mask it or read with ``mode="clip"``.

    Samplers do this index arithmetic in numpy: on a few hundred elements an operation
    costs about 2 us there against 5 to 10 us in torch, and a batch needs dozens of them.
    """
    total = count1 + count2
    # u < 1, but u * total can round up to total
    k = np.minimum((u * total).astype(np.int64), total - 1)
    position = np.where(k < count1, start1 + k, start2 + (k - count1))
    return position, total > 0
