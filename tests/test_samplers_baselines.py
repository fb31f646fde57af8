"""The baselines' samplers (TCN, VIP, SOM, the authors' temporal VEP) against exact
distributions enumerated here in plain Python, and truncated_geometric against its pmf.

Each distribution test lists every tuple a sampler may return with its exact probability
and compares the counts of >= 200k seeded draws by chi-square (threshold
``dof + 6 * sqrt(2 * dof)``); tuples outside the list must never appear.
"""

import math
from collections import Counter

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer, TensorStorage

from sampler_draws import BIG, draw, seeded
from vep_torchrl import (
    OccupancySampler,
    TemporalValueSampler,
    TimeContrastiveSampler,
    VIPSampler,
    make_toy_dataset,
)
from vep_torchrl.samplers import truncated_geometric

F32 = np.float32


# -- helpers ------------------------------------------------------------------------------
def episodes_td(lengths, tasks=None, values=None, episode_key="episode"):
    """Consecutive episodes of the given lengths (rows in order), with done flags."""
    n = int(sum(lengths))
    episode = np.repeat(np.arange(len(lengths)), lengths)
    done = np.zeros(n, dtype=bool)
    done[np.cumsum(lengths) - 1] = True
    task = np.zeros(len(lengths), dtype=np.int64) if tasks is None else np.asarray(tasks, dtype=np.int64)
    fields = {
        "task": torch.from_numpy(task[episode]),
        ("next", "done"): torch.from_numpy(done)[:, None],
        "step": torch.from_numpy(np.concatenate([np.arange(L) for L in lengths])),
    }
    if episode_key is not None:
        fields[episode_key] = torch.from_numpy(episode)
    if values is not None:
        fields["mc_value"] = torch.as_tensor(np.asarray(values, dtype=np.float32))
    return TensorDict(fields, batch_size=[n])


def starts_of(lengths):
    return np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(int)


def chi2_against(observed_tuples, probs, min_expected=5.0):
    """Chi-square of observed tuples against an exact {tuple: probability} table."""
    assert abs(sum(probs.values()) - 1.0) < 1e-9
    counts = Counter(map(tuple, observed_tuples))
    outside = set(counts) - set(probs)
    assert not outside, f"tuples that cannot be drawn: {sorted(outside)[:5]}"
    n = sum(counts.values())
    cells = [c for c, p in probs.items() if p > 0]
    expected = np.array([n * probs[c] for c in cells])
    assert expected.min() >= min_expected, "test design: too few draws per cell"
    observed = np.array([counts.get(c, 0) for c in cells], dtype=np.float64)
    chi2 = float(((observed - expected) ** 2 / expected).sum())
    dof = len(cells) - 1
    assert chi2 < dof + 6 * math.sqrt(2 * dof), (chi2, dof)


# -- TimeContrastiveSampler -----------------------------------------------------------------
def tcn_probs(lengths, d, neg_radius, same_side):
    """Exact P(anchor, positive, negative) rows: anchors uniform among those with a triplet,
    the positive uniform among valid positives, the negative uniform among valid negatives."""
    anchors = []
    for start, length in zip(starts_of(lengths), lengths, strict=True):
        for a in range(length):
            positives = []
            for p in range(length):
                dp = abs(p - a)
                if not 1 <= dp <= d:
                    continue
                radius = dp if neg_radius is None else neg_radius
                negatives = [
                    n for n in range(length)
                    if abs(n - a) > radius and (not same_side or (n - a) * (p - a) > 0)
                ]
                if negatives:
                    positives.append((p, negatives))
            if positives:
                anchors.append((start, a, positives))
    probs = {}
    for start, a, positives in anchors:
        for p, negatives in positives:
            for n in negatives:
                probs[(start + a, start + p, start + n)] = 1.0 / len(anchors) / len(positives) / len(negatives)
    return probs


