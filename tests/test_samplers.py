"""ValueTripletSampler and the machinery every sampler shares (seeding, state, pickling,
buffers, storages), checked against brute-force computations written here.

Statistical tests are seeded (so they are deterministic) and use generous thresholds:
chi-square below ``dof + 6 * sqrt(2 * dof)`` and a KS statistic below ``2 / sqrt(n)``
(p of about 7e-4), so that they fail for a wrong distribution and not by chance.
"""

import json
import math
import pickle

import numpy as np
import pytest
import torch
from tensordict import MemoryMappedTensor, TensorDict
from torchrl.data import (
    LazyMemmapStorage,
    LazyTensorStorage,
    ListStorage,
    TensorDictReplayBuffer,
    TensorStorage,
)

from sampler_draws import BIG, draw, seeded
from vep_torchrl import (
    MonteCarloValue,
    OccupancySampler,
    OfflineDataset,
    TemporalValueSampler,
    TimeContrastiveSampler,
    ValueTripletSampler,
    VIPSampler,
    make_toy_dataset,
)

F32 = np.float32


# -- helpers ------------------------------------------------------------------------------
def make_td(values, task, episode, **extra):
    """A flat TensorDict with the dataset keys the samplers read."""
    values = np.asarray(values, dtype=np.float32)
    n = values.size
    episode = np.asarray(episode, dtype=np.int64)
    done = np.ones(n, dtype=bool)
    done[:-1] = episode[1:] != episode[:-1]
    step = np.zeros(n, dtype=np.int64)
    for i in range(1, n):
        step[i] = 0 if done[i - 1] else step[i - 1] + 1
    fields = {
        "mc_value": torch.from_numpy(values),
        "task": torch.as_tensor(np.asarray(task, dtype=np.int64)),
        "episode": torch.from_numpy(episode),
        ("next", "done"): torch.from_numpy(done)[:, None],
        "step": torch.from_numpy(step),
    }
    fields.update({k: torch.as_tensor(v) for k, v in extra.items()})
    return TensorDict(fields, batch_size=[n])


def dense_random_td(seed=0, n=3000, tasks=3):
    """Values spread densely over (0, 1] in every task: every bucket is non-empty for every g."""
    rng = np.random.default_rng(seed)
    values = rng.uniform(0.0, 1.0, n).astype(np.float32)
    values[rng.random(n) < 0.2] = 0.0  # frames after the last reward: never drawn
    values[rng.random(n) < 0.03] = 1.0  # rewarded frames: ties
    task = rng.integers(0, tasks, n)
    episode = np.cumsum(rng.random(n) < 0.05)
    return make_td(values, task, episode)


def assert_chi2(counts, probs, min_expected=5.0):
    """Counts against exact probabilities; cells of probability 0 must be empty."""
    counts = np.asarray(counts, dtype=np.float64).ravel()
    probs = np.asarray(probs, dtype=np.float64).ravel()
    assert abs(probs.sum() - 1.0) < 1e-9, probs.sum()
    assert counts[probs == 0].sum() == 0, "draws outside the support"
    keep = probs > 0
    expected = counts.sum() * probs[keep]
    assert expected.min() >= min_expected, "test design: too few draws per cell"
    chi2 = float(((counts[keep] - expected) ** 2 / expected).sum())
    dof = int(keep.sum()) - 1
    assert dof >= 1
    assert chi2 < dof + 6 * math.sqrt(2 * dof), (chi2, dof)


def ks_statistic(x, cdf):
    x = np.sort(np.asarray(x, dtype=np.float64))
    n = x.size
    f = cdf(x)
    return max(float((np.arange(1, n + 1) / n - f).max()), float((f - np.arange(n) / n).max()))


def uniform_cdf_on(intervals):
    """CDF of the uniform distribution on a union of disjoint sorted intervals."""
    iv = np.asarray(intervals, dtype=np.float64)
    total = (iv[:, 1] - iv[:, 0]).sum()

    def cdf(x):
        return np.clip(x[:, None] - iv[None, :, 0], 0, (iv[:, 1] - iv[:, 0])[None]).sum(1) / total

    return cdf


def window(center, v_thresh):
    """Sampler semantics: [center - v, center + v] computed in float32."""
    c = np.asarray(center, dtype=np.float32)
    return c - F32(v_thresh), c + F32(v_thresh)


def task_triple_probs(tasks, positive, negative):
    """Exact P(i, j, k) from the task-choice rules, as a dict."""
    t = len(tasks)

    def cond(choice, i, j):
        if choice == "any":
            return 1.0 / t
        if choice == "same":
            return float(i == j)
        return float(i != j) / (t - 1)

    return {
        (i, j, k): (1.0 / t) * cond(positive, i, j) * cond(negative, i, k)
        for i in tasks
        for j in tasks
        for k in tasks
        if cond(positive, i, j) * cond(negative, i, k) > 0
    }


def check_value_triplets(index, info, values, task, v_thresh, negative_from="g"):
    """Every constraint of a ValueTripletSampler draw, in float32 arithmetic."""
    values = np.asarray(values, dtype=np.float32)
    task = np.asarray(task)
    g = info["g"]
    assert g.dtype == np.float32
    assert ((g > 0) & (g <= 1)).all()
    assert index.shape[1] == 3 and index.min() >= 0 and index.max() < values.size
    v = values[index]
    assert (v > 0).all()
    lo, hi = window(g, v_thresh)
    for role in (0, 1):
        assert ((v[:, role] >= lo) & (v[:, role] <= hi)).all()
    if negative_from == "g":
        assert ((v[:, 2] < lo) | (v[:, 2] > hi)).all()
    else:
        lo_a, hi_a = window(v[:, 0], v_thresh)
        assert ((v[:, 2] < lo_a) | (v[:, 2] > hi_a)).all()
    assert np.array_equal(task[index], info["sampled_task"])


