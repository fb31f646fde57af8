"""Offline diagnostics of a frozen encoder: does it relate states across tasks by progress?

Each measure works on embeddings ``z`` with their Monte Carlo values ``v`` (paper Eq. 3),
task ids and episode positions, so it can be checked on synthetic embeddings whose answers
are known (``tests/test_diagnostics.py``):

- ``value_probe``: a ridge-regularised linear layer fit to ``v`` by least squares (the
  authors' check: a linear layer on frozen embeddings fit with MSE), R² on held-out
  episodes of the fitting tasks and on unseen tasks;
- ``cross_task_alignment``: for frames of task i, the mean value error of their nearest
  neighbour among task j's frames, next to the error of the same neighbours shuffled among
  task i's frames (the ratio is < 1 when equal progress embeds together across tasks, ~1
  when it does not, collapsed embeddings included);
- ``task_identifiability``: held-out accuracy of a linear (softmax) classifier predicting
  the task from the embedding, next to chance (lower: more task-agnostic);
- ``temporal_smoothness``: mean distance between consecutive frames' embeddings over the
  mean distance between random pairs (lower: smoother along episodes);
- ``triplet_accuracy``: the share of value-matched (anchor, positive, negative) triplets
  (paper Algorithm 1, drawn by ``held_out_triplets``) whose anchor embeds closer to its
  positive than to its negative: whether the VEP objective (Eq. 1) holds on frames it was
  not trained on (0.5: chance);
- ``state_ceiling``: R² of gradient-boosted trees (scikit-learn) fit on the simulator
  ``state`` recorded beside the frames, scored on the value probe's held-out frames: how
  much of the value the state makes readable, the ceiling a frame encoder is read against.

Distances are Euclidean between L2-normalised embeddings, the geometry the contrastive
losses train. ``embed_frames`` draws the frames (seeded) and embeds them.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import torch
from torch import nn

from .data.dataset import read_rows
from .data.schema import STATE
from .devices import module_device, to_device
from .samplers.frame_stack import episode_starts, stack_index

__all__ = [
    "ceiling_fraction",
    "cross_task_alignment",
    "diagnose",
    "embed_frames",
    "embed_rows",
    "evaluate_encoders",
    "held_out_triplets",
    "probe_split",
    "split_episodes",
    "state_ceiling",
    "state_features",
    "task_identifiability",
    "temporal_smoothness",
    "triplet_accuracy",
    "tsne_map",
    "value_probe",
]


def _normalise(z: torch.Tensor) -> torch.Tensor:
    return nn.functional.normalize(z.double(), dim=-1)


def split_episodes(
    episode: torch.Tensor, task: torch.Tensor, generator: torch.Generator, held_out: float = 0.3, *, minimum: int = 1
) -> torch.Tensor:
    """A mask of held-out frames: ``held_out`` of each task's episodes (at least ``minimum``
    where a task has more, never all of them), whole episodes so that neighbouring frames
    never leak."""
    mask = torch.zeros(len(episode), dtype=torch.bool)
    for t in torch.unique(task).tolist():
        ids = torch.unique(episode[task == t])
        if ids.numel() < 2:
            continue
        k = min(ids.numel() - 1, max(minimum, round(held_out * ids.numel())))
        mask |= torch.isin(episode, ids[torch.randperm(ids.numel(), generator=generator)[:k]])
    return mask


def _r2(pred: torch.Tensor, target: torch.Tensor) -> float:
    total = ((target - target.mean()) ** 2).sum()
    return float(1.0 - ((target - pred) ** 2).sum() / total) if total > 0 else math.nan


def probe_split(task: torch.Tensor, episode: torch.Tensor, fit_tasks, *, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """The value probe's frames: ``(fit, scored)`` positions among the ``fit_tasks``' frames,
    whole episodes each (the scored ones are held out, seeded by ``seed``)."""
    fitting = torch.isin(task, torch.as_tensor(list(fit_tasks)))
    held = split_episodes(episode[fitting], task[fitting], torch.Generator().manual_seed(seed))
    rows = fitting.nonzero().squeeze(1)
    return rows[~held], rows[held]


def value_probe(
    z: torch.Tensor, value: torch.Tensor, task: torch.Tensor, episode: torch.Tensor, fit_tasks, *, ridge: float = 1e-3, seed: int = 0,
    splits: int = 1,
) -> dict[str, Any]:
    """R² of a linear probe fit on the ``fit_tasks``' frames outside held-out episodes:
    on their held-out episodes (``r2_fit_tasks``) and on the other tasks (``r2_unseen_tasks``).

    ``splits`` > 1 adds ``r2_fit_tasks_splits``: the held-out R² over that many seeded
    partitions of the episodes (seeds ``seed``, ``seed + 1``, ...; the first is
    ``r2_fit_tasks``), how much of the figure is the draw of the scored episodes where a
    dataset holds few long ones."""
    x = torch.cat([z.double(), torch.ones(len(z), 1, dtype=torch.float64)], 1)
    v = value.double()
    reg = ridge * torch.eye(x.shape[1], dtype=torch.float64)
    reg[-1, -1] = 0.0  # the bias is not shrunk

    def fit(s: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        train_idx, test_idx = probe_split(task, episode, fit_tasks, seed=s)
        a = x[train_idx]
        return torch.linalg.solve(a.T @ a + reg * len(a), a.T @ v[train_idx]), train_idx, test_idx

    w, train_idx, test_idx = fit(seed)
    out = {"r2_fit_tasks": _r2(x[test_idx] @ w, v[test_idx]), "frames_fit": len(train_idx)}
    unseen = ~torch.isin(task, torch.as_tensor(list(fit_tasks)))
    out["r2_unseen_tasks"] = _r2(x[unseen] @ w, v[unseen]) if unseen.any() else math.nan
    if splits > 1:
        others = (fit(seed + k) for k in range(1, splits))
        out["r2_fit_tasks_splits"] = [out["r2_fit_tasks"], *(_r2(x[scored] @ w_k, v[scored]) for w_k, _, scored in others)]
    return out


def cross_task_alignment(z: torch.Tensor, value: torch.Tensor, task: torch.Tensor, *, seed: int = 0, shuffles: int = 8) -> dict[str, Any]:
    """Per ordered task pair (i, j): the mean |v - v_nn| of task i's frames against their
    nearest task-j neighbour, the same with the neighbours shuffled among task i's frames,
    and their ratio (< 1: the pairing carries value; about 1: it does not).

    The baseline keeps the neighbours and only breaks the pairing (``shuffles`` seeded
    permutations), so it is 1 in expectation whenever the embedding says nothing about
    value. Against uniformly drawn task-j frames instead, a collapsed or hub-ridden
    embedding, whose nearest neighbours are always the same few frames of middling value,
    scores well below 1 without matching anything."""
    zn, v = _normalise(z), value.double()
    gen = torch.Generator().manual_seed(seed)
    pairs, ratios = {}, []
    tasks = torch.unique(task).tolist()
    for i in tasks:
        for j in tasks:
            if i == j:
                continue
            a, b = task == i, task == j
            matched = v[b][torch.cdist(zn[a], zn[b]).argmin(1)]
            error = float((v[a] - matched).abs().mean())
            n = int(a.sum())
            shuffled = torch.stack([matched[torch.randperm(n, generator=gen)] for _ in range(shuffles)])
            baseline = float((v[a] - shuffled).abs().mean())
            ratio = error / baseline if baseline > 0 else math.nan
            pairs[f"{i}->{j}"] = {"nn_value_error": error, "shuffled_value_error": baseline, "ratio": ratio}
            ratios.append(ratio)
    return {"pairs": pairs, "mean_ratio": float(sum(ratios) / len(ratios)) if ratios else math.nan}


def task_identifiability(
    z: torch.Tensor, task: torch.Tensor, episode: torch.Tensor, *, steps: int = 300, seed: int = 0
) -> dict[str, float]:
    """Held-out (whole episodes of every task) accuracy of a softmax classifier of the task,
    and chance (the most frequent task's share of the held-out frames)."""
    held = split_episodes(episode, task, torch.Generator().manual_seed(seed))
    zn = _normalise(z).float()
    classes, y = torch.unique(task, return_inverse=True)
    torch.manual_seed(seed)
    clf = nn.Linear(zn.shape[1], classes.numel())
    optimizer = torch.optim.LBFGS(clf.parameters(), max_iter=steps, line_search_fn="strong_wolfe")

    def closure():
        optimizer.zero_grad()
        loss = nn.functional.cross_entropy(clf(zn[~held]), y[~held]) + 1e-4 * clf.weight.square().sum()
        loss.backward()
        return loss

    optimizer.step(closure)
    with torch.no_grad():
        accuracy = float((clf(zn[held]).argmax(1) == y[held]).double().mean())
    chance = float(torch.bincount(y[held], minlength=classes.numel()).max()) / max(int(held.sum()), 1)
    return {"accuracy": accuracy, "chance": chance}


def temporal_smoothness(z: torch.Tensor, episode: torch.Tensor, step: torch.Tensor, *, seed: int = 0) -> dict[str, float]:
    """Mean distance between embeddings of consecutive frames of an episode, over the mean
    distance between random frame pairs."""
    zn = _normalise(z)
    order = torch.argsort(episode * (int(step.max()) + 1) + step)
    e, s, zs = episode[order], step[order], zn[order]
    consecutive = (e[1:] == e[:-1]) & (s[1:] == s[:-1] + 1)
    if not consecutive.any():
        return {"consecutive_distance": math.nan, "random_distance": math.nan, "ratio": math.nan}
    near = float((zs[1:] - zs[:-1]).norm(dim=1)[consecutive].mean())
    gen = torch.Generator().manual_seed(seed)
    a, b = torch.randint(0, len(zn), (2, 4 * len(zn)), generator=gen)
    far = float((zn[a] - zn[b]).norm(dim=1).mean())
    return {"consecutive_distance": near, "random_distance": far, "ratio": near / far if far > 0 else math.nan}


def triplet_accuracy(z: torch.Tensor, triplets: torch.Tensor) -> dict[str, float]:
    """The share of ``triplets`` (``[T, 3]`` positions into ``z``: anchor, positive,
    negative) whose anchor is closer to its positive than to its negative: in the raw
    embedding (``euclidean``, the geometry of paper Eq. 1) and between L2-normalised
    embeddings (``cosine``). Ties count half, so a collapsed embedding scores 0.5."""
    out = {}
    for name, e in (("euclidean", z.double()), ("cosine", _normalise(z))):
        a, p, n = e[triplets[:, 0]], e[triplets[:, 1]], e[triplets[:, 2]]
        d_pos, d_neg = (a - p).square().sum(1), (a - n).square().sum(1)
        out[name] = float(((d_pos < d_neg).double() + 0.5 * (d_pos == d_neg).double()).mean()) if len(triplets) else math.nan
    out["triplets"] = len(triplets)
    return out


def held_out_triplets(dataset, rows: torch.Tensor, count: int, *, v_thresh: float = 0.1, seed: int = 0) -> torch.Tensor:
    """``[count, 3]`` dataset rows: value-matched triplets (paper Algorithm 1, as
    :class:`~vep_torchrl.samplers.ValueTripletSampler` draws them with ``v_thresh``) among
    the storage rows ``rows`` only (e.g. held-out episodes), seeded."""
    from .samplers import ValueTripletSampler
    from .samplers.subset import SubsetSampler

    sampler = SubsetSampler(ValueTripletSampler(v_thresh=v_thresh), torch.sort(rows).values)
    sampler._rng = torch.Generator().manual_seed(int(seed))
    index, _ = sampler.sample(dataset.as_storage(), int(count))
    return torch.as_tensor(index)


def state_features(data, rows: torch.Tensor) -> torch.Tensor:
    """The tree features of dataset ``rows``: the recorded ``state`` of the frame and of the
    frame before it in its episode (the frame itself at an episode's first step), so that
    velocities, like those a frame stack shows, are readable."""
    state, step = data[STATE], data["step"]
    previous = torch.where(step[rows] > 0, rows - 1, rows)
    return torch.cat([state[rows].reshape(len(rows), -1), state[previous].reshape(len(rows), -1)], 1).float()


def state_ceiling(data, fit_rows: torch.Tensor, score_rows: torch.Tensor, *, max_fit: int = 50_000, seed: int = 0) -> dict[str, Any]:
    """R² on ``score_rows`` of gradient-boosted trees (scikit-learn's
    ``HistGradientBoostingRegressor``, seeded) fit to ``mc_value`` from
    :func:`state_features` of ``fit_rows``: one model per task, fit on that task's
    ``fit_rows`` (at most ``max_fit`` of them, drawn seeded), since a state's layout is the
    task's own (two games' RAM bytes mean different things), and stopped early on whole
    held-out episodes (:func:`_fit_trees`). ``r2`` pools every scored frame
    (each predicted by its task's model); ``r2_per_task`` gives each task's.

    Read a frame probe's R² on the same ``score_rows`` against this, not against 1: the
    share of the value (paper Eq. 3) that the simulator state makes readable. A dataset
    without ``state`` gives ``{"available": False, "reason": ...}``."""
    if STATE not in data.keys():
        return {"available": False, "reason": "the dataset records no simulator state (key 'state'); collect it again to get the ceiling."}
    fit_rows, score_rows = torch.as_tensor(fit_rows).reshape(-1), torch.as_tensor(score_rows).reshape(-1)
    task, value = data["task"], data["mc_value"]
    fit_task, score_task = task[fit_rows], task[score_rows]
    pred = torch.full((len(score_rows),), math.nan, dtype=torch.float64)
    per_task, fitted = {}, 0
    for t in torch.unique(score_task).tolist():
        rows = fit_rows[fit_task == t]
        if len(rows) < 20:
            return {"available": False, "reason": f"too few frames of task {t} for the trees ({len(rows)} to fit)."}
        if len(rows) > max_fit:
            rows = torch.sort(rows[torch.randperm(len(rows), generator=torch.Generator().manual_seed(seed))[:max_fit]]).values
        here = score_task == t
        pred[here] = torch.from_numpy(_fit_trees(data, rows, score_rows[here], seed))
        per_task[int(t)] = _r2(pred[here], value[score_rows[here]].double())
        fitted += len(rows)
    if len(score_rows) < 2:
        return {"available": False, "reason": f"too few frames to score the trees on ({len(score_rows)})."}
    return {"available": True, "r2": _r2(pred, value[score_rows].double()), "r2_per_task": per_task, "frames_fit": fitted,
            "frames_scored": len(score_rows), "state_width": int(data[STATE][:1].reshape(1, -1).shape[1]),
            "model": "HistGradientBoostingRegressor per task on the state and the previous frame's, "
                     "stopped early (<= 300 iterations) on 15% of the fit episodes"}


def _fit_trees(data, rows: torch.Tensor, score_rows: torch.Tensor, seed: int):
    """Trees fit on ``rows``, stopped early on whole held-out episodes of them, and their
    predictions for ``score_rows``.

    scikit-learn's own early stopping validates on random rows, which share episodes (and
    so almost their values) with the rows fit: it never sees the trees memorise episodes.
    Here 15% of the fit episodes are held out instead, the trees grow up to 300 iterations
    on the rest, and the iteration count that scores best on those episodes is kept (none
    at all, the mean, when no iteration beats it), so that the ceiling is not lowered by
    overfitting."""
    from sklearn.ensemble import HistGradientBoostingRegressor

    episode, value = data["episode"][rows], data["mc_value"][rows].double()
    valid = split_episodes(episode, torch.zeros_like(episode), torch.Generator().manual_seed(seed), 0.15)
    x, x_score = state_features(data, rows).numpy(), state_features(data, score_rows).numpy()
    trees = HistGradientBoostingRegressor(max_iter=300, early_stopping=False, random_state=seed)
    trees.fit(x[~valid.numpy()], value[~valid].numpy())
    target = value[valid]
    best, best_r2 = None, _r2(torch.full_like(target, float(value[~valid].mean())), target)
    for k, guess in enumerate(trees.staged_predict(x[valid.numpy()])):
        r2 = _r2(torch.from_numpy(guess), target)
        if r2 > best_r2:
            best, best_r2 = k, r2
    if best is None:
        return torch.full((len(score_rows),), float(value[~valid].mean()), dtype=torch.float64).numpy()
    return next(itertools.islice(trees.staged_predict(x_score), best, None))


def ceiling_fraction(r2: float | None, ceiling: dict[str, Any] | None) -> float:
    """``r2`` as a fraction of a :func:`state_ceiling` (NaN where there is none)."""
    if r2 is None or not ceiling or not ceiling.get("available") or not ceiling["r2"] > 0:
        return math.nan
    return float(r2) / float(ceiling["r2"])


def _frames_per_input(encoder: nn.Module, channels: int) -> int:
    """How many consecutive dataset frames ``encoder`` reads stacked on channels (1, or the
    ``frame_stack`` it was pretrained with)."""
    wanted = int(getattr(encoder, "in_channels", channels))
    if wanted % channels:
        raise ValueError(f"the encoder reads {wanted} channels, not a whole number of the dataset's {channels}-channel frames: "
                         "evaluate it on data of the observation it was trained on.")
    return wanted // channels


@torch.no_grad()
def embed_frames(encoder: nn.Module, dataset, *, frames_per_task: int = 2000, seed: int = 0, batch: int = 256) -> dict[str, torch.Tensor]:
    """Embeddings of up to ``frames_per_task`` valued frames (``mc_value > 0``) per task, drawn
    as whole episodes in a seeded order, with their values, tasks, episodes, steps and rows
    (``index``).

    An encoder pretrained on frame stacks (``in_channels`` a multiple k of the frames') embeds
    each frame with its episode's k - 1 previous ones, padded at the start as in training."""
    if not dataset.has_values:
        raise ValueError("the dataset has no mc_value: add values first (vep values PATH --gamma 0.95).")
    data = dataset.data
    value, task, episode = data["mc_value"], data["task"], data["episode"]
    gen = torch.Generator().manual_seed(seed)
    chosen = []
    for t in torch.unique(task).tolist():
        ids = torch.unique(episode[task == t])
        picked, count = [], 0
        for e in ids[torch.randperm(ids.numel(), generator=gen)].tolist():
            frames = ((episode == e) & (value > 0)).nonzero().squeeze(1)
            picked.append(frames[: frames_per_task - count])
            count += len(picked[-1])
            if count >= frames_per_task:
                break
        chosen.append(torch.cat(picked))
    index = torch.cat(chosen)
    z = embed_rows(encoder, data, index, batch=batch)
    return {"z": z, "value": value[index].float(), "task": task[index], "episode": episode[index], "step": data["step"][index],
            "index": index}


@torch.no_grad()
def embed_rows(encoder: nn.Module, data, index: torch.Tensor, *, batch: int = 256) -> torch.Tensor:
    """``[len(index), D]`` float embeddings of the dataset rows ``index`` (``data``: the flat
    TensorDict), in eval mode (restored after), on the CPU: the frames go to the encoder's
    device, the embeddings come back. An encoder pretrained on frame stacks (``in_channels``
    a multiple k of the frames') embeds each frame with its episode's k - 1 previous ones,
    padded at the start as in training."""
    k = _frames_per_input(encoder, data["pixels"].shape[1])
    device = module_device(encoder)
    starts = episode_starts(data["episode"]) if k > 1 else None
    was_training = encoder.training
    encoder.eval()
    z = []
    try:
        for i in range(0, len(index), batch):
            part = index[i : i + batch]
            # read from the file, not through the map: no read-ahead window per frame (data/dataset.py)
            pixels = read_rows(data["pixels"], stack_index(part, starts, k)).flatten(1, 2) if k > 1 else read_rows(data["pixels"], part)
            z.append(encoder(to_device(pixels, device)).float().cpu())
    finally:
        encoder.train(was_training)
    return torch.cat(z) if z else torch.empty(0, int(getattr(encoder, "embed_dim", 0)))


#: the seeded partitions of the held-out episodes that :func:`diagnose`'s value probe is also scored on
PROBE_SPLITS = 4


def diagnose(frames: dict[str, torch.Tensor], fit_tasks, *, seed: int = 0) -> dict[str, Any]:
    """All four measures on ``embed_frames`` output; the probe is fit on ``fit_tasks`` (and
    scored on ``PROBE_SPLITS`` partitions of their episodes)."""
    z, v, t, e, s = (frames[k] for k in ("z", "value", "task", "episode", "step"))
    return {
        "value_probe": value_probe(z, v, t, e, fit_tasks, seed=seed, splits=PROBE_SPLITS),
        "cross_task_alignment": cross_task_alignment(z, v, t, seed=seed),
        "task_identifiability": task_identifiability(z, t, e, seed=seed),
        "temporal_smoothness": temporal_smoothness(z, e, s, seed=seed),
        "frames": len(z),
    }


def evaluate_encoders(
    encoders: dict[str, nn.Module], dataset, fit_tasks, out, *, frames_per_task: int = 2000, seed: int = 0,
    triplets: int = 2048, v_thresh: float = 0.1,
) -> dict[str, Any]:
    """:func:`diagnose` each encoder on ``dataset``, score its :func:`triplet_accuracy` on
    ``triplets`` value-matched triplets of the whole dataset (``v_thresh``; 0: none) and its
    probe R² against the :func:`state_ceiling` (fit on the fitting tasks' valued frames
    outside the probe's scored episodes), and map them side by side; writes
    ``OUT/diagnostics.json`` and ``OUT/tsne.png`` and returns what the JSON holds."""
    from pathlib import Path

    from .data.schema import package_versions, write_json_atomic

    data = dataset.data
    drawn = held_out_triplets(dataset, torch.arange(len(dataset)), triplets, v_thresh=v_thresh, seed=seed) if triplets else None
    results, maps, ceiling = {}, {}, None
    for name, encoder in encoders.items():
        maps[name] = frames = embed_frames(encoder, dataset, frames_per_task=frames_per_task, seed=seed)
        results[name] = diagnose(frames, fit_tasks, seed=seed)
        if ceiling is None:  # the same frames for every encoder: one ceiling
            _, scored = probe_split(frames["task"], frames["episode"], fit_tasks, seed=seed)
            scored_rows = frames["index"][scored]
            valued = (data["mc_value"] > 0) & torch.isin(data["task"], torch.as_tensor(list(fit_tasks)))
            valued &= ~torch.isin(data["episode"], torch.unique(frames["episode"][scored]))
            ceiling = state_ceiling(data, valued.nonzero().squeeze(1), scored_rows, seed=seed)
        results[name]["value_probe"]["r2_of_ceiling"] = ceiling_fraction(results[name]["value_probe"]["r2_fit_tasks"], ceiling)
        if drawn is not None:
            rows, where = torch.unique(drawn, return_inverse=True)
            results[name]["triplet_accuracy"] = triplet_accuracy(embed_rows(encoder, data, rows), where)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tsne_map(maps, dataset.task_names, out / "tsne.png", seed=seed)
    report = {
        "dataset": str(dataset.path), "fit_tasks": [dataset.task_names[i] for i in fit_tasks],
        "frames_per_task": frames_per_task, "seed": seed, "state_ceiling": ceiling,
        "triplets": {"count": 0 if drawn is None else len(drawn), "v_thresh": v_thresh},
        "encoders": results, "versions": package_versions(),
    }
    write_json_atomic(out / "diagnostics.json", report)
    return report


#: the most t-SNE maps side by side in one row of the figure
TSNE_COLUMNS = 4


def tsne_map(maps: dict[str, dict[str, torch.Tensor]], task_names: list[str], path, *, seed: int = 0, perplexity: float = 30.0) -> None:
    """t-SNE maps (scikit-learn) of several encoders' embeddings side by side, coloured by
    value and marked by task (the paper's Fig. 6)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from sklearn.manifold import TSNE

    markers, points = "o^sDvP*X", None
    # rows of at most TSNE_COLUMNS maps: per-seed pretrainings make many encoders
    cols = min(len(maps), TSNE_COLUMNS)
    rows = -(-len(maps) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 4.2 * rows), squeeze=False)
    for ax in axes.flat[len(maps):]:
        ax.set_visible(False)
    for ax, (name, frames) in zip(axes.flat[: len(maps)], maps.items(), strict=True):
        z = _normalise(frames["z"]).numpy()
        distinct = torch.unique(torch.from_numpy(z).float(), dim=0).shape[0]
        if distinct < 10:  # scikit-learn's Barnes-Hut t-SNE crashes on (nearly) all-equal points
            ax.text(0.5, 0.5, f"collapsed: {len(z)} frames embed\nto {distinct} distinct point(s)", ha="center", va="center",
                    transform=ax.transAxes)
            ax.set_title(name)
            ax.set_xticks([])
            ax.set_yticks([])
            continue
        xy = TSNE(n_components=2, perplexity=min(perplexity, (len(z) - 1) / 3), random_state=seed, init="pca").fit_transform(z)
        for k, t in enumerate(torch.unique(frames["task"]).tolist()):
            m = (frames["task"] == t).numpy()
            points = ax.scatter(xy[m, 0], xy[m, 1], c=frames["value"].numpy()[m], cmap="viridis", vmin=0, vmax=1,
                                s=6, marker=markers[k % len(markers)], label=task_names[t])
        ax.set_title(name)
        ax.set_xticks([])
        ax.set_yticks([])
        legend = ax.legend(fontsize=7, markerscale=2)
        for handle in legend.legend_handles:  # markers name tasks; colour is the value
            handle.set_color("gray")
    if points is not None:
        fig.colorbar(points, ax=axes.ravel().tolist(), label="Monte Carlo value", shrink=0.8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