@pytest.mark.parametrize(
    "d, neg_radius, same_side, draw_ahead",
    [
        (1, None, False, 1),
        (2, None, False, 1),
        (3, None, False, 1),
        (2, None, True, 1),
        (2, 3, False, 1),
        (1, 1, False, 1),
        (2, None, True, 3),
    ],
)
def test_tcn_triplets_follow_the_exact_distribution(d, neg_radius, same_side, draw_ahead):
    lengths = [3, 1, 5, 2, 8]
    td = episodes_td(lengths, tasks=[0, 0, 1, 1, 1])
    s = seeded(TimeContrastiveSampler(d, neg_radius=neg_radius, same_side=same_side, draw_ahead=draw_ahead), 1)
    index, info = draw(s, TensorStorage(td), batches=5)
    assert np.array_equal(info["positive_offset"], index[:, 1] - index[:, 0])
    assert np.array_equal(info["negative_offset"], index[:, 2] - index[:, 0])
    chi2_against(index, tcn_probs(lengths, d, neg_radius, same_side))


def test_tcn_errors():
    for bad in (0, 1.5, -1):
        with pytest.raises(ValueError, match="d_thresh must be an integer >= 1"):
            TimeContrastiveSampler(bad)
    with pytest.raises(ValueError, match=r"neg_radius must be an integer >= d_thresh \(3\)"):
        TimeContrastiveSampler(3, neg_radius=2)
    with pytest.raises(ValueError, match=r"same_side=True .* leave neg_radius=None"):
        TimeContrastiveSampler(1, neg_radius=2, same_side=True)
    short = TensorStorage(episodes_td([2, 2, 1]))
    with pytest.raises(ValueError, match=r"no episode is long enough .* at least 3 frames"):
        TimeContrastiveSampler(1).sample(short, 4)
    with pytest.raises(ValueError, match="at least 7 frames"):
        TimeContrastiveSampler(2, neg_radius=5).sample(TensorStorage(episodes_td([6, 3])), 4)
    with pytest.raises(KeyError, match="episode bounds need one of them"):
        TimeContrastiveSampler(1).sample(TensorStorage(TensorDict({"x": torch.zeros(5)}, batch_size=[5])), 4)


def ring_buffer_cut_mid_episode():
    """A full ring buffer (40 rows) without episode ids whose newest episode is unfinished:
    its last frame (the write cursor) is followed by an older episode's, with no done between."""
    lengths = [7, 9, 6, 11, 8, 10, 9]
    td = episodes_td(lengths, episode_key=None)
    td["true_episode"] = torch.from_numpy(np.repeat(np.arange(len(lengths)), lengths))
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(40), sampler=TimeContrastiveSampler(2), batch_size=8)
    n = int(sum(lengths)) - 4  # the last episode is cut 4 frames before its end
    for lo in range(0, n, 13):
        rb.extend(td[lo : min(lo + 13, n)])
    cursor = (n - 1) % 40
    rows = rb.storage.get(slice(None))
    assert len(rb) == 40
    assert rows["true_episode"][cursor] != rows["true_episode"][cursor + 1]
    assert not rows["next", "done"][cursor].any()
    return rb, cursor


def check_tuples_stay_in_true_episodes(storage, cursor):
    true_episode = storage.get(slice(None))["true_episode"].numpy()
    for sampler, width in ((TimeContrastiveSampler(2), 3), (VIPSampler(), 4), (OccupancySampler(0.9), 2)):
        index, _ = draw(seeded(sampler, 3), storage, batches=1, batch_size=20_000)
        assert index.max() < 40
        for c in range(1, width):
            assert np.array_equal(true_episode[index[:, c]], true_episode[index[:, 0]]), type(sampler).__name__
        assert (index[:, :width] <= cursor).any() and (index[:, :width] > cursor).any()


def test_episodes_split_at_a_full_ring_buffers_write_cursor():
    rb, cursor = ring_buffer_cut_mid_episode()
    check_tuples_stay_in_true_episodes(rb.storage, cursor)


