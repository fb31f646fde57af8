"""ValueIndex: batched range queries and draws against brute force over many random draws."""

import math

import numpy as np
import pytest
import torch

from vep_torchrl import ValueIndex, make_toy_dataset
from vep_torchrl.data.value_index import ValueDraw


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
    assert ix.crowded_share > 0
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
    assert ValueIndex(geometric).binning == "log2"
    assert ValueIndex(dense).binning == "linear"
    # gamma**k values are separated completely by log2 bins: only the lowest bin is crowded
    assert ValueIndex(geometric).crowded_share <= 2.0**-12


def test_distinct_values_per_task():
    values = torch.tensor([0.5, 0.5, 0.25, 0.0, 1.0, 0.25])
    task = torch.tensor([0, 0, 0, 1, 1, 1])
    ix = ValueIndex(values, task)
    assert ix.num_distinct.tolist() == [2, 2]
    assert ix.distinct_values(0).tolist() == [0.25, 0.5]
    assert ix.distinct_values(1).tolist() == [0.25, 1.0]


# -- the samplers' draws: draw_within / draw_beyond / draw_triplets / draw_valued / draw_nearest --
def layout_values(layout, gen, n=3000, tasks=3):
    """Values of one layout, 20% of them 0, and task ids."""
    if layout == "geometric":  # gamma**k, the authors' values: few distinct, crowding towards 0
        values = (0.95 ** torch.randint(0, 400, (n,), generator=gen).double()).float()
    elif layout == "dense":  # whole-episode returns: (almost) every value distinct
        values = torch.rand(n, generator=gen)
    else:  # a few values repeated many times, some tiny
        values = torch.tensor([1.0, 0.5, 0.25, 0.2, 1e-30, 3e-30])[torch.randint(0, 6, (n,), generator=gen)]
    values[torch.rand(n, generator=gen) < 0.2] = 0.0
    return values, torch.randint(0, tasks, (n,), generator=gen)


def window_masks(values, task, q_task, g, v_thresh):
    """[Q, N]: the frames of each query's task within / beyond v_thresh of its g (float32)."""
    values, task = values.numpy(), task.numpy()
    lo, hi = ValueIndex.window(g, v_thresh)
    mine = (task[None] == q_task[:, None]) & (values[None] > 0)
    near = (values[None] >= lo[:, None]) & (values[None] <= hi[:, None])
    return mine & near, mine & ~near


def check_draws(draw, eligible, values, q_task, task):
    """Found exactly where the bucket has a frame; found frames in it; the others -1 / 0."""
    values, task = values.numpy(), task.numpy()
    assert np.array_equal(draw.found, eligible.any(1))
    f = draw.found
    assert eligible[np.flatnonzero(f), draw.index[f]].all()
    assert np.array_equal(task[draw.index[f]], q_task[f])
    assert np.array_equal(draw.value[f], values[draw.index[f]]) and (draw.value[f] > 0).all()
    assert (draw.index[~f] == -1).all() and (draw.value[~f] == 0).all()
    assert draw.index.dtype == np.int64 and draw.value.dtype == np.float32


@pytest.mark.parametrize("draw_table_size", [2**18, 64 * 2 * 3])  # default; 64 crowded bins per task
@pytest.mark.parametrize("layout", ["geometric", "dense", "spiky"])
def test_draws_within_and_beyond_match_brute_force_buckets(layout, draw_table_size):
    gen = torch.Generator().manual_seed(40)
    values, task = layout_values(layout, gen)
    ix = ValueIndex(values, task, draw_table_size=draw_table_size)
    q = 4000
    q_task = np.random.default_rng(41).integers(0, 3, q)
    g = (1.0 - torch.rand(q, dtype=torch.float64, generator=gen).numpy()).astype(np.float32)  # U(0, 1]
    for v_thresh in (0.1, 0.01, 0.6):
        near, far = window_masks(values, task, q_task, g, v_thresh)
        assert near.any() and far.any()
        check_draws(ix.draw_within(q_task, g, v_thresh, generator=gen), near, values, q_task, task)
        check_draws(ix.draw_beyond(q_task, g, v_thresh, generator=gen), far, values, q_task, task)
        roles = np.stack([q_task, np.roll(q_task, 1), np.roll(q_task, 2)])
        triplet = ix.draw_triplets(roles, g, v_thresh, generator=gen)
        for row in range(3):
            masks = window_masks(values, task, roles[row], g, v_thresh)
            draw = ValueDraw(*(x[row] for x in triplet))
            check_draws(draw, masks[row == 2], values, roles[row], task)


