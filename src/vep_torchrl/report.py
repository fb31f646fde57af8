"""``vep report RUN``: the comparison an experiment's PPO runs support, with its uncertainty.

From ``RUN/experiment.json`` and every ``RUN/train/<method>/<game>/seed_<s>/metrics.json``:

- the final return per (method, game): mean over seeds with a 95% confidence interval
  (Student t, ``n - 1`` degrees of freedom; one seed gives no interval), and the score
  normalised by the game's reference score (docs/reference.md, Reference scores);
- learning curves (mean return of the last 20 training episodes against env frames),
  interpolated onto one frame grid per game, mean and 95% band over seeds;
- sample efficiency: the env frames each seed needs before its curve first reaches
  ``fraction`` of the best method's final return on that game (mean over the seeds that
  reach it, and how many do);
- in-distribution (source) and out-of-distribution (target) games in separate tables;
- each pretraining's health (``RUN/pretrain/<method>/summary.json``; with
  ``pretrain_per_seed``, one row per ``<method>/seed_<s>``) and the encoder diagnostics.

Writes ``RUN/report/report.md``, ``report.json``, ``curves.png`` and ``finals.png``. The
final return is the last evaluation's mean when the run evaluated, else the curve's last
point.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from .data.schema import write_json_atomic
from .files import read_json
from .suite import get_suite

__all__ = ["BASELINES", "PROBE_FIGURES", "bootstrap_interval", "confidence_interval", "learning_figures", "make_report",
           "rank_correlation", "steps_to_reach", "t_quantile_975"]

#: the baselines each method's sample efficiency is read against: agent steps to reach their final return
BASELINES = ("e2e", "random")
#: the online probe's last figures (docs/pretraining.md) read against PPO's area under the curve
PROBE_FIGURES = {"probe_r2": "source R²", "probe_r2_unseen_own": "unseen own-probe R²", "probe_nn_ratio": "NN ratio",
                 "probe_triplet_acc": "triplet accuracy"}

# Student t 97.5% quantiles for 1..30 degrees of freedom (standard tables)
_T975 = (
    12.7062, 4.3027, 3.1824, 2.7764, 2.5706, 2.4469, 2.3646, 2.3060, 2.2622, 2.2281,
    2.2010, 2.1788, 2.1604, 2.1448, 2.1314, 2.1199, 2.1098, 2.1009, 2.0930, 2.0860,
    2.0796, 2.0739, 2.0687, 2.0639, 2.0595, 2.0555, 2.0518, 2.0484, 2.0452, 2.0423,
)


def t_quantile_975(df: int) -> float:
    """The 97.5% quantile of Student's t with ``df`` degrees of freedom (a two-sided 95%
    interval); beyond the table, the Cornish-Fisher expansion around the normal's 1.96."""
    if df < 1:
        raise ValueError(f"a t quantile needs df >= 1, got {df}.")
    if df <= len(_T975):
        return _T975[df - 1]
    z = 1.959963984540054
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