def test_episodes_split_at_the_write_cursor_after_the_buffer_is_reloaded(tmp_path):
    rb, cursor = ring_buffer_cut_mid_episode()
    rb.dumps(tmp_path / "rb")
    rb2 = TensorDictReplayBuffer(storage=LazyTensorStorage(40), sampler=TimeContrastiveSampler(2), batch_size=8)
    rb2.loads(tmp_path / "rb")
    assert torch.equal(rb2.storage.get(slice(None))["true_episode"], rb.storage.get(slice(None))["true_episode"])
    check_tuples_stay_in_true_episodes(rb2.storage, cursor)


# -- VIPSampler --------------------------------------------------------------------------------
def vip_probs(lengths):
    usable = [(s, L) for s, L in zip(starts_of(lengths), lengths, strict=True) if L >= 3]
    probs = {}
    for base, L in usable:
        for start in range(L - 2):
            for goal in range(start + 1, L):
                for t in range(start, goal):
                    p = 1 / len(usable) / (L - 2) / (L - 1 - start) / (goal - start)
                    probs[(base + start, base + goal, base + t, base + t + 1)] = p
    return probs


@pytest.mark.parametrize("bounds", ["done and episode", "episode only", "done only"])
def test_vip_tuples_follow_the_exact_distribution(bounds):
    lengths = [2, 3, 5, 1, 8]
    td = episodes_td(lengths, episode_key=None if bounds == "done only" else "episode")
    if bounds == "episode only":
        td = td.exclude(("next", "done"))
    s = seeded(VIPSampler(), 4)
    index, info = draw(s, TensorStorage(td), batches=5)
    assert np.array_equal(info["horizon"], index[:, 1] - index[:, 2])
    chi2_against(index, vip_probs(lengths))


def test_vip_needs_an_episode_of_three_frames():
    with pytest.raises(ValueError, match="at least 3 frames; the longest has 2"):
        VIPSampler().sample(TensorStorage(episodes_td([2, 1, 2])), 4)


# -- truncated_geometric and OccupancySampler ----------------------------------------------------
def geometric_pmf(horizon, gamma):
    k = np.arange(1, horizon + 1)
    if gamma == 1.0:
        return np.full(horizon, 1.0 / horizon)
    w = gamma ** (k - 1.0)
    return w / w.sum()


@pytest.mark.parametrize("gamma", [0.3, 0.9, 0.99, 1.0])
@pytest.mark.parametrize("horizon", [1, 2, 7, 40])
def test_truncated_geometric_matches_its_pmf(gamma, horizon):
    u = np.random.default_rng(5).random(200_000)
    k = truncated_geometric(u, np.full(u.size, horizon), gamma)
    assert k.min() >= 1 and k.max() <= horizon
    if horizon == 1:
        assert (k == 1).all()
        return
    pmf = geometric_pmf(horizon, gamma)
    counts = np.bincount(k - 1, minlength=horizon).astype(np.float64)
    expected = u.size * pmf
    # pool the far tail (tiny expected counts) into one cell
    keep = expected >= 5
    assert keep[: keep.sum()].all()  # the pmf decreases: the small cells are a tail
    obs, exp = list(counts[keep]), list(expected[keep])
    if (~keep).any():  # pool the far tail, and fold it into the last cell if still small
        tail_obs, tail_exp = counts[~keep].sum(), expected[~keep].sum()
        if tail_exp >= 5:
            obs.append(tail_obs), exp.append(tail_exp)
        else:
            obs[-1] += tail_obs
            exp[-1] += tail_exp
    obs, exp = np.array(obs), np.array(exp)
    chi2 = float(((obs - exp) ** 2 / exp).sum())
    dof = obs.size - 1
    assert chi2 < dof + 6 * math.sqrt(2 * dof), (chi2, dof)


