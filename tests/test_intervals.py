"""Interval sets of g (the value sampler's feasible sets) against a fine grid, and draws from them."""

import numpy as np
import torch

from vep_torchrl.samplers.intervals import IntervalTable, clip_intervals, cover, intersect

GRID = np.linspace(-0.5, 1.5, 200_001)


def members(iv: torch.Tensor) -> np.ndarray:
    iv = iv.numpy()
    return ((GRID[:, None] >= iv[None, :, 0]) & (GRID[:, None] <= iv[None, :, 1])).any(1)


def test_cover_is_the_union_of_windows_and_disjoint():
    gen = torch.Generator().manual_seed(0)
    points = torch.sort(torch.rand(40, generator=gen).double()).values
    iv = cover(points, 0.01)
    assert bool((iv[1:, 0] > iv[:-1, 1]).all())  # sorted and disjoint
    expected = (np.abs(GRID[:, None] - points.numpy()[None]) <= 0.01).any(1)
    assert (members(iv) == expected).mean() > 0.99999  # grid points on an edge may differ


def test_intersect_matches_pointwise_and():
    gen = torch.Generator().manual_seed(1)
    sets = [cover(torch.sort(torch.rand(15, generator=gen).double()).values, 0.03) for _ in range(3)]
    got = members(intersect(*sets))
    expected = members(sets[0]) & members(sets[1]) & members(sets[2])
    assert (got == expected).mean() > 0.99999
    assert intersect(torch.tensor([[0.0, 0.5]]), torch.tensor([[0.5, 1.0]])).shape[0] == 0  # a point has no measure


def test_clip_drops_what_falls_outside():
    iv = clip_intervals(torch.tensor([[-0.5, -0.1], [-0.1, 0.2], [0.9, 1.4]], dtype=torch.float64), 0.0, 1.0)
    assert iv.tolist() == [[0.0, 0.2], [0.9, 1.0]]


def test_table_draws_are_uniform_over_each_set():
    sets = [torch.tensor([[0.0, 0.1], [0.5, 0.8]], dtype=torch.float64), torch.tensor([[0.2, 0.3]], dtype=torch.float64)]
    table = IntervalTable(sets)
    assert np.allclose(table.measure, [0.4, 0.1])
    u = torch.rand(200_000, dtype=torch.float64, generator=torch.Generator().manual_seed(2)).numpy()
    g0 = table.sample(np.zeros(u.size, dtype=np.int64), u)
    g1 = table.sample(np.ones(u.size, dtype=np.int64), u)
    assert (((g0 >= 0.0) & (g0 <= 0.1)) | ((g0 >= 0.5) & (g0 <= 0.8))).all()
    assert ((g1 >= 0.2) & (g1 <= 0.3)).all()
    # uniform: the CDF over the set's measure is the identity (KS distance)
    ranked = np.sort(np.where(g0 <= 0.1, g0, 0.1 + (g0 - 0.5)) / 0.4)
    ks = np.abs(ranked - (np.arange(1, u.size + 1) / u.size)).max()
    assert ks < 1.63 / np.sqrt(u.size)  # the 1% critical value