# -- ValueTripletSampler: constraints and distributions ------------------------------------
@pytest.mark.parametrize(
    "positive, negative, negative_from",
    [
        ("any", "any", "g"),
        ("same", "other", "g"),
        ("other", "same", "g"),
        ("other", "other", "anchor"),
        ("same", "any", "anchor"),
    ],
)
def test_value_triplets_meet_every_constraint_and_task_rule(positive, negative, negative_from):
    td = dense_random_td(seed=1)
    values, task = td["mc_value"].numpy(), td["task"].numpy()
    s = seeded(
        ValueTripletSampler(0.1, positive_task=positive, negative_task=negative, negative_from=negative_from), 3
    )
    index, info = draw(s, TensorStorage(td), batches=3)
    check_value_triplets(index, info, values, task, 0.1, negative_from)
    st = info["sampled_task"]
    if positive == "same":
        assert (st[:, 1] == st[:, 0]).all()
    if positive == "other":
        assert (st[:, 1] != st[:, 0]).all()
    if negative == "same":
        assert (st[:, 2] == st[:, 0]).all()
    if negative == "other":
        assert (st[:, 2] != st[:, 0]).all()
    probs = task_triple_probs([0, 1, 2], positive, negative)
    cells = list(probs)
    code = {c: n for n, c in enumerate(cells)}
    observed = np.array([code.get(tuple(r), -1) for r in st.tolist()])
    assert (observed >= 0).all()
    assert_chi2(np.bincount(observed, minlength=len(cells)), [probs[c] for c in cells])
    if negative_from == "g":
        # every bucket is non-empty for every g: g ~ U(0, 1], no redraw ever needed
        assert ks_statistic(info["g"], lambda x: x) < 2.0 / math.sqrt(info["g"].size)
        assert s.stats["redraws"] == 0
        assert set(s.feasible_fraction(TensorStorage(td)).values()) == {1.0}
    assert s.stats["batches"] == 3 and s.stats["samples"] == 3 * BIG