@pytest.mark.parametrize("gamma", [0.5, 0.9, 1.0])
def test_truncated_geometric_inverts_the_exact_cdf(gamma):
    # P(k <= m) = (1 - gamma**m) / (1 - gamma**H): u just below it gives k <= m, just above k > m
    horizon = 12
    pmf = geometric_pmf(horizon, gamma)
    cdf = np.cumsum(pmf)[:-1]
    eps = 1e-9
    below = truncated_geometric(cdf - eps, np.full(cdf.size, horizon), gamma)
    above = truncated_geometric(cdf + eps, np.full(cdf.size, horizon), gamma)
    assert np.array_equal(below, np.arange(1, horizon))
    assert np.array_equal(above, np.arange(2, horizon + 1))
    edge = truncated_geometric(np.array([0.0, np.nextafter(1.0, 0.0)]), np.array([horizon, horizon]), gamma)
    assert edge.tolist() == [1, horizon]


def test_truncated_geometric_takes_one_horizon_per_draw():
    rng = np.random.default_rng(6)
    horizon = rng.integers(1, 6, 200_000)
    k = truncated_geometric(rng.random(horizon.size), horizon, 0.7)
    assert ((k >= 1) & (k <= horizon)).all()
    for h in range(2, 6):
        sel = k[horizon == h]
        probs = {(i + 1,): p for i, p in enumerate(geometric_pmf(h, 0.7))}
        chi2_against(sel[:, None], probs)


def som_probs(lengths, tasks, gamma, negative):
    starts = starts_of(lengths)
    episode_of = np.repeat(np.arange(len(lengths)), lengths)
    task_of = np.asarray(tasks)[episode_of]
    anchors = [(e, a) for e, L in enumerate(lengths) for a in range(L - 1)]
    probs = {}
    for e, a in anchors:
        L = lengths[e]
        row = starts[e] + a
        if negative == "other_episode":
            pool = np.flatnonzero(episode_of != e)
        elif negative == "same_task":
            pool = np.flatnonzero((episode_of != e) & (task_of == tasks[e]))
        else:
            pool = np.flatnonzero(task_of != tasks[e])
        for k, pk in enumerate(geometric_pmf(L - 1 - a, gamma), start=1):
            for n in pool:
                probs[(row, row + k, int(n))] = pk / len(anchors) / len(pool)
    return probs


@pytest.mark.parametrize(
    "gamma, negative, tasks",
    [
        (0.5, "other_episode", [0, 0, 0, 1, 1, 2]),
        (0.9, "same_task", [0, 0, 0, 1, 1, 1]),
        (1.0, "other_task", [0, 0, 0, 1, 1, 2]),
        (0.7, "other_task", [0, 1, 0, 1, 0, 1]),
    ],
)
def test_occupancy_triplets_follow_the_exact_distribution(gamma, negative, tasks):
    lengths = [3, 5, 1, 4, 2, 3]
    s = seeded(OccupancySampler(gamma, negative=negative), 7)
    index, info = draw(s, TensorStorage(episodes_td(lengths, tasks=tasks)), batches=6)
    assert np.array_equal(info["positive_offset"], index[:, 1] - index[:, 0])
    chi2_against(index, som_probs(lengths, tasks, gamma, negative))


def test_occupancy_errors():
    for bad in (0.0, 1.5, -0.2):
        with pytest.raises(ValueError, match=r"gamma must lie in \(0, 1\]"):
            OccupancySampler(bad)
    with pytest.raises(ValueError, match="negative must be one of"):
        OccupancySampler(negative="far")
    with pytest.raises(ValueError, match="at least 2 frames"):
        OccupancySampler().sample(TensorStorage(episodes_td([1, 1, 1])), 4)
    with pytest.raises(ValueError, match="at least two episodes; the storage holds one"):
        OccupancySampler().sample(TensorStorage(episodes_td([6])), 4)
    with pytest.raises(ValueError, match=r"two episodes per task; task\(s\) \[1\] have one"):
        OccupancySampler(negative="same_task").sample(TensorStorage(episodes_td([3, 4, 5], tasks=[0, 0, 1])), 4)
    with pytest.raises(ValueError, match="at least two tasks; the storage holds one"):
        OccupancySampler(negative="other_task").sample(TensorStorage(episodes_td([3, 4])), 4)


