"""ValueIndex: batched range queries and draws against brute force over many random draws."""

import pytest
import torch

from vep_torchrl import ValueIndex, make_toy_dataset


def random_values(gen, n=3000, tasks=4):
    values = torch.rand(n, generator=gen)
    values[torch.rand(n, generator=gen) < 0.3] = 0.0  # frames after the last reward
    values[torch.rand(n, generator=gen) < 0.05] = 1.0  # rewarded frames (ties)
    task = torch.randint(0, tasks, (n,), generator=gen)
    return values, task


def test_index_holds_exactly_the_valued_frames_sorted_per_task():
    values, task = random_values(torch.Generator().manual_seed(0))
    ix = ValueIndex(values, task)
    assert len(ix) == int((values > 0).sum())
    for t in range(4):
        seg = slice(int(ix.offsets[t]), int(ix.offsets[t + 1]))
        members = ix.index[seg]
        assert set(members.tolist()) == set(((values > 0) & (task == t)).nonzero().squeeze(-1).tolist())
        assert bool((ix.values[seg][1:] >= ix.values[seg][:-1]).all())
        assert torch.equal(ix.values[seg], values[members])
    assert ix.sizes.tolist() == [int(((values > 0) & (task == t)).sum()) for t in range(4)]


def test_counts_match_brute_force_for_a_batch_of_queries():
    gen = torch.Generator().manual_seed(1)
    values, task = random_values(gen)
    ix = ValueIndex(values, task)
    q_task = torch.randint(0, 4, (5000,), generator=gen)
    g = torch.rand(5000, generator=gen)
    thr = torch.rand(5000, generator=gen) * 0.2
    lo, hi = g - thr, g + thr
    got = ix.count(q_task, lo, hi)
    valued = values > 0
    brute = ((task[None] == q_task[:, None]) & valued[None]
             & (values[None] >= lo.float()[:, None]) & (values[None] <= hi.float()[:, None])).sum(1)
    assert torch.equal(got, brute)


def test_draws_satisfy_the_range_and_are_uniform_within_it():
    gen = torch.Generator().manual_seed(2)
    values, task = random_values(gen, n=2000, tasks=2)
    ix = ValueIndex(values, task)
    b = 200_000
    q_task = torch.zeros(b, dtype=torch.long)
    lo, hi = torch.full((b,), 0.3), torch.full((b,), 0.4)
    idx, found = ix.sample(q_task, lo, hi, generator=gen)
    assert bool(found.all())
    assert bool(((values[idx] >= 0.3) & (values[idx] <= 0.4) & (task[idx] == 0)).all())
    eligible = ((task == 0) & (values >= 0.3) & (values <= 0.4)).nonzero().squeeze(-1)
    counts = torch.bincount(idx, minlength=values.numel())[eligible].double()
    expected = b / eligible.numel()
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    dof = eligible.numel() - 1
    assert chi2 < dof + 5 * (2 * dof) ** 0.5  # far beyond any plausible chi-square draw


def test_outside_draws_avoid_the_range_and_cover_both_sides():
    gen = torch.Generator().manual_seed(3)
    values, task = random_values(gen, n=2000, tasks=3)
    ix = ValueIndex(values, task)
    b = 100_000
    q_task = torch.randint(0, 3, (b,), generator=gen)
    g = torch.rand(b, generator=gen)
    idx, found = ix.sample(q_task, g - 0.1, g + 0.1, outside=True, generator=gen)
    assert bool(found.all())
    v = values[idx]
    assert bool((((v < (g - 0.1).float()) | (v > (g + 0.1).float())) & (task[idx] == q_task) & (v > 0)).all())
    assert bool((v < g - 0.1).any()) and bool((v > g + 0.1).any())
    # uniform over the union: a frame is drawn in proportion to 1 / (eligible count of its query)
    below = ((task[None] == q_task[:100, None]) & (values[None] > 0)
             & ((values[None] < (g[:100] - 0.1)[:, None]) | (values[None] > (g[:100] + 0.1)[:, None]))).sum(1)
    assert torch.equal(ix.count(q_task[:100], 0.0, 2.0) - ix.count(q_task[:100], g[:100] - 0.1, g[:100] + 0.1), below)


def test_empty_ranges_are_reported_not_drawn():
    values = torch.tensor([0.2, 0.25, 0.0, 0.9])
    task = torch.tensor([0, 0, 1, 1])
    ix = ValueIndex(values, task, num_tasks=3)
    idx, found = ix.sample(torch.tensor([0, 1, 2, 0]), torch.tensor([0.5, 0.5, 0.0, 0.3]),
                           torch.tensor([0.6, 0.95, 1.0, 0.1]))
    assert found.tolist() == [False, True, False, False]
    assert idx.tolist() == [-1, 3, -1, -1]
    assert ix.sizes.tolist() == [2, 1, 0]
    with pytest.raises(ValueError, match="task 2 has no frame"):
        ix.value_range(2)
    assert ix.value_range(0) == (pytest.approx(0.2), pytest.approx(0.25))