def confidence_interval(values) -> tuple[float, float, int]:
    """``(mean, half-width of the 95% interval, n)``; the half-width is NaN for one value."""
    x = np.asarray([v for v in values if not math.isnan(v)], dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan, 0
    if x.size == 1:
        return float(x[0]), math.nan, 1
    return float(x.mean()), float(t_quantile_975(x.size - 1) * x.std(ddof=1) / math.sqrt(x.size)), int(x.size)


def learning_figures(episode_returns, agent_steps: int, *, tail: float = 0.1, windows: int = 25) -> dict[str, Any]:
    """A PPO run's figures from its training episodes ``[(agent_steps_when_it_ended, return), ...]``
    (``metrics.json``'s ``episode_returns``) over a run of ``agent_steps``:

    - ``auc``: the mean return of all training episodes (the area under the learning curve
      in episodes, the paper's reading of "more reward over training");
    - ``final_return``: the mean return of the last ``tail`` share of the episodes (at least one);
    - ``curve``: ``[[agent_steps, mean return], ...]`` of the episodes that ended in each of
      ``windows`` equal windows of agent steps (windows with no episode left out).

    Raises ``ValueError`` for a run with no finished episode.

    Examples:
        >>> from vep_torchrl.report import learning_figures
        >>> figures = learning_figures([(100, 1.0), (300, 3.0), (900, 5.0), (1000, 7.0)], 1000, windows=2)
        >>> figures["auc"], figures["final_return"], figures["curve"]
        (4.0, 7.0, [[500.0, 2.0], [1000.0, 6.0]])
    """
    pts = np.asarray(episode_returns, dtype=np.float64).reshape(-1, 2)
    if not len(pts):
        raise ValueError(f"no training episode finished in {agent_steps} agent steps: nothing to measure; train longer.")
    if not 0.0 < tail <= 1.0:
        raise ValueError(f"tail is the share of episodes the final return averages, in (0, 1]; got {tail!r}.")
    returns = pts[:, 1]
    last = max(1, math.ceil(tail * len(returns)))
    edges = np.linspace(0, agent_steps, windows + 1)
    which = np.clip(np.searchsorted(edges, pts[:, 0], side="left") - 1, 0, windows - 1)
    curve = [[float(edges[w + 1]), float(returns[which == w].mean())] for w in range(windows) if (which == w).any()]
    return {"agent_steps": int(agent_steps), "episodes": len(returns), "auc": float(returns.mean()),
            "final_return": float(returns[-last:].mean()), "curve": curve}


def bootstrap_interval(values, *, resamples: int = 10_000, seed: int = 0) -> tuple[float, float, float]:
    """``(mean, low, high)``: the mean of ``values`` and the 2.5 and 97.5 percentiles of the
    means of ``resamples`` resamples with replacement (a percentile bootstrap over seeds,
    seeded); ``low`` and ``high`` are NaN for fewer than two values.

    Examples:
        >>> from vep_torchrl.report import bootstrap_interval
        >>> mean, low, high = bootstrap_interval([26.0, 27.0, 28.0])
        >>> mean, 26.0 <= low <= mean <= high <= 28.0
        (27.0, True)
    """
    x = np.asarray([v for v in values if not math.isnan(v)], dtype=np.float64)
    if x.size == 0:
        return math.nan, math.nan, math.nan
    if x.size == 1:
        return float(x[0]), math.nan, math.nan
    means = np.random.default_rng(seed).choice(x, size=(resamples, x.size), replace=True).mean(axis=1)
    return float(x.mean()), float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def steps_to_reach(curve, threshold: float) -> float:
    """The agent steps at which a ``[[agent_steps, return], ...]`` curve first reaches
    ``threshold`` (NaN if it never does).

    Examples:
        >>> from vep_torchrl.report import steps_to_reach
        >>> steps_to_reach([[100, 1.0], [200, 4.0], [300, 9.0]], 4.0)
        200.0
    """
    for steps, value in curve:
        if value >= threshold:
            return float(steps)
    return math.nan


def _mean_curve(figures: list[dict]) -> list[list[float]]:
    """The seeds' windowed curves (:func:`learning_figures`) averaged on the windows of the
    shortest run (a seed's windows without an episode are interpolated)."""
    grid = min((f["curve"] for f in figures), key=lambda c: c[-1][0])
    steps = np.asarray([p[0] for p in grid])
    stacked = [np.interp(steps, [p[0] for p in f["curve"]], [p[1] for p in f["curve"]]) for f in figures]
    return [[float(a), float(b)] for a, b in zip(steps, np.mean(stacked, axis=0), strict=True)]


def _transfer_figures(cells: dict, runs: dict, methods: list[str], games: list[str]) -> list[dict]:
    """Per (method, game) with training episodes recorded: area under the curve and final
    return (mean and 95% bootstrap interval over seeds) and, against each of
    :data:`BASELINES` run on the game, the sample efficiency: the agent steps the baseline's
    mean curve takes to reach its own final return over those the method's takes (> 1: the
    method gets there sooner; the paper's "3x"). Returns one record per run."""
    records, figures = [], {}
    for (method, game), group in runs.items():
        if not all(m.get("episode_returns") for m in group):
            continue  # runs from before metrics held every episode, or with none finished
        figures[(method, game)] = [learning_figures(m["episode_returns"], m["frames"]) for m in group]
        for m, f in zip(group, figures[(method, game)], strict=True):
            evaluation = (m.get("evaluations") or [{}])[-1].get("mean_return")
            records.append({"game": game, "method": method, "seed": m.get("seed"), **f, "evaluation": evaluation})
    for (method, game), group in figures.items():
        cell = cells[f"{method}/{game}"]
        for key in ("auc", "final_return"):
            mean, low, high = bootstrap_interval([f[key] for f in group])
            cell[key] = {"mean": mean, "low": low, "high": high, "seeds": [f[key] for f in group]}
        cell["curve"] = _mean_curve(group)
    for game in games:
        for baseline in BASELINES:
            if (baseline, game) not in figures:
                continue
            target = cells[f"{baseline}/{game}"]["final_return"]["mean"]
            own = steps_to_reach(cells[f"{baseline}/{game}"]["curve"], target)
            for method in methods:
                cell = cells.get(f"{method}/{game}")
                if cell is None or "curve" not in cell:
                    continue
                steps = steps_to_reach(cell["curve"], target)
                cell.setdefault("sample_efficiency", {})[baseline] = {
                    "target": target, "steps": None if math.isnan(steps) else steps, "baseline_steps": own,
                    "ratio": None if math.isnan(steps) or math.isnan(own) else own / steps}
    return records


def rank_correlation(x, y) -> float:
    """Spearman's rank correlation of two sequences (ties share their mean rank); NaN for
    fewer than 3 pairs or a constant sequence.

    Examples:
        >>> from vep_torchrl.report import rank_correlation
        >>> rank_correlation([0.1, 0.3, 0.2], [10.0, 30.0, 20.0]), rank_correlation([1, 2, 3], [3, 2, 1])
        (1.0, -1.0)
    """
    a, b = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if a.size != b.size:
        raise ValueError(f"rank_correlation needs two sequences of one length, got {a.size} and {b.size}.")
    if a.size < 3:
        return math.nan

    def ranks(v: np.ndarray) -> np.ndarray:
        order = np.argsort(v, kind="stable")
        r = np.empty(v.size)
        r[order] = np.arange(v.size, dtype=np.float64)
        for value in np.unique(v):  # ties: their mean rank
            r[v == value] = r[v == value].mean()
        return r

    ra, rb = ranks(a), ranks(b)
    if ra.std() == 0 or rb.std() == 0:
        return math.nan
    return float(np.corrcoef(ra, rb)[0, 1])


def _probe_correlations(pretraining: dict, records: list[dict]) -> dict[str, dict]:
    """Per game, Spearman's correlation between each pretraining's last probe figures
    (:data:`PROBE_FIGURES`) and the area under the curve of the PPO run on its encoder (a
    per-seed pretraining ``vep/seed_1`` with PPO seed 1; a shared one ``vep`` with every seed)."""
    out: dict[str, dict] = {}
    for game in sorted({r["game"] for r in records}):
        pairs = []
        for r in records:
            if r["game"] != game:
                continue
            probe = (pretraining.get(f"{r['method']}/seed_{r['seed']}") or pretraining.get(r["method"]) or {}).get("probe_last")
            if probe:
                pairs.append((probe, r["auc"]))
        for key, label in PROBE_FIGURES.items():
            found = [(p[key], auc) for p, auc in pairs if isinstance(p.get(key), (int, float))]
            if len(found) >= 3:
                rho = rank_correlation(*zip(*found, strict=True))
                out.setdefault(game, {})[key] = {"figure": label, "rho": rho, "runs": len(found)}
    return out


def _final(metrics: dict) -> float:
    evals = metrics.get("evaluations") or []
    if evals:
        return float(evals[-1]["mean_return"])
    curve = [c["mean_return"] for c in metrics["curve"] if not math.isnan(c["mean_return"])]
    return float(curve[-1]) if curve else math.nan


def _curve(metrics: dict) -> tuple[np.ndarray, np.ndarray]:
    pts = [(c["frames"], c["mean_return"]) for c in metrics["curve"] if not math.isnan(c["mean_return"])]
    return np.asarray([p[0] for p in pts], dtype=np.float64), np.asarray([p[1] for p in pts], dtype=np.float64)


def _frames_to_reach(frames: np.ndarray, returns: np.ndarray, threshold: float) -> float:
    hit = np.flatnonzero(returns >= threshold)
    return float(frames[hit[0]]) if hit.size else math.nan


def _fmt(mean: float | None, half: float | None) -> str:
    if mean is None or math.isnan(mean):
        return "n/a"
    return f"{mean:.1f}" if half is None or math.isnan(half) else f"{mean:.1f} ± {half:.1f}"


def _number(value: Any, missing: float = math.nan) -> float:
    """``value`` as a float; ``missing`` for a null (a NaN in a file written as JSON's null) or a non-number."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
        return missing
    return float(value)


def _f(value: Any, spec: str) -> str:
    """``value`` formatted with ``spec``; ``n/a`` for a null or NaN (diagnostics and
    summaries write NaN as null)."""
    number = _number(value)
    return "n/a" if math.isnan(number) else format(number, spec)


def _threads(config: dict[str, Any]) -> dict[str, Any]:
    """The torch threads each stage's jobs ran with, under either executor: their
    ``ray.resources.<stage>.cpus`` (1 by default; ``jobs.Resources.threads``)."""
    resources = (config.get("ray") or {}).get("resources") or {}
    stages = {stage: max(1, int(spec.get("cpus", 1))) for stage, spec in resources.items() if isinstance(spec, dict)}
    return {"default": 1, **stages, "note": "a job's torch and OpenMP threads are its ray.resources cpus, under either executor"}


def _checked_metrics(path: Path, metrics: Any) -> dict[str, Any]:
    """``metrics`` (a PPO run's ``metrics.json``) with the numbers the report reads checked:
    ``ValueError`` naming the file and the field where one is not a finite number (``true``
    or ``Infinity`` were read as numbers); a null mean return (no episode finished) is NaN."""
    if not isinstance(metrics, dict):
        raise ValueError(f"{path}: must hold a mapping (a PPO run's metrics), got {type(metrics).__name__}.")

    def number(field: str, value: Any, null: bool = False) -> float:
        if null and (value is None or (isinstance(value, float) and math.isnan(value))):  # NaN: files before null
            return math.nan
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{path}: {field} must be a finite number{' or null' if null else ''}, got {value!r}: the "
                             "file is not a PPO run's metrics (rerun that run, or move it away).")
        return value

    def entries(key: str) -> list[dict[str, Any]]:
        items = metrics.get(key) or []
        if not isinstance(items, list) or not all(isinstance(c, dict) for c in items):
            raise ValueError(f"{path}: {key} must be a list of mappings, got {items!r:.80}.")
        return [{**c, "frames": number(f"{key}[{i}].frames", c.get("frames")),
                 "mean_return": number(f"{key}[{i}].mean_return", c.get("mean_return"), null=True)}
                for i, c in enumerate(items)]

    out = {**metrics, "curve": entries("curve"), "evaluations": entries("evaluations")}
    if out.get("episode_returns"):
        number("frames", metrics.get("frames"))
        stack = [("episode_returns", metrics["episode_returns"])]
        while stack:
            field, value = stack.pop()
            if isinstance(value, list):
                stack.extend((f"{field}[{i}]", v) for i, v in enumerate(value))
            else:
                number(field, value)
    return out


def make_report(run_dir: str | Path, *, fraction: float = 0.8, grid_points: int = 50) -> dict[str, Any]:
    """Aggregate an experiment's PPO runs; writes and returns the report."""
    root = Path(run_dir)
    if not (root / "experiment.json").exists():
        raise FileNotFoundError(f"{root} is not an experiment run: it has no experiment.json (run vep experiment first).")
    config = read_json(root / "experiment.json", what="experiment record")["config"]
    suite = get_suite(config.get("benchmark", "atari"))
    canonical = suite.task_name
    train_games = {canonical(g) for g in config["train_games"]}
    runs: dict[tuple[str, str], list[dict]] = {}
    for path in sorted((root / "train").glob("*/*/seed_*/metrics.json")):
        method, game = path.parts[-4], path.parts[-3]
        seed = path.parts[-2].removeprefix("seed_")
        metrics = _checked_metrics(path, read_json(path, what="PPO metrics"))
        runs.setdefault((method, game), []).append({**metrics, "seed": int(seed) if seed.isdigit() else seed})
    if not runs:
        raise FileNotFoundError(f"{root / 'train'} holds no finished PPO run (metrics.json).")
    methods = [m for m in config["methods"] if any(k[0] == m for k in runs)]
    games = sorted({k[1] for k in runs}, key=lambda g: (g not in train_games, g))

    cells: dict[str, dict[str, Any]] = {}
    for (method, game), group in runs.items():
        finals = [_final(m) for m in group]
        mean, half, n = confidence_interval(finals)
        reference = suite.reference_score(game)
        cells[f"{method}/{game}"] = {
            "method": method, "game": game, "split": "in-distribution" if game in train_games else "out-of-distribution",
            "seeds": n, "finals": finals, "mean": mean, "ci95": None if math.isnan(half) else half,
            "normalized": mean / reference if reference else None,
            "normalized_ci95": half / reference if reference and not math.isnan(half) else None,
        }
        if math.isnan(half):  # JSON has no NaN: the interval is null, and why
            cells[f"{method}/{game}"]["ci95_note"] = (f"{n} finished seed(s): a 95% interval needs two or more" if n < 2
                                                      else "no interval")
    for game in games:
        best = max((cells[f"{m}/{game}"]["mean"] for m in methods if f"{m}/{game}" in cells), default=math.nan)
        for method in methods:
            cell = cells.get(f"{method}/{game}")
            if cell is None:
                continue
            reach = [_frames_to_reach(*_curve(m), fraction * best) for m in runs[(method, game)]] if best > 0 else []
            reached = [r for r in reach if not math.isnan(r)]
            cell["frames_to_reach"] = {"fraction": fraction, "threshold": fraction * best if best > 0 else None,
                                       "mean": float(np.mean(reached)) if reached else None, "reached": len(reached), "of": len(reach)}

    records = _transfer_figures(cells, runs, methods, games)

    out = root / "report"
    out.mkdir(parents=True, exist_ok=True)
    curves = _plot_curves(runs, methods, games, out / "curves.png", grid_points, suite.reference_score)
    _plot_finals(cells, methods, games, out / "finals.png")
    report = {"run_dir": str(root), "scale": config.get("scale", "smoke"), "methods": methods, "games": games, "cells": cells,
              "curves": curves, "runs": records, "threads": _threads(config)}
    if (root / "diagnostics" / "diagnostics.json").exists():
        report["diagnostics"] = read_json(root / "diagnostics" / "diagnostics.json", what="diagnostics")
    pretraining = {}
    for name, summary_file in _pretrain_summaries(root / "pretrain"):
        summary = read_json(summary_file, what="pretraining summary")
        probe = summary.get("probe") or {}
        pretraining[name] = {"collapse": summary.get("collapse"), "probe_last": probe.get("last"),
                             "probe_first": (probe.get("curve") or [None])[0]}
    if pretraining:
        report["pretraining"] = pretraining
        report["probe_correlation"] = _probe_correlations(pretraining, records)
    markdown = _markdown(report, config, train_games)
    (out / "report.md").write_text(markdown)
    write_json_atomic(out / "report.json", report)
    report["markdown"] = markdown
    return report


def _pretrain_summaries(folder: Path) -> list[tuple[str, Path]]:
    """``(name, summary.json)`` of every finished pretraining: ``vep`` for
    ``pretrain/vep``, ``vep/seed_1`` for a per-seed one (``pretrain_per_seed``), the names
    the diagnostics give the same encoders; by method, then seed in numeric order (seed_2
    before seed_10)."""
    found = [*folder.glob("*/summary.json"), *folder.glob("*/seed_*/summary.json")]
    names = {path: path.parent.relative_to(folder).parts for path in found}  # ("vep",) or ("vep", "seed_1")

    def order(path: Path) -> tuple[str, int]:
        seed = names[path][-1].removeprefix("seed_")
        return names[path][0], int(seed) if len(names[path]) > 1 and seed.isdigit() else -1

    return [("/".join(names[path]), path) for path in sorted(found, key=order)]


def _markdown(report: dict, config: dict, train_games: set[str]) -> str:
    cells, methods = report["cells"], report["methods"]
    lines = [f"# VEP transfer experiment: {report['run_dir']}", ""]
    if report["scale"] == "smoke":
        paper = {"atari": "25M", "nav": "20M"}.get(config.get("benchmark", "atari"), "millions of")
        lines += [f"**Smoke scale**: budgets far below the paper's ({paper} frames per PPO run); these numbers test the "
                  "pipeline and say nothing about the methods.", ""]
    tasks = {"nav": "cities", "ant": "mazes"}.get(config.get("benchmark", "atari"), "games")
    lines += [f"Source {tasks} (pretraining data): {', '.join(config['train_games'])}. Seeds: {config['seeds']}. "
              f"Final return: last evaluation, mean ± 95% CI over seeds (Student t).", ""]
    for split, games in (("In-distribution", [g for g in report["games"] if g in train_games]),
                         ("Out-of-distribution", [g for g in report["games"] if g not in train_games])):
        if not games:
            continue
        lines += [f"## {split} {tasks}", "", "| method | " + " | ".join(games) + " |", "|---" * (len(games) + 1) + "|"]
        for method in methods:
            row = []
            for game in games:
                cell = cells.get(f"{method}/{game}")
                if cell is None:
                    row.append("")
                    continue
                text = _fmt(cell["mean"], cell["ci95"])
                if cell["normalized"] is not None:
                    text += f" ({cell['normalized']:.2f})"
                reach = cell["frames_to_reach"]
                if reach["of"]:
                    text += f"; {reach['mean']:.0f} frames" if reach["mean"] is not None else "; not reached"
                row.append(text)
            lines.append(f"| {method} | " + " | ".join(row) + " |")
        lines += ["", f"(return ± CI (normalised score); env frames to reach {cells[next(iter(cells))]['frames_to_reach']['fraction']:.0%} "
                      "of the best method's final return)", ""]
    lines += _transfer_markdown(report, train_games)
    correlations = report.get("probe_correlation")
    if correlations:
        lines += ["## Do the probes predict PPO's reward?", "",
                  "Spearman's rank correlation, over the PPO runs on pretrained encoders, between each pretraining's last "
                  "online-probe figure and the area under the curve of the run on that encoder.", "",
                  "| game | " + " | ".join(PROBE_FIGURES.values()) + " | runs |", "|---" * (len(PROBE_FIGURES) + 2) + "|"]
        for game, row in correlations.items():
            cells_ = [f"{row[k]['rho']:.2f}" if k in row and not math.isnan(row[k]["rho"]) else "" for k in PROBE_FIGURES]
            lines.append(f"| {game} | " + " | ".join(cells_) + f" | {max(r['runs'] for r in row.values())} |")
        lines.append("")
    pre = report.get("pretraining")
    if pre:
        lines += ["## Pretraining health", "",
                  "Collapse monitor and online value probe (held-out episodes of the source games; docs/pretraining.md).", "",
                  "| method | collapsed | probe R² (step 0 -> last) | of state ceiling (last) | held-out triplet accuracy (step 0 -> last) "
                  "| probe NN ratio (step 0 -> last) |", "|---|---|---|---|---|---|"]
        for name, r in pre.items():
            c = r.get("collapse") or {}
            collapsed = f"yes, at step {c['step']}" if c.get("collapsed") else ("no" if c else "not monitored")
            first, last = r.get("probe_first") or {}, r.get("probe_last") or {}

            def span(key, first=first, last=last):
                return f"{_f(first[key], '.3f')} -> {_f(last[key], '.3f')}" if key in first and key in last else "off"

            if "probe_state_ceiling" not in last:
                ceiling = "no state"
            elif _number(last["probe_state_ceiling"]) > 0:
                ceiling = f"{_f(last.get('probe_r2_of_ceiling'), '.2f')} of {_f(last['probe_state_ceiling'], '.3f')}"
            else:  # trees read nothing on the held-out episodes: no fraction to give
                ceiling = (f"none: the ceiling is {_f(last['probe_state_ceiling'], '.3f')} (too few episodes to read value even "
                           "from the state)")
            lines.append(f"| {name} | {collapsed} | {span('probe_r2')} | {ceiling} | {span('probe_triplet_acc')} | {span('probe_nn_ratio')} |")
        lines.append("")
    diag = report.get("diagnostics")
    if diag:
        lines += ["## Encoder diagnostics (held-out data)", "",
                  f"Value probe fit on {', '.join(diag['fit_tasks'])}; see docs/evaluation.md. t-SNE: `../diagnostics/tsne.png`.", ""]
        ceiling = diag.get("state_ceiling") or {"available": False, "reason": "not measured (diagnostics from an older version)"}
        lines += [f"State ceiling (trees on the simulator state, the probe's held-out frames): R² {_f(ceiling['r2'], '.3f')}." if ceiling["available"]
                  else f"State ceiling: none ({ceiling['reason']})", "",
                  "| encoder | probe R² fit (range over episode splits) / unseen | of ceiling | triplet accuracy (cosine) | NN value error ratio "
                  "| task accuracy (chance) | smoothness |", "|---|---|---|---|---|---|---|"]
        for name, r in diag["encoders"].items():
            p, a, t, s = r["value_probe"], r["cross_task_alignment"], r["task_identifiability"], r["temporal_smoothness"]
            acc = r.get("triplet_accuracy") or {"euclidean": None, "cosine": None}
            # absent from diagnostics of older versions; a null (NaN) split is left out
            splits = [x for x in p.get("r2_fit_tasks_splits") or [] if not math.isnan(_number(x))]
            spread = f" ({min(splits):.3f}..{max(splits):.3f})" if splits else ""
            lines.append(f"| {name} | {_f(p['r2_fit_tasks'], '.3f')}{spread} / {_f(p['r2_unseen_tasks'], '.3f')} | "
                         f"{_f(p.get('r2_of_ceiling'), '.2f')} | {_f(acc['euclidean'], '.3f')} ({_f(acc['cosine'], '.3f')}) | "
                         f"{_f(a['mean_ratio'], '.3f')} | {_f(t['accuracy'], '.3f')} ({_f(t['chance'], '.2f')}) | "
                         f"{_f(s['ratio'], '.3f')} |")
        lines += ["", *_probe_ranking(diag["encoders"])]
    lines += ["Plots: `curves.png` (learning curves, 95% bands), `finals.png` (final returns). Data: `report.json`."]
    return "\n".join(lines) + "\n"


def _interval(figure: dict) -> str:
    if math.isnan(figure["low"]):
        return f"{figure['mean']:.0f}"
    return f"{figure['mean']:.0f} [{figure['low']:.0f}, {figure['high']:.0f}]"


def _transfer_markdown(report: dict, train_games: set[str]) -> list[str]:
    """The reward over training per (method, game): area under the curve, final return and
    sample efficiency against the baselines (where the runs recorded their episodes)."""
    cells = report["cells"]
    games = [g for g in report["games"] if any("auc" in c for c in cells.values() if c["game"] == g)]
    if not games:
        return []
    lines = ["## Reward over training", "",
             "Area under the curve (the mean return of every training episode) and final return (the mean of the last 10% "
             "of training episodes), mean over seeds [95% bootstrap interval]; sample efficiency: the agent steps the "
             "baseline's mean curve takes to reach its own final return, over the steps the method's takes (> 1: sooner; "
             "'-': never within the run).", "",
             "| game | method | seeds | area under the curve | final return | x e2e | x random |", "|---|---|---|---|---|---|---|"]
    for game in sorted(games, key=lambda g: (g not in train_games, g)):
        for method in report["methods"]:
            cell = cells.get(f"{method}/{game}")
            if cell is None or "auc" not in cell:
                continue
            ratios = []
            for baseline in BASELINES:
                r = (cell.get("sample_efficiency") or {}).get(baseline)
                ratios.append("" if r is None else ("-" if r["ratio"] is None else f"{r['ratio']:.2f}"))
            lines.append(f"| {game} | {method} | {len(cell['auc']['seeds'])} | {_interval(cell['auc'])} | "
                         f"{_interval(cell['final_return'])} | {ratios[0]} | {ratios[1]} |")
    return [*lines, ""]


def _probe_ranking(encoders: dict) -> list[str]:
    """Whether the held-out probe ranks the encoders: the best one's R² range over the
    episode splits against the others' (a few long held-out episodes make the figure
    mostly the draw of the scored ones)."""
    splits = {n: [x for x in r["value_probe"].get("r2_fit_tasks_splits") or [] if not math.isnan(_number(x))]
              for n, r in encoders.items()}
    splits = {n: v for n, v in splits.items() if v}
    if len(splits) < 2:
        return []
    best = max(splits, key=lambda n: _number(encoders[n]["value_probe"]["r2_fit_tasks"], -math.inf))
    overlapping = [n for n in splits if n != best and max(splits[n]) >= min(splits[best])]
    count = len(splits[best])
    if overlapping:
        return [f"Over {count} partitions of the held-out episodes, the probe R² of {best} overlaps that of "
                f"{', '.join(overlapping)}: at this size the held-out probe does not rank them.", ""]
    return [f"Over {count} partitions of the held-out episodes, the probe R² of {best} stays above every other encoder's.", ""]


def _plot_curves(runs, methods, games, path: Path, grid_points: int, reference=None) -> dict:
    """Learning curves per game (mean and 95% band over seeds); with ``reference`` (a
    game's reference score, or None), a second row normalised by it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    summary: dict[str, dict] = {}
    scores = {game: reference(game) if reference else None for game in games}
    rows = 2 if any(scores.values()) else 1
    fig, axes = plt.subplots(rows, len(games), figsize=(4.5 * len(games), 3.4 * rows), squeeze=False)
    for column, game in enumerate(games):
        ax = axes[0][column]
        for method in methods:
            group = [_curve(m) for m in runs.get((method, game), [])]
            group = [(f, r) for f, r in group if f.size]
            if not group:
                continue
            grid = np.linspace(max(f[0] for f, _ in group), min(f[-1] for f, _ in group), grid_points)
            stacked = np.stack([np.interp(grid, f, r) for f, r in group])
            stats = [confidence_interval(col) for col in stacked.T]
            mean = np.array([s[0] for s in stats])
            half = np.nan_to_num(np.array([s[1] for s in stats]))
            ax.plot(grid, mean, label=method)
            ax.fill_between(grid, mean - half, mean + half, alpha=0.2)
            summary[f"{method}/{game}"] = {"frames": grid.tolist(), "mean": mean.tolist(), "ci95": half.tolist()}
            if rows == 2 and scores[game]:
                axes[1][column].plot(grid, mean / scores[game], label=method)
                axes[1][column].fill_between(grid, (mean - half) / scores[game], (mean + half) / scores[game], alpha=0.2)
        ax.set_title(game)
        ax.set_xlabel("env frames")
        ax.set_ylabel("return (last 20 episodes)")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
        if rows == 2:
            axes[1][column].set(xlabel="env frames", ylabel=f"normalised return (/ {scores[game]:g})" if scores[game] else "")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return summary


def _plot_finals(cells, methods, games, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(1.2 + 1.4 * len(games) * max(len(methods), 1) / 3, 3.4))
    width = 0.8 / max(len(methods), 1)
    for i, method in enumerate(methods):
        xs, means, halves = [], [], []
        for j, game in enumerate(games):
            cell = cells.get(f"{method}/{game}")
            if cell is not None:
                xs.append(j + i * width)
                means.append(cell["mean"])
                halves.append(0.0 if cell["ci95"] is None or math.isnan(cell["ci95"]) else cell["ci95"])
        ax.bar(xs, means, width, yerr=halves, capsize=3, label=method)
    ax.set_xticks([j + width * (len(methods) - 1) / 2 for j in range(len(games))], games)
    ax.set_ylabel("final return")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