# -- TemporalValueSampler ----------------------------------------------------------------------
def temporal_parts(values, lengths, tasks, max_len, v_thresh):
    """For every valued frame: its valid positives and, per positive, its negatives."""
    values = np.asarray(values, dtype=np.float32)
    ends = np.repeat(np.cumsum(lengths) - 1, lengths)  # last row of each row's episode
    task_of = np.repeat(np.asarray(tasks), lengths)
    parts = {}
    for a in np.flatnonzero(values > 0):
        last = ends[a]
        positives = [
            p for p in range(a + 1, min(a + max_len, last) + 1)
            if v_thresh is None or values[p] <= values[a] + F32(v_thresh)
        ]
        parts[int(a)] = (positives, {p: list(range(p + 1, last + 1)) for p in positives})
    return parts, task_of


def acceptance(parts, a):
    positives, negatives = parts[a]
    return 0.0 if not positives else sum(1 for p in positives if negatives[p]) / len(positives)


TEMPORAL_LENGTHS = [6, 5, 7, 6, 2, 6]
TEMPORAL_TASKS = [0, 0, 1, 1, 2, 3]
TEMPORAL_VALUES = [
    0.5, 0.6, 0.7, 0.8, 1.0, 0.0,  # task 0
    0.8, 0.9, 0.95, 0.0, 0.0,
    0.3, 0.25, 0.45, 0.5, 0.7, 0.0, 0.0,  # task 1: values that fall, or rise by more than v_thresh
    0.6, 0.6, 0.8, 0.9, 0.0, 0.0,
    0.0, 0.0,  # task 2: no valued frame, never sampled
    0.4, 0.56, 0.56, 0.74, 0.0, 0.0,  # task 3
]


def test_temporal_triplets_with_one_task_follow_the_exact_distribution():
    max_len, v_thresh = 2, 0.15
    td = episodes_td(TEMPORAL_LENGTHS, tasks=TEMPORAL_TASKS, values=TEMPORAL_VALUES)
    s = seeded(TemporalValueSampler(v_thresh, max_len=max_len, tasks_per_sample=1), 8)
    index, info = draw(s, TensorStorage(td), batches=5)
    assert index.shape == (5 * BIG, 1, 3)
    parts, task_of = temporal_parts(TEMPORAL_VALUES, TEMPORAL_LENGTHS, TEMPORAL_TASKS, max_len, v_thresh)
    valued_tasks = sorted({int(task_of[a]) for a in parts})
    assert valued_tasks == [0, 1, 3]
    n_t = Counter(int(task_of[a]) for a in parts)
    q = {}
    for a, (positives, negatives) in parts.items():
        for p in positives:
            for n in negatives[p]:
                q[(a, p, n)] = 1 / len(valued_tasks) / n_t[int(task_of[a])] / len(positives) / len(negatives[p])
    z = sum(q.values())  # rejected draws are redrawn: the accepted ones, renormalised
    chi2_against(index[:, 0], {k: v / z for k, v in q.items()})
    assert np.array_equal(info["g"], np.asarray(TEMPORAL_VALUES, dtype=np.float32)[index[:, 0, 0]])
    assert np.array_equal(info["sampled_task"][:, 0, 0], task_of[index[:, 0, 0]])
    assert s.stats["redraws"] > 0


def test_temporal_anchor_pairs_follow_the_exact_distribution():
    # the second anchor: uniform among the frames of its task with the value nearest the first
    max_len, v_thresh = 2, None
    td = episodes_td(TEMPORAL_LENGTHS, tasks=TEMPORAL_TASKS, values=TEMPORAL_VALUES)
    s = seeded(TemporalValueSampler(v_thresh, max_len=max_len, tasks_per_sample=2), 9)
    index, info = draw(s, TensorStorage(td), batches=5)
    values = np.asarray(TEMPORAL_VALUES, dtype=np.float32)
    parts, task_of = temporal_parts(values, TEMPORAL_LENGTHS, TEMPORAL_TASKS, max_len, v_thresh)
    by_task = {}
    for a in parts:
        by_task.setdefault(int(task_of[a]), []).append(a)
    tasks = sorted(by_task)
    q = {}
    for t0 in tasks:
        for t1 in tasks:
            if t1 == t0:
                continue
            for a0 in by_task[t0]:
                dist = {a: abs(float(values[a]) - float(values[a0])) for a in by_task[t1]}
                best = min(dist.values())
                nearest = [a for a in by_task[t1] if dist[a] == best]
                assert len({float(values[a]) for a in nearest}) == 1  # no equidistant values
                for a1 in nearest:
                    p = 1 / (len(tasks) * (len(tasks) - 1)) / len(by_task[t0]) / len(nearest)
                    p *= acceptance(parts, a0) * acceptance(parts, a1)
                    if p > 0:
                        q[(a0, a1)] = p
    z = sum(q.values())
    chi2_against(index[:, :, 0], {k: v / z for k, v in q.items()})
    assert (info["sampled_task"][:, 0, 0] != info["sampled_task"][:, 1, 0]).all()