def test_bounds_are_inclusive_in_float32():
    values = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float32)
    ix = ValueIndex(values)
    assert ix.count(0, torch.tensor(0.2), torch.tensor(0.2)).item() == 1
    assert ix.count(0, torch.tensor(0.1, dtype=torch.float64), torch.tensor(0.3, dtype=torch.float64)).item() == 3


def test_errors():
    with pytest.raises(ValueError, match="negative"):
        ValueIndex(torch.tensor([-0.1, 0.5]))
    with pytest.raises(ValueError, match="NaN or inf"):
        ValueIndex(torch.tensor([float("nan")]))
    with pytest.raises(ValueError, match="values has 2 entries but task has 3"):
        ValueIndex(torch.tensor([0.1, 0.5]), torch.tensor([0, 0, 1]))
    ix = ValueIndex(torch.tensor([0.1, 0.5]))
    with pytest.raises(ValueError, match=r"task ids must lie in 0\.\.0"):
        ix.count(torch.tensor([1]), 0.0, 1.0)
    ds = make_toy_dataset(1, 3, seed=0)
    with pytest.raises(KeyError, match="add_values"):
        ds.value_index()


def test_from_dataset_and_seeded_draws():
    ds = make_toy_dataset(2, 10, seed=1)
    ds.add_values(0.95)
    ix = ds.value_index()
    assert ix.num_tasks == 2 and len(ix) == int((ds.data["mc_value"] > 0).sum())
    a = ix.sample(torch.tensor([0, 1] * 50), 0.2, 0.5, generator=torch.Generator().manual_seed(5))
    b = ix.sample(torch.tensor([0, 1] * 50), 0.2, 0.5, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a[0], b[0])


def _brute_first_at_least(values, task, q_task, x):
    """Sorted position of the first valued frame of q_task with value >= x, by counting."""
    valued = values > 0
    before = ((task[None] < q_task[:, None]) & valued[None]).sum(1)
    smaller = ((task[None] == q_task[:, None]) & valued[None] & (values[None] < x[:, None])).sum(1)
    return before + smaller


@pytest.mark.parametrize("layout", ["geometric", "dense", "spiky"])
def test_table_lookups_match_brute_force_at_and_around_every_value(layout):
    """Both bin maps, crowded bins and their fallback: exact at the values, one float32
    step either side of them, below 0 and above the maximum."""
    gen = torch.Generator().manual_seed(11)
    n, tasks = 4000, 3
    if layout == "geometric":  # gamma**k: crowds towards 0 (log2 bins)
        values = (0.95 ** torch.randint(0, 1500, (n,), generator=gen).double()).float()
    elif layout == "dense":  # spread evenly (linear bins)
        values = torch.rand(n, generator=gen)
    else:  # a few values repeated many times plus tiny ones
        values = torch.tensor([1.0, 0.5, 0.25, 1e-30, 3e-30])[torch.randint(0, 5, (n,), generator=gen)]
    values[torch.rand(n, generator=gen) < 0.2] = 0.0
    task = torch.randint(0, tasks, (n,), generator=gen)
    ix = ValueIndex(values, task, max_table_size=512)  # a small table forces crowded bins
    assert ix._crowded
    distinct = torch.unique(values[values > 0])
    probes = torch.cat([
        distinct,
        torch.nextafter(distinct, torch.full_like(distinct, 2.0)),
        torch.nextafter(distinct, torch.zeros_like(distinct)),
        torch.tensor([-1.0, -0.0, 0.0, 1e-45, 2.0, 1e30]),
        torch.rand(500, generator=gen),
    ])
    q_task = torch.randint(0, tasks, (probes.numel(),), generator=gen)
    got = ix.first_at_least(q_task.numpy(), probes.numpy())
    assert got.tolist() == _brute_first_at_least(values, task, q_task, probes).tolist()


def test_both_bin_maps_are_chosen_where_they_fit():
    gen = torch.Generator().manual_seed(12)
    geometric = (0.95 ** torch.randint(0, 1500, (5000,), generator=gen).double()).float()
    dense = torch.rand(200_000, generator=gen)
    assert type(ValueIndex(geometric)._bin_map).__name__ == "_LogBins"
    assert type(ValueIndex(dense)._bin_map).__name__ == "_LinearBins"
    # gamma**k values are separated completely by log2 bins: only the lowest bin is crowded
    assert ValueIndex(geometric).crowded_share <= 2.0**-12


def test_distinct_values_per_task():
    values = torch.tensor([0.5, 0.5, 0.25, 0.0, 1.0, 0.25])
    task = torch.tensor([0, 0, 0, 1, 1, 1])
    ix = ValueIndex(values, task)
    assert ix.num_distinct.tolist() == [2, 2]
    assert ix.distinct_values(0).tolist() == [0.25, 0.5]
    assert ix.distinct_values(1).tolist() == [0.25, 1.0]
