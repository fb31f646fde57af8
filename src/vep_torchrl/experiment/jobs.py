"""The experiment's jobs: one module-level function of plain data per step, so that it
runs in any process (:func:`~vep_torchrl.experiment.experiment_graph` makes them a graph)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..files import read_json
from .config import (
    ExperimentConfig,
    _architecture,
    _behaviour_config,
    _pretrain_config,
    _pretrain_name,
    _train_config,
)


def _with_behaviour(policy: Any, root: Path) -> Any:
    """``policy`` with ``run: behaviour`` pointing at each game's agent, ``RUN/behaviour/{task}``."""
    if not isinstance(policy, dict):
        return policy
    out = {**policy, "components": [_with_behaviour(c, root) for c in policy["components"]]} if "components" in policy else dict(policy)
    if out.get("run") == "behaviour":
        out["run"] = str(root / "behaviour" / "{task}")
    return out


def _status(done: bool, started: bool) -> str:
    return "done, skipped" if done else ("resuming" if started else "running")


# -- the jobs: module-level functions of plain data, so that they run in any process ------------


def _behaviour_job(config: dict[str, Any], game: str) -> None:
    from ..rl.train import run_training

    config = ExperimentConfig.from_dict(config)
    root = Path(config.run_dir)
    run = root / "behaviour" / game
    done, started = (run / "metrics.json").exists(), (run / "config.json").exists()
    print(f"[behaviour] agent for {game} -> {run}: {_status(done, started)}")
    if not done:
        run_training(_behaviour_config(config, root, game), resume=started)


def _collect_job(config: dict[str, Any]) -> None:
    config = ExperimentConfig.from_dict(config)
    root = Path(config.run_dir)
    data = root / "data"
    done, started = (data / "metadata.json").exists(), (data / "chunks").exists()
    print(f"[collect] {', '.join(config.train_games)} -> {data}: {_status(done, started)}")
    if not done:
        settings = config.collect_settings
        settings["policy"] = _with_behaviour(settings.get("policy"), root)
        frames = settings.pop("frames_per_task")
        config.suite.collect(str(data), config.train_games, frames, resume=started, **settings)


def _values_job(config: dict[str, Any], begun: bool) -> None:
    """Check the collected data, and add the values where a method or the diagnostics need
    them; values that ``begun`` steps read and someone has since recomputed otherwise are
    refused."""
    from ..data import OfflineDataset
    from ..pretrain import get_method

    config = ExperimentConfig.from_dict(config)
    data = Path(config.run_dir) / "data"
    dataset = OfflineDataset.load(data).check(values=False)  # the values are checked below, and by pretraining
    wanted = {"binarize": True, "normalize": False, **config.values}
    # values only where a method samples by them (the diagnostics probe them too)
    needed = bool(config.diagnostics) or any(get_method(m).needs_values for m in config.pretrain_methods)
    # the settings values/config.json records (allow_open_end is not one: it allows, it does not change values)
    changed = dataset.has_values and {k: dataset.value_config[k] for k, v in wanted.items()
                                      if k in dataset.value_config and dataset.value_config[k] != v}
    if needed and changed and begun:  # values a begun step used, changed by someone else
        raise ValueError(f"{data / 'values'} holds values computed with {changed}, not the experiment's {wanted}, and steps "
                         f"that read them have begun: restore them (`vep values {data}` with the experiment's settings), or "
                         "use a new run_dir (nothing was changed).")
    if needed and (not dataset.has_values or changed):
        print(f"[values] {wanted}")
        dataset.add_values(**config.values)


def _pretrain_job(config: dict[str, Any], method: str, seed: int | None = None) -> None:
    from ..data import OfflineDataset
    from ..data.dataset import check_fingerprint
    from ..pretrain import Pretrainer

    config = ExperimentConfig.from_dict(config)
    root = Path(config.run_dir)
    run = root / "pretrain" / _pretrain_name(method, seed)
    done, started = (run / "summary.json").exists(), (run / "config.json").exists()
    print(f"[pretrain] {method}{'' if seed is None else f', seed {seed}'} -> {run}: {_status(done, started)}")
    if done:  # reused only on the frames and values it was trained on
        check_fingerprint(read_json(run / "summary.json", what="pretraining summary").get("dataset_fingerprint"),
                          OfflineDataset.load(root / "data").fingerprint,
                          f"{run} is finished", "restore the values it trained on, or use a new run_dir")
    else:
        Pretrainer(_pretrain_config(config, root, method, seed), resume=started).run()