def test_temporal_samples_meet_every_constraint_on_a_toy_dataset():
    ds = make_toy_dataset(num_tasks=3, episodes_per_task=8, size=8)
    ds.add_values(gamma=0.95, reset_on_reward=True)
    data = ds.data
    values = data["mc_value"].numpy()
    task = data["task"].numpy()
    episode = data["episode"].numpy()
    v_thresh, max_len, s_tasks = 0.05, 3, 3
    s = seeded(TemporalValueSampler(v_thresh, max_len=max_len, tasks_per_sample=s_tasks), 10)
    index, info = draw(s, ds.as_storage(), batches=2)
    a, p, n = index[..., 0], index[..., 1], index[..., 2]
    st = info["sampled_task"]
    assert st.shape == index.shape and (st == st[..., :1]).all()
    assert (np.sort(st[:, :, 0], axis=1) == np.arange(3)).all()  # S distinct tasks
    assert np.array_equal(task[a], st[..., 0])
    assert (values[a] > 0).all()
    assert np.array_equal(info["g"], values[a[:, 0]])
    assert (np.equal(episode[p], episode[a]) & np.equal(episode[n], episode[a])).all()
    assert ((p - a >= 1) & (p - a <= max_len) & (n > p)).all()
    assert (values[p] <= values[a] + F32(v_thresh)).all()
    # rows s > 0: the anchor's value is the nearest to the first anchor's among its task's
    v0 = values[a[:, 0]].astype(np.float64)
    for t in range(3):
        pool = np.unique(values[(task == t) & (values > 0)]).astype(np.float64)
        for row in range(1, s_tasks):
            sel = st[:, row, 0] == t
            best = np.abs(pool[None, :] - v0[sel][:, None]).min(1)
            got = np.abs(values[a[sel, row]].astype(np.float64) - v0[sel])
            assert np.array_equal(got, best)


def test_temporal_errors():
    with pytest.raises(ValueError, match="v_thresh must be > 0 or None"):
        TemporalValueSampler(0.0)
    with pytest.raises(ValueError, match="max_len must be an integer >= 1"):
        TemporalValueSampler(0.1, max_len=0)
    with pytest.raises(ValueError, match="tasks_per_sample must be an integer >= 1"):
        TemporalValueSampler(0.1, tasks_per_sample=0)
    td = episodes_td(TEMPORAL_LENGTHS, tasks=TEMPORAL_TASKS, values=TEMPORAL_VALUES)
    with pytest.raises(ValueError, match=r"tasks_per_sample=4 but only 3 task\(s\)"):
        TemporalValueSampler(0.1, tasks_per_sample=4).sample(TensorStorage(td), 4)
    pairs = episodes_td([2, 2, 2], values=[0.9, 1.0] * 3)  # the positive is always the last frame
    with pytest.raises(RuntimeError, match="found no later frame within max_len=1"):
        TemporalValueSampler(0.2, tasks_per_sample=1, max_redraws=3).sample(TensorStorage(pairs), 8)
    with pytest.raises(KeyError, match="add_values"):
        TemporalValueSampler(0.1).sample(TensorStorage(td.exclude("mc_value")), 4)