def test_g_is_uniform_over_the_feasible_set_when_buckets_can_be_empty():
    # one task, values in [0.5, 0.55], v_thresh = 0.05: an anchor needs g in [0.45, 0.6];
    # a negative needs a value < g - 0.05 (g > 0.55) or > g + 0.05 (g < 0.5)
    rng = np.random.default_rng(4)
    values = np.concatenate([[0.5, 0.55], rng.uniform(0.5, 0.55, 500), np.zeros(50)]).astype(np.float32)
    td = make_td(values, np.zeros(values.size, dtype=np.int64), np.arange(values.size) // 10)
    vmin, vmax = float(values[values > 0].min()), float(values.max())
    feasible = [[vmin - 0.05, vmax - 0.05], [vmin + 0.05, vmax + 0.05]]
    storage = TensorStorage(td)
    s = seeded(ValueTripletSampler(0.05, draw_ahead=1), 5)  # redraws counted per served batch
    index, info = draw(s, storage, batches=3)
    check_value_triplets(index, info, values, td["task"].numpy(), 0.05)
    n = info["g"].size
    assert ks_statistic(info["g"], uniform_cdf_on(feasible)) < 2.0 / math.sqrt(n)
    # the first draw of g misses the feasible set (measure 0.1) with probability 0.9
    assert abs(s.feasible_fraction(storage)[(0, 0, 0)] - 0.1) < 1e-6
    p = 1 - 0.1
    assert abs(s.stats["redraws"] - p * n) < 6 * math.sqrt(n * p * (1 - p)) + 10


def gappy_td():
    """Three tasks with few, far-apart values: feasible sets of g with holes."""
    spec = {
        0: [0.3, 0.3, 0.35, 0.35, 0.35],
        1: [0.5, 0.5, 0.9],
        2: [0.15, 0.42, 0.42, 0.69],
    }
    values, task = [], []
    for t, vs in spec.items():
        values += [*vs, 0.0]
        task += [t] * (len(vs) + 1)
    return make_td(values, task, np.arange(len(values)) // 4)


def brute_force_buckets(g32, values, task, t, v_thresh):
    """[G] masks: task t has a frame inside / outside the window around each g."""
    vals = values[(task == t) & (values > 0)]
    lo, hi = window(g32, v_thresh)
    inside = ((vals[None] >= lo[:, None]) & (vals[None] <= hi[:, None])).any(1)
    outside = ((vals[None] < lo[:, None]) | (vals[None] > hi[:, None])).any(1)
    return inside, outside


def edge_td():
    """Values near 0 and 1: window covers and far sets clipped at both ends."""
    values = [0.95, 1.0, 1.0, 0.0, 0.02, 0.05, 0.5, 0.5, 0.0, 0.3, 0.97]
    return make_td(values, [0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2], np.arange(len(values)) // 3)


@pytest.mark.parametrize(
    "make, v_thresh, positive, negative",
    [
        (gappy_td, 0.1, "any", "any"),
        (gappy_td, 0.1, "other", "same"),
        (gappy_td, 0.1, "same", "other"),
        (edge_td, 0.1, "same", "any"),
        (edge_td, 0.45, "any", "any"),
        (edge_td, 0.3, "same", "other"),
    ],
)
def test_feasible_fraction_matches_a_brute_force_grid(make, v_thresh, positive, negative):
    td = make()
    values, task = td["mc_value"].numpy(), td["task"].numpy()
    s = ValueTripletSampler(v_thresh, positive_task=positive, negative_task=negative)
    got = s.feasible_fraction(TensorStorage(td))
    grid = 200_000
    g32 = ((np.arange(grid) + 0.5) / grid).astype(np.float32)
    buckets = {t: brute_force_buckets(g32, values, task, t, v_thresh) for t in range(3)}
    expected = {
        (i, j, k): float((buckets[i][0] & buckets[j][0] & buckets[k][1]).mean())
        for (i, j, k) in task_triple_probs([0, 1, 2], positive, negative)
    }
    assert set(got) == set(expected)
    for key in expected:
        assert abs(got[key] - expected[key]) < 1e-4, (key, got[key], expected[key])
    assert min(expected.values()) < 0.5  # the holes are real
    # and draws: every triple is drawn, with g inside its feasible set
    index, info = draw(seeded(s, 35), TensorStorage(td), batches=1, batch_size=20_000)
    check_value_triplets(index, info, values, task, v_thresh)


def exact_frame_probs(values, task, tasks, v_thresh, positive, negative, grid=200_000):
    """P(frame) for each role: E over task triples and g ~ U(feasible set) of 1 / bucket size,
    with g on a fine grid of (0, 1] and the windows in float32 like the sampler's."""
    values = np.asarray(values, dtype=np.float32)
    task = np.asarray(task)
    g32 = ((np.arange(grid) + 0.5) / grid).astype(np.float32)
    lo, hi = window(g32, v_thresh)
    frames = {t: np.flatnonzero((values > 0) & (task == t)) for t in tasks}
    inside = {t: (values[f, None] >= lo[None]) & (values[f, None] <= hi[None]) for t, f in frames.items()}
    n_in = {t: inside[t].sum(0) for t in tasks}  # [G] frames of t in the window
    n_out = {t: frames[t].size - n_in[t] for t in tasks}
    probs = np.zeros((3, values.size))
    for (i, j, k), p_tasks in task_triple_probs(tasks, positive, negative).items():
        mask = (n_in[i] > 0) & (n_in[j] > 0) & (n_out[k] > 0)  # the feasible g of (i, j, k)
        m = mask.sum()
        assert m > 0
        for role, t, counts in ((0, i, n_in[i]), (1, j, n_in[j]), (2, k, n_out[k])):
            w = np.where(mask, 1.0 / np.maximum(counts, 1), 0.0)  # each bucket frame's share at g
            share = inside[t].astype(np.float64) @ w
            if role == 2:  # the frames outside the window
                share = w.sum() - share
            probs[role, frames[t]] += p_tasks * share / m
    return probs


@pytest.mark.parametrize("positive, negative", [("any", "any"), ("other", "same")])
def test_frame_frequencies_match_the_integral_over_g(positive, negative):
    # few distinct values with repeats; task 1's values leave a hole in (0, 1]
    spec = {0: {0.2: 3, 0.3: 5, 0.5: 2, 0.75: 4}, 1: {0.25: 2, 0.6: 3, 0.66: 1, 0.95: 4}}
    values, task = [], []
    for t, vs in spec.items():
        for v, mult in vs.items():
            values += [v] * mult
            task += [t] * mult
        values += [0.0] * 3
        task += [t] * 3
    order = np.random.default_rng(0).permutation(len(values))  # rows not sorted by value
    values, task = np.asarray(values, dtype=np.float32)[order], np.asarray(task)[order]
    td = make_td(values, task, np.arange(values.size) // 5)
    s = seeded(ValueTripletSampler(0.15, positive_task=positive, negative_task=negative), 6)
    index, info = draw(s, TensorStorage(td), batches=4)
    check_value_triplets(index, info, values, task, 0.15)
    probs = exact_frame_probs(values, task, [0, 1], 0.15, positive, negative)
    for role in range(3):
        assert_chi2(np.bincount(index[:, role], minlength=values.size), probs[role])


def test_frame_frequencies_with_many_distinct_values_crowded_near_zero():
    # task 0: sparse-reward values 0.95 ** k (crowded near 0); task 1: spread at random
    rng = np.random.default_rng(36)
    v0 = 0.95 ** np.arange(150)
    v1 = np.concatenate([rng.uniform(0.0, 1.0, 150), np.zeros(30)])
    values = np.concatenate([v0, v1]).astype(np.float32)
    task = np.repeat([0, 1], [v0.size, v1.size])
    td = make_td(values, task, np.arange(values.size) // 12)
    s = seeded(ValueTripletSampler(0.05), 37)
    index, info = draw(s, TensorStorage(td), batches=4)
    check_value_triplets(index, info, values, task, 0.05)
    probs = exact_frame_probs(values, task, [0, 1], 0.05, "any", "any", grid=100_000)
    for role in range(3):
        assert_chi2(np.bincount(index[:, role], minlength=values.size), probs[role])


@pytest.mark.parametrize("positive, negative, negative_from", [("any", "any", "g"), ("same", "other", "anchor")])
def test_value_triplets_over_many_distinct_values_meet_every_constraint(positive, negative, negative_from):
    # 2 x 150k distinct values: more than the index's draw table separates, so window edges
    # land in bins of many values and some draws take their exact second try
    rng = np.random.default_rng(38)
    n = 300_000
    values = rng.uniform(0.0, 1.0, n).astype(np.float32)
    values[rng.random(n) < 0.1] = 0.0
    task = rng.integers(0, 2, n)
    td = TensorDict({"mc_value": torch.from_numpy(values), "task": torch.from_numpy(task)}, [n])
    storage = TensorStorage(td)
    make = lambda: ValueTripletSampler(  # noqa: E731
        0.05, positive_task=positive, negative_task=negative, negative_from=negative_from
    )
    s = seeded(make(), 39)
    index, info = draw(s, storage, batches=2)
    check_value_triplets(index, info, values, task, 0.05, negative_from)
    assert (index >= 0).all()
    if negative_from == "g":
        assert s.stats["redraws"] == 0  # every bucket is non-empty for every g
        assert ks_statistic(info["g"], lambda x: x) < 2.0 / math.sqrt(info["g"].size)
    again = seeded(make(), 39)
    index2, info2 = draw(again, storage, batches=2)
    assert np.array_equal(index, index2) and np.array_equal(info["g"], info2["g"])
    # away from 0 and 1 every frame of a task is an anchor equally often (its window holds
    # about as many frames whatever g): anchors per value bin follow the frames per bin
    edges = np.linspace(0.3, 0.7, 21)
    frames = np.histogram(values[(task == 0) & (values > 0)], edges)[0]
    anchors = np.histogram(values[index[:, 0]][info["sampled_task"][:, 0] == 0], edges)[0]
    assert anchors.sum() > 15_000
    assert_chi2(anchors, frames / frames.sum())


def test_negative_from_anchor_redraws_g_uniformly_over_the_g_that_give_a_triplet():
    # task 0 spans (0, 1]; task 1 only [0.45, 0.55]. Negatives come from the other task,
    # beyond v_thresh of the anchor's value: a task-0 anchor valued in about [0.45, 0.55] has
    # every task-1 value within v_thresh, hence no negative. g's density given task 0 is
    # the share of its window's frames that do have one.
    rng = np.random.default_rng(31)
    values = np.concatenate([rng.uniform(0.001, 1.0, 400), rng.uniform(0.45, 0.55, 200)]).astype(np.float32)
    task = np.repeat([0, 1], [400, 200])
    td = make_td(values, task, np.arange(600) // 10)
    v = 0.1
    s = ValueTripletSampler(v, positive_task="same", negative_task="other", negative_from="anchor", max_redraws=64)
    s = seeded(s, 32)  # task 1's anchors exist for 30% of g only: allow many redraws
    with pytest.raises(ValueError, match="negative_from='g'"):
        s.feasible_fraction(TensorStorage(td))
    index, info = draw(s, TensorStorage(td), batches=3)
    check_value_triplets(index, info, values, task, v, negative_from="anchor")
    grid = 200_000
    g32 = ((np.arange(grid) + 0.5) / grid).astype(np.float32)
    lo, hi = window(g32, v)
    v0, v1 = values[task == 0], values[task == 1]
    inside0 = (v0[None] >= lo[:, None]) & (v0[None] <= hi[:, None])  # [G, 400]
    alo, ahi = window(v0, v)
    has_negative = (v1[None] < alo[:, None]).any(1) | (v1[None] > ahi[:, None]).any(1)  # [400]
    assert 0 < has_negative.mean() < 1
    density = {
        0: (inside0 & has_negative[None]).sum(1) / np.maximum(inside0.sum(1), 1),
        1: ((v1[None] >= lo[:, None]) & (v1[None] <= hi[:, None])).any(1).astype(np.float64),
    }
    for t in (0, 1):
        cdf_grid = np.cumsum(density[t]) / density[t].sum()
        g = info["g"][info["sampled_task"][:, 0] == t]
        cdf = lambda x, c=cdf_grid: np.interp(x, (np.arange(grid) + 1.0) / grid, c)  # noqa: E731
        assert ks_statistic(g, cdf) < 2.0 / math.sqrt(g.size) + 2.0 / grid, t
    # anchors of task 0: P(f) = E_g[1{f in W(g)} / |W(g)|] over the g that succeed
    rows = info["sampled_task"][:, 0] == 0
    weight = (inside0 / np.maximum(inside0.sum(1, keepdims=True), 1)).sum(0) * has_negative
    probs = np.zeros(values.size)
    probs[:400] = weight / weight.sum()
    assert_chi2(np.bincount(index[rows, 0], minlength=values.size), probs)


def test_task_subset_draws_only_those_tasks_and_other_maps_through_it():
    td = dense_random_td(seed=2, n=3000, tasks=3)
    values = td["mc_value"].clone()
    values[td["task"] == 1] = 0.0  # task 1 has no valued frame: only usable when excluded
    td["mc_value"] = values
    with pytest.raises(ValueError, match=r"task 'b' \(1\) cannot be sampled: none of its frames has a value > 0"):
        ValueTripletSampler(0.1, task_names=["a", "b", "c"]).sample(TensorStorage(td), 4)
    s = seeded(ValueTripletSampler(0.1, tasks=[2, 0], positive_task="other", negative_task="same"), 7)
    index, info = draw(s, TensorStorage(td), batches=2)
    check_value_triplets(index, info, values.numpy(), td["task"].numpy(), 0.1)
    st = info["sampled_task"]
    assert set(np.unique(st).tolist()) == {0, 2}
    assert (st[:, 1] == 2 - st[:, 0]).all() and (st[:, 2] == st[:, 0]).all()
    assert_chi2(np.bincount(st[:, 0] // 2, minlength=2), [0.5, 0.5])
    assert set(s.feasible_fraction(TensorStorage(td))) == {(0, 2, 0), (2, 0, 2)}


def test_positive_from_the_same_task_works_where_tasks_never_overlap():
    values = np.concatenate([np.linspace(0.1, 0.2, 30), np.linspace(0.7, 0.8, 30)]).astype(np.float32)
    task = np.repeat([0, 1], 30)
    td = make_td(values, task, np.arange(60) // 6)
    for choice in ("other", "any"):
        with pytest.raises(ValueError, match=r"no g in \(0, 1\] has frames of task 'lo' \(0\) and task 'hi' \(1\)"):
            ValueTripletSampler(0.1, positive_task=choice, task_names=["lo", "hi"]).sample(TensorStorage(td), 4)
    s = seeded(ValueTripletSampler(0.1, positive_task="same"), 8)
    index, info = draw(s, TensorStorage(td), batches=2)
    check_value_triplets(index, info, values, task, 0.1)
    assert (info["sampled_task"][:, 1] == info["sampled_task"][:, 0]).all()
    # g | (i, i, k) is uniform on the g with a frame of i within 0.1 and one of k beyond it
    spans = {t: (float(values[task == t].min()), float(values[task == t].max())) for t in (0, 1)}
    for i in (0, 1):
        lo, hi = spans[i]
        near = [max(lo - 0.1, 0.0), hi + 0.1]
        for k in (0, 1):
            klo, khi = spans[k]
            if k == i:  # a value < g - 0.1 or > g + 0.1 in the same narrow span
                iv = [[near[0], khi - 0.1], [klo + 0.1, near[1]]]
            else:  # task k lies entirely beyond the window
                iv = [near]
            rows = (info["sampled_task"][:, 0] == i) & (info["sampled_task"][:, 2] == k)
            g = info["g"][rows]
            assert g.size > 10_000
            assert ks_statistic(g, uniform_cdf_on(iv)) < 2.0 / math.sqrt(g.size), (i, k)


def test_value_errors_name_the_cause():
    td = dense_random_td(seed=3, n=600, tasks=2)
    storage = TensorStorage(td)
    for bad in (0.0, 1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match=r"v_thresh must lie in \(0, 1\)"):
            ValueTripletSampler(bad)
    with pytest.raises(ValueError, match="positive_task must be one of"):
        ValueTripletSampler(0.1, positive_task="near")
    with pytest.raises(ValueError, match="negative_from must be 'g' or 'anchor'"):
        ValueTripletSampler(0.1, negative_from="value")
    with pytest.raises(ValueError, match="batch_size must be positive"):
        ValueTripletSampler(0.1).sample(storage, 0)

    too_big = td.clone()
    too_big["mc_value"] = too_big["mc_value"] * 3
    with pytest.raises(ValueError, match=r"normalize=True .* reset_on_reward=True"):
        ValueTripletSampler(0.1).sample(TensorStorage(too_big), 4)

    one_task = td.clone()
    one_task["task"] = torch.zeros_like(one_task["task"])
    for role in ("positive_task", "negative_task"):
        with pytest.raises(ValueError, match=f"{role}='other' needs at least two tasks"):
            ValueTripletSampler(0.1, **{role: "other"}).sample(TensorStorage(one_task), 4)

    gap = td.clone()
    gap["task"] = torch.where(td["task"] == 1, 2, td["task"])  # ids 0 and 2: task 1 has no frame
    with pytest.raises(ValueError, match=r"task 1 cannot be sampled: it has no frames"):
        ValueTripletSampler(0.1, tasks=[0, 1]).sample(TensorStorage(gap), 4)
    with pytest.raises(ValueError, match=r"storage holds task ids 0\.\.2 only"):
        ValueTripletSampler(0.1, tasks=[0, 5]).sample(TensorStorage(gap), 4)

    flat = make_td(np.full(50, 0.5), np.zeros(50, dtype=np.int64), np.arange(50) // 5)
    with pytest.raises(ValueError, match="together with a negative of task 0 beyond it"):
        ValueTripletSampler(0.1).sample(TensorStorage(flat), 4)

    with pytest.raises(KeyError, match="add_values"):
        ValueTripletSampler(0.1).sample(TensorStorage(td.exclude("mc_value")), 4)


def test_storage_errors():
    s = ValueTripletSampler(0.1)
    with pytest.raises(TypeError, match="needs a TensorStorage"):
        s.sample(ListStorage(10), 4)
    with pytest.raises(RuntimeError, match="empty storage"):
        s.sample(LazyTensorStorage(10), 4)
    windows = LazyTensorStorage(20, ndim=2)
    windows.set(range(4), dense_random_td(n=20, tasks=1).reshape(4, 5))
    with pytest.raises(ValueError, match=r"needs a flat storage \(ndim=1"):
        s.sample(windows, 4)


def test_a_storage_without_task_ids_is_one_task():
    td = dense_random_td(seed=33, n=800, tasks=1).exclude("task")
    s = seeded(ValueTripletSampler(0.1), 34)
    index, info = draw(s, TensorStorage(td), batches=2)
    check_value_triplets(index, info, td["mc_value"].numpy(), np.zeros(800, dtype=np.int64), 0.1)
    assert (info["sampled_task"] == 0).all()


def brute_force_mc_values(reward, done, gamma):
    """Values with reset_on_reward=True: gamma ** (steps to the next rewarded frame), else 0."""
    out = np.zeros(reward.size, dtype=np.float32)
    nxt = None
    for t in range(reward.size - 1, -1, -1):
        if done[t]:
            nxt = None
        if reward[t] > 0:
            nxt = t
        out[t] = 0.0 if nxt is None else np.float32(gamma ** (nxt - t))
    return out


def random_offline_dataset(seed, n=2000, tasks=("a", "b", "c")):
    rng = np.random.default_rng(seed)
    done = rng.random(n) < 0.04
    done[-1] = True
    reward = (rng.random(n) < 0.08).astype(np.float32)
    task_of_episode = rng.integers(0, len(tasks), n)
    episode = np.concatenate([[0], np.cumsum(done[:-1])])
    task = task_of_episode[episode]
    for t in range(len(tasks)):  # every task gets at least one reward
        reward[np.flatnonzero(task == t)[-1]] = 1.0
    pixels = rng.integers(0, 255, (n, 1, 8, 8), dtype=np.uint8)
    return OfflineDataset.from_arrays(pixels, reward, done=done, task=task, tasks=list(tasks))


def test_values_are_computed_from_rewards_when_the_storage_has_none():
    ds = random_offline_dataset(9)
    reward = ds.data["next", "reward"].reshape(-1).numpy()
    done = ds.data["next", "done"].reshape(-1).numpy()
    values = brute_force_mc_values(reward, done, 0.9)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(len(ds)),
        sampler=ValueTripletSampler(0.1, values=MonteCarloValue(0.9, reset_on_reward=True)),
        batch_size=BIG,
        generator=torch.Generator().manual_seed(10),
    )
    rb.extend(ds.data)
    s = rb.sampler
    index, info = draw(seeded(s, 11), rb.storage, batches=2)
    check_value_triplets(index, info, values, ds.data["task"].numpy(), 0.1)
    with pytest.raises(KeyError, match="add_values"):
        ValueTripletSampler(0.1).sample(rb.storage, 4)


def test_values_computed_in_a_wrapped_ring_buffer_stop_at_the_write_cursor():
    # episodes of 10 frames rewarded on their last; the newest is cut before its reward
    length, episodes = 10, 8
    reward = np.zeros(length * episodes, dtype=np.float32)
    reward[length - 1 :: length] = 1.0
    done = reward > 0
    td = TensorDict(
        {
            ("next", "reward"): torch.from_numpy(reward)[:, None],
            ("next", "done"): torch.from_numpy(done)[:, None],
            "task": torch.zeros(reward.size, dtype=torch.long),
            "true_episode": torch.from_numpy(np.repeat(np.arange(episodes), length)),
        },
        batch_size=[reward.size],
    )
    sampler = ValueTripletSampler(0.1, values=MonteCarloValue(0.9, reset_on_reward=True, allow_open_end=True))
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(40), sampler=sampler, batch_size=20_000)
    n = reward.size - 6  # 74 frames into 40 rows: the newest episode has 4 frames and no reward yet
    for lo in range(0, n, 8):
        rb.extend(td[lo : min(lo + 8, n)])
    rows = rb.storage.get(slice(None))
    newest = rows["true_episode"].numpy() == episodes - 1
    assert newest.sum() == 4
    # those frames have not led to a reward (value 0 when truncated there): never drawn
    index = rb.sample()["index"].numpy()
    assert not newest[index].any()


def test_extend_rebuilds_the_index_and_new_tasks_get_drawn():
    first = dense_random_td(seed=12, n=1500, tasks=2)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(5000),
        sampler=ValueTripletSampler(0.1),
        batch_size=20_000,
        generator=torch.Generator().manual_seed(13),
    )
    rb.extend(first)
    batch = rb.sample()
    assert set(batch["sampled_task"].unique().tolist()) == {0, 1}
    second = dense_random_td(seed=14, n=1500, tasks=3)
    second["task"] = torch.full_like(second["task"], 2)  # a task the index has never seen
    rb.extend(second)
    batch = rb.sample()
    assert set(batch["sampled_task"].unique().tolist()) == {0, 1, 2}
    index = batch["index"].numpy()
    assert (index[batch["sampled_task"].numpy() == 2] >= 1500).all()
    all_values = np.concatenate([first["mc_value"].numpy(), second["mc_value"].numpy()])
    all_tasks = np.concatenate([first["task"].numpy(), second["task"].numpy()])
    info = {"g": batch["g"][:, 0].numpy(), "sampled_task": batch["sampled_task"].numpy()}
    check_value_triplets(index, info, all_values, all_tasks, 0.1)
    assert torch.equal(batch["mc_value"], torch.from_numpy(all_values[index]))


def test_saved_dataset_samples_through_a_prefetching_memmap_buffer(tmp_path):
    ds = make_toy_dataset(num_tasks=2, episodes_per_task=10, size=8)
    ds.add_values(gamma=0.95, reset_on_reward=True)
    loaded = OfflineDataset.load(ds.save(tmp_path / "toy").path)
    assert isinstance(loaded.data["pixels"], MemoryMappedTensor)
    assert isinstance(loaded.data["mc_value"], MemoryMappedTensor)
    values, task = ds.data["mc_value"].numpy(), ds.data["task"].numpy()
    rb = loaded.as_replay_buffer(
        ValueTripletSampler(0.08), batch_size=4000, generator=torch.Generator().manual_seed(15), prefetch=2
    )
    seen_tasks = set()
    for _ in range(10):
        batch = rb.sample()
        assert batch.shape == (4000, 3)
        index = batch["index"].numpy()
        g = batch["g"].numpy()
        assert (g == g[:, :1]).all()  # one g per triplet, broadcast over the roles
        info = {"g": g[:, 0], "sampled_task": batch["sampled_task"].numpy()}
        check_value_triplets(index, info, values, task, 0.08)
        assert np.array_equal(batch["mc_value"].numpy(), values[index])
        assert np.array_equal(batch["task"].numpy(), info["sampled_task"])
        assert torch.equal(batch["pixels"], ds.data["pixels"][torch.from_numpy(index)])
        seen_tasks |= set(np.unique(info["sampled_task"]).tolist())
    assert seen_tasks == {0, 1}


def test_recomputed_dataset_values_are_used_by_an_existing_buffer():
    ds = make_toy_dataset(num_tasks=2, episodes_per_task=5, size=8)
    ds.add_values(gamma=0.95, reset_on_reward=True)
    rb = ds.as_replay_buffer(ValueTripletSampler(0.05), batch_size=5000, generator=torch.Generator().manual_seed(29))
    rb.sample()
    ds.add_values(gamma=0.5, reset_on_reward=True)  # "Replaces earlier values"
    batch = rb.sample()
    info = {"g": batch["g"][:, 0].numpy(), "sampled_task": batch["sampled_task"].numpy()}
    check_value_triplets(batch["index"].numpy(), info, ds.data["mc_value"].numpy(), ds.data["task"].numpy(), 0.05)


def test_replay_buffer_dumps_and_loads_with_the_sampler_state(tmp_path):
    td_a = dense_random_td(seed=16, n=1200, tasks=2)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(2000), sampler=ValueTripletSampler(0.1), batch_size=1000
    )
    rb.extend(td_a)
    for _ in range(3):
        rb.sample()
    rb.dumps(tmp_path / "rb")
    # a buffer holding other data, whose sampler has already built its index over it
    td_b = dense_random_td(seed=17, n=1200, tasks=2)
    td_b["task"] = td_b["task"] + 3
    rb2 = TensorDictReplayBuffer(
        storage=LazyTensorStorage(2000), sampler=ValueTripletSampler(0.1), batch_size=20_000
    )
    rb2.extend(td_b)
    assert set(rb2.sample()["sampled_task"].unique().tolist()) == {3, 4}
    rb2.loads(tmp_path / "rb")
    assert rb2.sampler.stats == {"batches": 3, "samples": 3000, "redraws": 0}
    batch = rb2.sample()
    index = batch["index"].numpy()
    info = {"g": batch["g"][:, 0].numpy(), "sampled_task": batch["sampled_task"].numpy()}
    check_value_triplets(index, info, td_a["mc_value"].numpy(), td_a["task"].numpy(), 0.1)
    assert set(np.unique(info["sampled_task"]).tolist()) == {0, 1}
    assert rb2.sampler.stats["batches"] == 4
    rb3 = TensorDictReplayBuffer(storage=LazyTensorStorage(2000), sampler=ValueTripletSampler(0.2), batch_size=8)
    with pytest.raises(ValueError, match="configured as"):
        rb3.loads(tmp_path / "rb")


# -- every sampler: seeding, state, pickling, buffers ----------------------------------------
def toy_storage():
    ds = make_toy_dataset(num_tasks=3, episodes_per_task=6, size=8)
    ds.add_values(gamma=0.9, reset_on_reward=True)
    return ds


def check_episode_triplet(index, episode, same_episode_cols):
    for c in same_episode_cols:
        assert np.array_equal(episode[index[..., c]], episode[index[..., 0]])


def check_any(name, sampler, index, info, data):
    """The defining constraints of each sampler on a batch drawn from ``data``."""
    values = data["mc_value"].numpy()
    task = data["task"].numpy()
    episode = data["episode"].numpy()
    if name == "vts":
        check_value_triplets(index, info, values, task, sampler.v_thresh)
    elif name == "tcn":
        check_episode_triplet(index, episode, (1, 2))
        dp, dn = index[:, 1] - index[:, 0], index[:, 2] - index[:, 0]
        assert ((np.abs(dp) >= 1) & (np.abs(dp) <= sampler.d_thresh) & (np.abs(dn) > np.abs(dp))).all()
        assert np.array_equal(info["positive_offset"], dp) and np.array_equal(info["negative_offset"], dn)
    elif name == "vip":
        check_episode_triplet(index, episode, (1, 2, 3))
        s, g, t, t1 = index.T
        assert ((s < g) & (s <= t) & (t < g) & (t1 == t + 1)).all()
        assert np.array_equal(info["horizon"], g - t)
    elif name == "som":
        check_episode_triplet(index, episode, (1,))
        assert (index[:, 1] > index[:, 0]).all()
        assert np.array_equal(info["positive_offset"], index[:, 1] - index[:, 0])
        assert (episode[index[:, 2]] != episode[index[:, 0]]).all()
        if sampler.negative == "same_task":
            assert np.array_equal(task[index[:, 2]], task[index[:, 0]])
    elif name == "temporal":
        assert index.ndim == 3
        check_episode_triplet(index, episode, (1, 2))
        a, p, n = index[..., 0], index[..., 1], index[..., 2]
        assert ((p > a) & (p - a <= sampler.max_len) & (n > p)).all()
        assert (values[a] > 0).all()
        assert (values[p] <= values[a] + F32(sampler.v_thresh)).all()
        assert np.array_equal(task[a], info["sampled_task"][..., 0])
        assert np.array_equal(info["g"], values[a[:, 0]])
    else:
        raise AssertionError(name)


def batch_info(batch, data):
    """The sampler's info entries of a buffer batch, without their broadcast over the tuple."""
    tail = batch.batch_dims - 1
    info = {}
    for k in batch.keys():
        if k in data.keys() or k == "index":
            continue
        x = batch[k].numpy()
        if k == "sampled_task":  # one task per position
            assert np.array_equal(x, batch["task"].numpy())
            info[k] = x
        else:  # one value per tuple, broadcast over its positions
            first = x[(slice(None),) + (0,) * tail]
            assert (x == first.reshape(first.shape + (1,) * tail)).all()
            info[k] = first
    return info


FACTORIES = {
    "vts": lambda **kw: ValueTripletSampler(0.1, positive_task="other", **kw),
    "tcn": lambda **kw: TimeContrastiveSampler(3, **kw),
    "vip": lambda **kw: VIPSampler(**kw),
    "som": lambda **kw: OccupancySampler(0.8, negative="same_task", **kw),
    "temporal": lambda **kw: TemporalValueSampler(0.05, max_len=3, tasks_per_sample=2, **kw),
}


@pytest.fixture(scope="module")
def toy():
    return toy_storage()


@pytest.mark.parametrize("name", list(FACTORIES))
def test_seeded_samplers_reproduce_and_differ_across_seeds(name, toy):
    storage = toy.as_storage()
    runs = []
    for seed in (21, 21, 22):
        s = seeded(FACTORIES[name](), seed)
        runs.append([s.sample(storage, 500) for _ in range(3)])
    for (i1, f1), (i2, f2) in zip(runs[0], runs[1], strict=True):
        assert torch.equal(i1, i2)
        assert f1.keys() == f2.keys() and all(torch.equal(f1[k], f2[k]) for k in f1)
    assert not torch.equal(runs[0][0][0], runs[2][0][0])
    for index, info in runs[0] + runs[2]:
        check_any(name, FACTORIES[name](), index.numpy(), {k: v.numpy() for k, v in info.items()}, toy.data)


@pytest.mark.parametrize("name", list(FACTORIES))
def test_state_dict_dumps_and_loads_round_trip(name, toy, tmp_path):
    storage = toy.as_storage()
    s = seeded(FACTORIES[name](), 23)
    for b in (7, 11, 13):
        s.sample(storage, b)
    assert s.stats["batches"] == 3 and s.stats["samples"] == 31
    fresh = FACTORIES[name]()
    fresh.load_state_dict(s.state_dict())
    assert fresh.stats == s.stats
    s.dumps(tmp_path / "s")
    payload = json.loads((tmp_path / "s" / "sampler_state.json").read_text())
    assert payload["class"] == type(s).__name__
    assert payload["state"]["stats"] == s.stats
    other = FACTORIES[name]()
    other.loads(tmp_path / "s")
    assert other.stats == s.stats
    with pytest.raises(FileNotFoundError, match="no sampler state"):
        other.loads(tmp_path / "nothing")
    wrong_class = VIPSampler() if name != "vip" else TimeContrastiveSampler(2)
    with pytest.raises(ValueError, match=f"holds the state of a {type(s).__name__}"):
        wrong_class.loads(tmp_path / "s")
    payload["config"] = {**payload["config"], "extra_setting": 1}
    (tmp_path / "s" / "sampler_state.json").write_text(json.dumps(payload))
    with pytest.raises(ValueError, match="Build the sampler with the saved configuration"):
        FACTORIES[name]().loads(tmp_path / "s")


@pytest.mark.parametrize("name", list(FACTORIES))
def test_pickled_sampler_drops_its_cache_and_draws_the_same(name, toy):
    storage = toy.as_storage()
    s = seeded(FACTORIES[name](), 24)
    s.sample(storage, 64)
    assert s._cache is not None
    copy = pickle.loads(pickle.dumps(s))
    assert copy._cache is None
    assert copy.stats == s.stats
    for x in (s, copy):
        x._rng = torch.Generator().manual_seed(25)
    i1, f1 = s.sample(storage, 300)
    i2, f2 = copy.sample(storage, 300)
    assert torch.equal(i1, i2) and all(torch.equal(f1[k], f2[k]) for k in f1)
    check_any(name, s, i2.numpy(), {k: v.numpy() for k, v in f2.items()}, toy.data)
    # pickling left the original whole: it still builds an index for another storage
    index, info = s.sample(TensorStorage(toy.data.clone()), 300)
    check_any(name, s, index.numpy(), {k: v.numpy() for k, v in info.items()}, toy.data)


@pytest.mark.parametrize("name", list(FACTORIES))
def test_lazy_buffer_round_trip_extend_and_sample(name, toy, tmp_path):
    data = toy.data.exclude("pixels")
    half = int(data["episode"].numpy().searchsorted(9))  # whole episodes 0..8
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(len(data)),
        sampler=FACTORIES[name](),
        batch_size=2000,
        generator=torch.Generator().manual_seed(26),
    )
    rb.extend(data[:half])
    first = rb.sample()
    assert first["index"].max() < half
    rb.extend(data[half:])  # the index must be rebuilt over the new frames
    seen = np.unique(np.concatenate([rb.sample()["index"].numpy().ravel() for _ in range(3)]))
    assert seen.max() >= half
    rb.dumps(tmp_path / "rb")
    rb2 = TensorDictReplayBuffer(storage=LazyTensorStorage(len(data)), sampler=FACTORIES[name](), batch_size=2000)
    rb2.loads(tmp_path / "rb")
    assert rb2.sampler.stats == rb.sampler.stats
    batch = rb2.sample()
    check_any(name, rb2.sampler, batch["index"].numpy(), batch_info(batch, data), data)


def test_memmap_storage_buffer_samples_every_sampler(tmp_path, toy):
    data = toy.data.exclude("pixels")
    for name, factory in FACTORIES.items():
        rb = TensorDictReplayBuffer(
            storage=LazyMemmapStorage(len(data), scratch_dir=tmp_path / name),
            sampler=factory(),
            batch_size=1000,
            generator=torch.Generator().manual_seed(27),
        )
        rb.extend(data)
        index, info = rb.sampler.sample(rb.storage, 5000)
        check_any(name, rb.sampler, index.numpy(), {k: v.numpy() for k, v in info.items()}, data)


@pytest.fixture(scope="module")
def saved_toy(tmp_path_factory, toy):
    return OfflineDataset.load(toy.save(tmp_path_factory.mktemp("saved") / "toy").path)


@pytest.mark.parametrize("name", list(FACTORIES))
def test_loaded_dataset_buffer_with_prefetch_serves_valid_batches(name, saved_toy, toy):
    assert isinstance(saved_toy.data["pixels"], MemoryMappedTensor)
    rb = saved_toy.as_replay_buffer(
        FACTORIES[name](), batch_size=1500, generator=torch.Generator().manual_seed(28), prefetch=2
    )
    for _ in range(4):
        batch = rb.sample()
        index = batch["index"].numpy()
        check_any(name, rb.sampler, index, batch_info(batch, toy.data), toy.data)
        assert torch.equal(batch["pixels"], toy.data["pixels"][torch.from_numpy(index)])
        assert torch.equal(batch["mc_value"], toy.data["mc_value"][torch.from_numpy(index)])


# -- draw_ahead: batches drawn together, served one by one --------------------------------------
def same_batches(a, b):
    return all(torch.equal(i1, i2) and all(torch.equal(f1[k], f2[k]) for k in f1) for (i1, f1), (i2, f2) in zip(a, b, strict=True))


@pytest.mark.parametrize("name", list(FACTORIES))
def test_draw_ahead_serves_valid_batches_and_reseeding_reproduces(name, toy):
    storage = toy.as_storage()
    for bad in (0, 1.5):
        with pytest.raises(ValueError, match="draw_ahead must be an integer >= 1"):
            FACTORIES[name](draw_ahead=bad)
    s = seeded(FACTORIES[name](draw_ahead=4), 40)
    batches = [s.sample(storage, 300) for _ in range(6)]
    for index, info in batches:
        assert index.shape[0] == 300
        check_any(name, s, index.numpy(), {k: v.numpy() for k, v in info.items()}, toy.data)
    assert not torch.equal(batches[0][0], batches[1][0])
    assert s.stats["batches"] == 6 and s.stats["samples"] == 1800
    s._rng = torch.Generator().manual_seed(40)  # reseeding discards the drawn-ahead batches
    assert same_batches([s.sample(storage, 300) for _ in range(6)], batches)
    index, info = s.sample(storage, 70)  # another batch size: a new pool
    assert index.shape[0] == 70
    check_any(name, s, index.numpy(), {k: v.numpy() for k, v in info.items()}, toy.data)
    copy = pickle.loads(pickle.dumps(s))
    assert copy._cache is None and copy._pool is None


@pytest.mark.parametrize("name", list(FACTORIES))
def test_draw_ahead_resumes_from_its_state_dict(name, toy, tmp_path):
    storage = toy.as_storage()
    gen = torch.Generator().manual_seed(41)
    s = FACTORIES[name](draw_ahead=3)
    s._rng = gen
    s.sample(storage, 200)  # draws 3 batches, serves 1
    gen_state = gen.get_state()
    s.dumps(tmp_path / "s")
    state = s.state_dict()
    expected = [s.sample(storage, 200) for _ in range(4)]  # 2 from the pool, then a new pool
    for load in ("state_dict", "loads"):
        resumed = FACTORIES[name](draw_ahead=3)
        if load == "state_dict":
            resumed.load_state_dict(state)
        else:
            resumed.loads(tmp_path / "s")
        resumed._rng = torch.Generator()
        resumed._rng.set_state(gen_state)
        assert same_batches([resumed.sample(storage, 200) for _ in range(4)], expected), load
        assert resumed.stats == s.stats


def test_draw_ahead_pool_is_dropped_when_the_buffer_is_written(tmp_path):
    first = dense_random_td(seed=43, n=1500, tasks=2)
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(5000),
        sampler=ValueTripletSampler(0.1, draw_ahead=8),
        batch_size=5000,
        generator=torch.Generator().manual_seed(44),
    )
    rb.extend(first)
    assert set(rb.sample()["sampled_task"].unique().tolist()) == {0, 1}
    second = dense_random_td(seed=45, n=1500, tasks=1)
    second["task"] = torch.full_like(second["task"], 2)
    rb.extend(second)  # 7 drawn-ahead batches of the old data are left: they must not be served
    assert 2 in rb.sample()["sampled_task"].unique().tolist()
    rb.dumps(tmp_path / "rb")
    expected = [rb.sample()["index"] for _ in range(5)]
    rb2 = TensorDictReplayBuffer(
        storage=LazyTensorStorage(5000), sampler=ValueTripletSampler(0.1, draw_ahead=8), batch_size=5000
    )
    rb2.loads(tmp_path / "rb")  # storage, drawn-ahead batches and generator: the same next batches
    got = [rb2.sample()["index"] for _ in range(5)]
    assert all(torch.equal(a, b) for a, b in zip(expected, got, strict=True))