def _heldout_job(config: dict[str, Any]) -> None:
    """Collect held-out data of every game (another seed than the pretraining data's) and
    add its values; not needed once the diagnostics it feeds are done."""
    from ..data import OfflineDataset

    config = ExperimentConfig.from_dict(config)
    root = Path(config.run_dir)
    data = root / "eval_data"
    if not _undiagnosed(config, root):
        print(f"[heldout] -> {data}: not needed, the diagnostics are finished")
        return
    done, started = (data / "metadata.json").exists(), (data / "chunks").exists()
    games = list(dict.fromkeys(config.task_name(g) for g in (*config.train_games, *config.test_games)))
    print(f"[heldout] {', '.join(games)} -> {data}: {_status(done, started)}")
    if not done:
        collect = {k: v for k, v in config.collect_settings.items() if k in config.suite.held_out_keys}
        if "policy" in collect or "policy" in config.diagnostics:
            collect["policy"] = _with_behaviour(config.diagnostics_policy, root)
        seed = int(config.collect.get("seed", 0)) + 1  # held out: other episodes than the pretraining data's
        config.suite.collect(str(data), games, config.diagnostics.get("frames_per_game", 3000), seed=seed,
                             resume=started, **collect)
    dataset = OfflineDataset.load(data)
    if not dataset.has_values:
        dataset.add_values(**config.values)


def _diagnosed_names(config: ExperimentConfig) -> list[str]:
    """The encoders the diagnostics hold: each pretraining's and the random one's."""
    return [_pretrain_name(m, s) for m, s in config.pretrain_runs()] + (["random"] if "random" in config.methods else [])


def _undiagnosed(config: ExperimentConfig, root: Path) -> list[str]:
    """The encoders that ``RUN/diagnostics`` lacks: all of them before it is written, then
    those of the methods and seeds added to the run since."""
    file = root / "diagnostics" / "diagnostics.json"
    before = set(read_json(file, what="diagnostics")["encoders"]) if file.exists() else set()
    return [name for name in _diagnosed_names(config) if name not in before]


def _diagnostics_job(config: dict[str, Any]) -> None:
    """Diagnose each pretrained encoder (each seed's, with ``pretrain_per_seed``: named
    ``vep/seed_1``, ...) and the frozen random one on the held-out data; again, every
    encoder on the same frames, where methods or seeds were added since."""
    import torch

    from ..data import OfflineDataset
    from ..diagnostics import evaluate_encoders
    from ..models import build_encoder, load_encoder

    config = ExperimentConfig.from_dict(config)
    root = Path(config.run_dir)
    out, data = root / "diagnostics", root / "eval_data"
    missing, written = _undiagnosed(config, root), (out / "diagnostics.json").exists()
    status = f"again, for the encoder(s) added since: {', '.join(missing)}" if written and missing else _status(not missing, out.exists())
    print(f"[diagnostics] encoders on {data} -> {out}: {status}")
    if not missing:
        return
    architecture, frame_stack = _architecture(config)
    dataset = OfflineDataset.load(data)
    encoders = {name: load_encoder(root / "pretrain" / name / "encoder") for name in _diagnosed_names(config) if name != "random"}
    if "random" in config.methods:
        torch.manual_seed(0)  # the encoder of the seed-0 PPO runs
        c, h, w = dataset.frame_shape
        encoders["random"] = build_encoder(architecture, (c * frame_stack, h, w), source=str(data))
    fit = [dataset.task_names.index(config.task_name(g)) for g in config.train_games]
    evaluate_encoders(encoders, dataset, fit, out, frames_per_task=config.diagnostics.get("frames_per_task", 600))


def _train_job(config: dict[str, Any], method: str, game: str, seed: int) -> None:
    from ..rl.train import run_training

    config = ExperimentConfig.from_dict(config)
    root = Path(config.run_dir)
    run = config.train_dir(method, game, seed)
    done, started = (run / "metrics.json").exists(), (run / "config.json").exists()
    print(f"[train] {method} on {game}, seed {seed} -> {run}: {_status(done, started)}")
    if not done:
        architecture, _ = _architecture(config)
        run_training(_train_config(config, root, architecture, method, game, seed), resume=started)


def _report_job(config: dict[str, Any]) -> dict[str, Any]:
    from ..report import make_report

    return make_report(ExperimentConfig.from_dict(config).run_dir)