def test_draws_are_uniform_when_the_window_edges_fall_in_crowded_bins():
    """Dense values and a 64-bin draw table: every edge bin holds ~250 frames on both sides of
    the edge. Frames outside the bucket are redrawn exactly; the draw stays uniform."""
    gen = torch.Generator().manual_seed(42)
    values = torch.rand(20_000, generator=gen)
    ix = ValueIndex(values, draw_table_size=128)
    v = values.numpy()
    lo, hi = ValueIndex.window(np.float32(0.5), 0.1234)
    for beyond, b in ((False, 400_000), (True, 600_000)):
        task = np.zeros(b, dtype=np.int64)
        g = np.full(b, 0.5, dtype=np.float32)
        draw = (ix.draw_beyond if beyond else ix.draw_within)(task, g, 0.1234, generator=gen)
        assert draw.found.all()
        inside = (v >= lo) & (v <= hi)
        eligible = np.flatnonzero(~inside if beyond else inside)
        assert np.isin(draw.index, eligible).all()
        counts = np.bincount(draw.index, minlength=v.size)[eligible].astype(np.float64)
        expected = b / eligible.size
        chi2 = float(((counts - expected) ** 2 / expected).sum())
        dof = eligible.size - 1
        assert chi2 < dof + 5 * math.sqrt(2 * dof), (beyond, chi2, dof)
    # the exact second tries drew from the generator: with uniforms given, it still moves
    u = np.random.default_rng(43).random(2000)
    state = gen.get_state()
    draw = ix.draw_within(np.zeros(2000, dtype=np.int64), np.full(2000, 0.5, np.float32), 0.1234, u, generator=gen)
    assert draw.found.all() and not torch.equal(gen.get_state(), state)


def test_draws_reproduce_under_a_seeded_generator_and_differ_across_seeds():
    gen = torch.Generator().manual_seed(44)
    values, task = layout_values("dense", gen, n=5000)
    ix = ValueIndex(values, task, draw_table_size=64 * 2 * 3)  # second tries happen
    roles = np.random.default_rng(45).integers(0, 3, (3, 3000))
    g = np.random.default_rng(46).random(3000).astype(np.float32)

    def run(seed):
        gen = torch.Generator().manual_seed(seed)
        return [
            ix.draw_triplets(roles, g, 0.05, generator=gen),
            ix.draw_within(roles[0], g, 0.05, generator=gen),
            ix.draw_beyond(roles[2], g, 0.05, generator=gen),
            ix.draw_valued(roles[1], generator=gen),
            ix.draw_nearest(roles[1], g, generator=gen),
        ]

    a, b, c = run(7), run(7), run(8)
    for x, y in zip(a, b, strict=True):
        assert all(np.array_equal(p, q) for p, q in zip(x, y, strict=True))
    for x, z in zip(a[:4], c[:4], strict=True):  # dense values: the nearest value is one frame
        assert not np.array_equal(x.index, z.index)
    with pytest.raises(ValueError, match=r"\[3, \.\.\.\]"):
        ix.draw_triplets(roles[:2], g, 0.05)


def test_draw_valued_is_uniform_over_each_tasks_valued_frames():
    gen = torch.Generator().manual_seed(47)
    values, task = layout_values("geometric", gen, n=600, tasks=2)
    ix = ValueIndex(values, task, num_tasks=3)  # task 2 has no frame
    b = 200_000
    q_task = np.random.default_rng(48).integers(0, 3, b)
    draw = ix.draw_valued(q_task, generator=gen)
    assert np.array_equal(draw.found, q_task < 2)
    f = draw.found
    assert np.array_equal(task.numpy()[draw.index[f]], q_task[f]) and (draw.value[f] > 0).all()
    assert (draw.index[~f] == -1).all()
    for t in (0, 1):
        eligible = np.flatnonzero((task.numpy() == t) & (values.numpy() > 0))
        counts = np.bincount(draw.index[q_task == t], minlength=values.numel())[eligible].astype(np.float64)
        expected = (q_task == t).sum() / eligible.size
        dof = eligible.size - 1
        assert float(((counts - expected) ** 2 / expected).sum()) < dof + 5 * math.sqrt(2 * dof)


def test_draw_nearest_takes_the_nearest_value_ties_up_uniform_among_its_frames():
    values = torch.tensor([0.25, 0.25, 0.5, 0.5, 0.5, 0.0, 0.875, 0.375, 0.375])
    task = torch.tensor([0, 0, 0, 0, 0, 0, 0, 1, 1])
    ix = ValueIndex(values, task)
    target = np.array([0.0, 0.3, 0.375, 0.45, 0.6, 0.6875, 2.0, 0.1, 0.9], dtype=np.float32)
    q_task = np.array([0, 0, 0, 0, 0, 0, 0, 1, 1])
    v = values.numpy()
    # brute force: per query the distinct values of its task at the smallest float32 distance
    expected = []
    for t, x in zip(q_task, target, strict=True):
        d = np.unique(v[(task.numpy() == t) & (v > 0)])
        dist = np.abs(x - d)
        expected.append(d[dist == dist.min()].max())  # a tie goes to the larger value
    assert expected == [0.25, 0.25, 0.5, 0.5, 0.5, 0.875, 0.875, 0.375, 0.375]  # exact ties at 0.375 and 0.6875
    b = 20_000
    reps = np.repeat(np.arange(target.size), b)
    draw = ix.draw_nearest(q_task[reps], target[reps], generator=torch.Generator().manual_seed(49))
    assert draw.found.all()
    assert np.array_equal(draw.value, np.asarray(expected, dtype=np.float32)[reps])
    assert np.array_equal(task.numpy()[draw.index], q_task[reps])
    # uniform among the frames holding the nearest value: 0.5 has three
    picked = draw.index[reps == 3]
    assert set(picked.tolist()) == {2, 3, 4}
    counts = np.bincount(picked, minlength=5)[2:]
    assert np.abs(counts - b / 3).max() < 6 * math.sqrt(b / 3)


def test_draws_from_an_index_without_valued_frames_find_nothing():
    ix = ValueIndex(torch.zeros(5), num_tasks=2)
    for draw in (
        ix.draw_within(np.array([0, 1]), np.array([0.5, 0.5], np.float32), 0.1),
        ix.draw_beyond(np.array([0, 1]), np.array([0.5, 0.5], np.float32), 0.1),
        ix.draw_triplets(np.zeros((3, 2), dtype=np.int64), np.array([0.5, 0.5], np.float32), 0.1),
        ix.draw_valued(np.array([0, 1])),
    ):
        assert not draw.found.any() and (draw.index == -1).all() and (draw.value == 0).all()


def test_window_is_float32_arithmetic():
    g = np.array([0.1, 0.5, 1.0], dtype=np.float32)
    lo, hi = ValueIndex.window(g, 0.07)
    assert lo.dtype == hi.dtype == np.float32
    assert np.array_equal(lo, g - np.float32(0.07)) and np.array_equal(hi, g + np.float32(0.07))


def test_single_queries_draw_zero_dimensional_results():
    ix = ValueIndex(torch.tensor([0.5, 0.0, 0.9]), torch.tensor([0, 0, 1]))
    gen = torch.Generator().manual_seed(50)
    near = ix.draw_within(0, 0.45, 0.1, generator=gen)
    assert near.index.shape == () and int(near.index) == 0 and bool(near.found)
    assert not bool(ix.draw_beyond(0, 0.45, 0.1, generator=gen).found)
    assert int(ix.draw_beyond(1, 0.45, 0.1, generator=gen).index) == 2
    assert int(ix.draw_valued(1, generator=gen).index) == 2
    assert float(ix.draw_nearest(0, 0.1, generator=gen).value) == 0.5
