"""Fault injection: SIGKILL at seeded random points of ``vep collect``, ``vep pretrain`` and
``vep train``, then the same command with ``--resume``, compared with an uninterrupted run.

What is injected. For each stage the command runs once uninterrupted (the reference, in
this process). Then, in each of ``TRIALS`` seeded trials, the same command runs in a
subprocess (``vep_torchrl.cli.main(argv)``, as ``python -m vep_torchrl.cli`` runs it, in a
process started ahead of time so that its ~3 s of imports overlap the previous trial) and
is sent SIGKILL at a point chosen with ``random.Random("<stage>/<trial>")``. Kill points
are defined by progress markers on disk, polled every 2 ms, not by wall time, so they land
at the same place on a slow or a fast machine:

- ``delay``:  a random time (up to one unit's duration in the reference run) after the
  k-th unit of progress (a dataset chunk, a complete checkpoint) is committed: right after
  the commit, or somewhere inside a later step, episode or batch;
- ``write``:  while a unit is being written, at or after the k-th one (a ``.tmp_chunk_*``
  folder, a checkpoint folder without its ``COMPLETE`` marker, a hidden temporary file,
  an old checkpoint being deleted);
- ``finish``: after the last unit, while the final outputs are written (the consolidated
  dataset's ``metadata.json`` exists but not ``collect_summary.json``; the last checkpoint
  is complete but not ``summary.json``; ``metrics.json`` exists but not ``curve.png``).

The killed run is then resumed to completion with ``--resume`` (in this process).

What is asserted (against the reference):

- collection: the dataset's tensors (``OfflineDataset.load(path).data``, Monte Carlo values
  included) are bitwise equal key by key, its metadata and ``collect_summary.json`` too
  (``collect.py``: "with one worker the same seed gives the same dataset, byte for byte,
  interrupted or not");
- pretraining: the exported ``encoder/encoder.safetensors`` is bitwise equal, and so are
  the final checkpoint's model, optimiser, sampler and generator states (``Pretrainer``:
  "the run then ends with the same weights as an uninterrupted one, on CPU with the same
  seed and ``prefetch=0``"); ``summary.json`` reports the same steps and final metrics;
- PPO (a faithful continuation, not a bitwise replay: ``docs/training.md``): the same
  total frames, the same checkpoints, the same curve frames and update count; everything
  up to the checkpoint the run resumed from (the checkpoint's learner, optimiser, counters,
  curve, episode returns and evaluations) bitwise equal to the reference's at that frame
  count; after it, only finiteness (losses, the final evaluation's mean return, within the
  toy task's [0, 1]): no tolerance on the resumed returns themselves, the envs restart
  their episodes; the evaluations fall at the same frames and ``curve.png`` is written.

The properties checked last (the summary's final metrics, the evaluation frames,
``curve.png``) are collected and reported together, naming each; any of them failing fails
the test. ``pytest -s`` prints
a table: trial, stage, the planned kill, what the poll saw when it fired, what the kill left
on disk, and the outcome.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import random
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from vep_torchrl import make_toy_dataset
from vep_torchrl.cli import main
from vep_torchrl.data import OfflineDataset

TRIALS = 3
MODES = ("delay", "write", "finish")  # trial i kills in mode MODES[i % 3]
POLL_S = 0.002
DEADLINE_S = 120.0
ROWS: list[tuple[str, ...]] = []

# -- the three commands -------------------------------------------------------------------
# collection: each segment of --chunk-frames is the first episode of a fresh seeded stream
# that reaches it (every random-play episode of these games is longer than 200 frames), so
# 2 games x 2 segments = 4 chunks
COLLECT = ["--games", "Carnival", "Galaxian", "--frames", "400", "--envs", "2", "--chunk-frames", "200", "--seed", "0"]
CHUNK_FRAMES = 200
PRETRAIN_STEPS, PRETRAIN_EVERY = 60, 5
PRETRAIN = [f"steps={PRETRAIN_STEPS}", f"checkpoint_every={PRETRAIN_EVERY}", "method=vep", "batch_size=16", "seed=5",
            "threads=1", "prefetch=0", "log_every=5"]
PPO_TOTAL, PPO_BATCH, PPO_EVAL_EPISODES = 1024, 128, 4
PPO = ["env=toy:2", "encoder=random", "encoder_arch.embed_dim=16", f"ppo.frames_per_batch={PPO_BATCH}",
       f"ppo.total_frames={PPO_TOTAL}", f"checkpoint_every={PPO_BATCH}", "keep_checkpoints=16", "eval_every=512",
       f"eval_episodes={PPO_EVAL_EPISODES}", "threads=1"]


def _temporary(folder: Path) -> list[str]:
    """Temporary files or folders in ``folder``: ``.tmp_*``, ``.state.pt.tmp``, mkdtemp's ``.name.*``."""
    try:
        return sorted(p.name for p in folder.iterdir() if p.name.startswith(".") and p.name != ".lock")
    except FileNotFoundError:
        return []


def _complete_steps(run: Path) -> list[int]:
    return sorted(int(p.parent.name.removeprefix("step_")) for p in (run / "checkpoints").glob("step_*/COMPLETE"))


def _incomplete_steps(run: Path) -> list[str]:
    return sorted(p.name for p in (run / "checkpoints").glob("step_*") if not (p / "COMPLETE").exists())


def _collect_progress(out: Path) -> int:
    if (out / "metadata.json").exists():
        return -1  # consolidated: every chunk is done (the caller reads -1 as "all")
    return sum(1 for _ in (out / "chunks").glob("chunk_*"))


def _collect_writing(out: Path) -> str:
    tmp = _temporary(out / "chunks") + [p for p in _temporary(out) if p.startswith(".tmp_")]
    return f"writing {', '.join(tmp)}" if tmp else ""


def _collect_finishing(out: Path) -> bool:
    return (out / "metadata.json").exists() and not (out / "collect_summary.json").exists()


def _collect_state(out: Path) -> str:
    if (out / "collect_summary.json").exists():
        return "finished"
    if (out / "metadata.json").exists():
        values = "values written" if (out / "values").exists() else "no values yet"
        return f"consolidated, {values}{', chunks/ not yet removed' if (out / 'chunks').exists() else ''}"
    return f"{_collect_progress(out)} chunks" + (f", {_collect_writing(out)}" if _collect_writing(out) else "")


def _checkpoint_progress(unit: int) -> Callable[[Path], int]:
    def progress(run: Path) -> int:
        steps = _complete_steps(run)
        return steps[-1] // unit if steps else 0

    return progress


def _checkpoint_writing(run: Path) -> str:
    """A checkpoint being written (or an old one being deleted: its COMPLETE goes first)."""
    complete = _complete_steps(run)
    newest = f"step_{complete[-1]:08d}" if complete else ""
    seen = [f"{'deleting' if name < newest else 'writing'} {name}" for name in _incomplete_steps(run)]
    seen += [f"writing checkpoints/{name}" for name in _temporary(run / "checkpoints")]
    seen += [f"writing {p.name}/{name}" for p in (run / "checkpoints").glob("step_*") for name in _temporary(p)]
    seen += [f"writing {name}" for name in _temporary(run) if name.startswith(".encoder")]
    return ", ".join(seen)


def _pretrain_finishing(run: Path) -> bool:
    return PRETRAIN_STEPS in _complete_steps(run) and not (run / "summary.json").exists()


def _run_state(run: Path, unit: int, final: str) -> str:
    if (run / final).exists():
        return f"finished ({final} written)"
    steps = _complete_steps(run)
    state = f"newest checkpoint {steps[-1] // unit if steps else 0} ({steps[-1] if steps else 'none'})"
    incomplete = _incomplete_steps(run)
    if incomplete:
        files = sorted(p.name for p in (run / "checkpoints" / incomplete[-1]).iterdir())
        state += f", {incomplete[-1]} without COMPLETE holding {files}"
    if _temporary(run / "checkpoints"):
        state += f", checkpoints/{_temporary(run / 'checkpoints')}"
    return state


def _ppo_finishing(run: Path) -> bool:
    return (run / "metrics.json").exists() and not (run / "curve.png").exists()


def _ppo_state(run: Path) -> str:
    if (run / "metrics.json").exists():
        return "metrics.json written" + ("" if (run / "curve.png").exists() else ", curve.png not yet")
    return _run_state(run, PPO_BATCH, "metrics.json")


# -- the comparisons ----------------------------------------------------------------------
def _nested_equal(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_nested_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(map(_nested_equal, a, b))
    return a == b or (a != a and b != b)  # NaN figures are equal too


def _first_difference(a: torch.Tensor, b: torch.Tensor) -> str:
    if a.shape != b.shape or a.dtype != b.dtype:
        return f"{tuple(a.shape)} {a.dtype} vs {tuple(b.shape)} {b.dtype}"
    rows = (a != b).reshape(len(a), -1).any(-1).nonzero()
    return f"first differing row {int(rows[0])}" if len(rows) else "equal"


def _check_collect(ref: Path, out: Path, rc: int, err: str, kill: Kill) -> list[str]:
    assert rc == 0, err[-3000:]
    ds, reference = OfflineDataset.load(out), OfflineDataset.load(ref)
    assert ds.validate() == []
    a, b = ds.data, reference.data
    per_task = [torch.bincount(d["task"], minlength=2).tolist() for d in (a, b)]
    assert len(a) == len(b), f"{len(a)} frames (per game {per_task[0]}) after the resume, {len(b)} ({per_task[1]}) uninterrupted"
    keys = sorted(b.keys(True, True), key=str)
    assert sorted(a.keys(True, True), key=str) == keys
    for key in keys:
        assert _nested_equal(a[key], b[key]), f"{key}: {_first_difference(a[key], b[key])}"
    mine, theirs = ds.metadata.to_dict(), reference.metadata.to_dict()
    assert {k: v for k, v in mine.items() if k != "created"} == {k: v for k, v in theirs.items() if k != "created"}
    assert ds.value_config == reference.value_config
    summary, expected = (json.loads((d / "collect_summary.json").read_text()) for d in (out, ref))
    summary.pop("timing"), expected.pop("timing")  # wall clock, of each run
    assert summary == expected
    return []


def _check_pretrain(ref: Path, out: Path, rc: int, err: str, kill: Kill) -> list[str]:
    assert rc == 0, err[-3000:]
    a, b = load_file(str(out / "encoder" / "encoder.safetensors")), load_file(str(ref / "encoder" / "encoder.safetensors"))
    assert a.keys() == b.keys()
    for key in a:
        assert _nested_equal(a[key], b[key]), f"encoder weight {key} differs"
    final = f"checkpoints/step_{PRETRAIN_STEPS:08d}/trainer_rank0.pt"
    sa, sb = torch.load(out / final, weights_only=True), torch.load(ref / final, weights_only=True)
    for key in ("step", "model", "optimizer", "sampler", "generator", "collapse"):
        assert _nested_equal(sa[key], sb[key]), f"{final}: {key} differs"
    mine, theirs = json.loads((out / "summary.json").read_text()), json.loads((ref / "summary.json").read_text())
    assert mine["steps"] == theirs["steps"] == PRETRAIN_STEPS
    defects = []
    if not _nested_equal(mine["final"], theirs["final"]):
        defects.append(f"summary.json's final metrics are {mine['final']!r} (steps_per_s {mine['steps_per_s']}) after the "
                       f"resume, not the last step's (loss {theirs['final'].get('loss')!r}, ...)")
    return defects


def _ppo_state_dict(run: Path, frames: int) -> dict:
    state = torch.load(run / "checkpoints" / f"step_{frames:08d}" / "state.pt", weights_only=True)
    history = {k: v for k, v in state["history"].items() if k != "seconds"}
    history["curve"] = [{k: v for k, v in c.items() if k != "frames_per_s"} for c in history["curve"]]
    return {"ppo": state["ppo"], "history": history, "torch_rng": state["torch_rng"]}


def _check_ppo(ref: Path, out: Path, rc: int, err: str, kill: Kill) -> list[str]:
    assert rc == 0, err[-3000:]
    mine, theirs = json.loads((out / "metrics.json").read_text()), json.loads((ref / "metrics.json").read_text())
    assert mine["frames"] == theirs["frames"] == PPO_TOTAL
    assert [c["frames"] for c in mine["curve"]] == [c["frames"] for c in theirs["curve"]]
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == sorted(p.name for p in (ref / "checkpoints").iterdir())
    assert _complete_steps(out) == _complete_steps(ref)
    # everything up to the checkpoint it resumed from is the uninterrupted run's, bitwise
    frm = kill.resumed_from
    assert _nested_equal(_ppo_state_dict(out, frm), _ppo_state_dict(ref, frm)), f"the checkpoint at {frm} frames differs"

    def strip(curve):
        return [{k: v for k, v in c.items() if k != "frames_per_s"} for c in curve if c["frames"] <= frm]

    assert strip(mine["curve"]) == strip(theirs["curve"])
    assert [e for e in mine["episode_returns"] if e[0] <= frm] == [e for e in theirs["episode_returns"] if e[0] <= frm]
    assert [e for e in mine["evaluations"] if e["frames"] <= frm] == [e for e in theirs["evaluations"] if e["frames"] <= frm]
    # after it: a continuation with as many updates, finite losses and a finite final evaluation
    final = torch.load(out / "checkpoints" / f"step_{PPO_TOTAL:08d}" / "state.pt", weights_only=True)["ppo"]
    reference = torch.load(ref / "checkpoints" / f"step_{PPO_TOTAL:08d}" / "state.pt", weights_only=True)["ppo"]
    assert final["frames"] == PPO_TOTAL and final["updates"] == reference["updates"]
    assert all(math.isfinite(v) for c in mine["curve"] for k, v in c.items() if k.startswith("loss_"))
    evaluation = mine["evaluation"]
    assert evaluation["frames"] == PPO_TOTAL and evaluation["episodes"] == PPO_EVAL_EPISODES
    assert math.isfinite(evaluation["mean_return"]) and 0.0 <= evaluation["mean_return"] <= 1.0
    defects = []
    if [e["frames"] for e in mine["evaluations"]] != [e["frames"] for e in theirs["evaluations"]]:
        defects.append(f"evaluations at frames {[e['frames'] for e in mine['evaluations']]} after resuming at {frm}, "
                       f"not {[e['frames'] for e in theirs['evaluations']]} (eval_every restarts its count at the resume)")
    png = out / "curve.png"
    if not png.exists() or png.read_bytes()[:8] != b"\x89PNG\r\n\x1a\n":
        defects.append(f"curve.png is {'missing' if not png.exists() else 'not a PNG'} after the resume: "
                       "a run whose metrics.json exists is returned as finished without plotting it")
    return defects


# -- the stages ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Stage:
    name: str
    argv: Callable[[Path, Path], list[str]]  # (output folder, input dataset) -> the command
    first_unit: int  # the fewest units a kill may follow (see STAGES)
    progress: Callable[[Path], int]  # units committed on disk (-1: all of them)
    writing: Callable[[Path], str]  # what is being written ("": nothing)
    finishing: Callable[[Path], bool]  # past the last unit, before the last output
    state: Callable[[Path], str]  # what is on disk, for the table
    check: Callable[[Path, Path, int, str, Kill], list[str]]  # asserts; returns the defects seen

    def __str__(self) -> str:
        return self.name


# pretraining and PPO are killed after their first checkpoint: killed during their startup,
# before config.json, they leave a folder that --resume refuses ("holds no ... run to
# continue; drop --resume"), by design
STAGES = [
    Stage("collect", lambda out, _: ["collect", str(out), *COLLECT], 0, _collect_progress, _collect_writing,
          _collect_finishing, _collect_state, _check_collect),
    Stage("pretrain", lambda out, data: ["pretrain", f"dataset={data}", f"run_dir={out}", *PRETRAIN], 1,
          _checkpoint_progress(PRETRAIN_EVERY), _checkpoint_writing, _pretrain_finishing,
          lambda run: _run_state(run, PRETRAIN_EVERY, "summary.json"), _check_pretrain),
    Stage("ppo", lambda out, _: ["train", f"run_dir={out}", *PPO], 1, _checkpoint_progress(PPO_BATCH), _checkpoint_writing,
          _ppo_finishing, _ppo_state, _check_ppo),
]


# -- running, killing, resuming -----------------------------------------------------------
@dataclass
class Kill:
    mode: str
    after: int  # units committed before the kill may fire
    delay: float  # seconds after that ("delay" mode)
    units: int
    fired: bool = False
    seen: str = ""  # what the poll saw when it fired
    interrupted: str = ""  # what was on disk right after the kill
    resumed_from: int = 0  # steps / frames of the checkpoint the resume starts from

    def planned(self) -> str:
        return {"write": f"in a write after unit {self.after}/{self.units}",
                "delay": f"{self.delay * 1000:.0f} ms after unit {self.after}/{self.units}",
                "finish": "in the final outputs"}[self.mode]


@dataclass
class Reference:
    path: Path
    seconds: float
    units: int


def _in_process(argv: list[str]) -> tuple[int, str]:
    """``vep ARGV`` in this process; returns its exit code and stderr (torch's threads and
    random state are put back: the commands set both)."""
    threads, rng = torch.get_num_threads(), torch.get_rng_state()
    err = io.StringIO()
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            rc = main(argv)
    finally:
        torch.set_num_threads(threads)
        torch.set_rng_state(rng)
    return rc, err.getvalue()


#: a ``vep`` process that has done its imports and waits for its command line on stdin:
#: ``python -m vep_torchrl.cli ARGV`` without its ~3 s of imports on the clock
_SPARE = (
    "import json, sys\n"
    "import vep_torchrl.collect, vep_torchrl.pretrain, vep_torchrl.rl.train\n"
    "from vep_torchrl.cli import main\n"
    "sys.exit(main(json.loads(sys.stdin.readline())))\n"
)


class _Spares:
    """Hands out ``vep`` processes, starting the next one as each is taken, so that one's
    imports overlap the trial before it."""

    def __init__(self, folder: Path):
        self.folder, self.started, self.ready = folder, 0, None

    def _start(self) -> tuple[subprocess.Popen, Path]:
        self.started += 1
        log = self.folder / f"vep_{self.started}.log"
        with open(log, "w") as sink:
            proc = subprocess.Popen([sys.executable, "-c", _SPARE], stdin=subprocess.PIPE, stdout=sink, stderr=subprocess.STDOUT,
                                    env={**os.environ, "OMP_NUM_THREADS": "1"}, text=True)
        return proc, log

    def run(self, argv: list[str]) -> tuple[subprocess.Popen, Path]:
        """A process running ``vep ARGV``, and its log."""
        proc, log = self.ready or self._start()
        self.ready = self._start()
        try:
            proc.stdin.write(json.dumps(argv) + "\n")
            proc.stdin.close()
        except BrokenPipeError:
            proc.wait()
            raise AssertionError(f"the vep process died before its command ({proc.returncode}):\n{log.read_text()[-3000:]}") from None
        return proc, log

    def close(self) -> None:
        if self.ready is not None:
            self.ready[0].kill()
            self.ready[0].wait()
            self.ready = None


def _plan(stage: Stage, trial: int, reference: Reference) -> Kill:
    rng = random.Random(f"{stage.name}/{trial}")
    mode = MODES[trial % len(MODES)]
    after = rng.randint(stage.first_unit, reference.units - 1)
    delay = rng.uniform(0.0, reference.seconds / reference.units) if mode == "delay" else 0.0
    return Kill(mode, after, delay, reference.units)


def _run_and_kill(stage: Stage, argv: list[str], out: Path, kill: Kill, spares: _Spares) -> None:
    """Run ``vep ARGV`` in a subprocess and SIGKILL it at ``kill``'s point (if it gets there
    before finishing); records what the kill interrupted."""
    proc, log = spares.run(argv)
    armed, deadline = None, time.monotonic() + DEADLINE_S
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            done = stage.progress(out)
            done = kill.units if done < 0 else done
            if kill.mode == "finish":
                fire = "final outputs" if stage.finishing(out) else ""
            elif kill.mode == "write":
                fire = stage.writing(out) if done >= kill.after else ""
            elif done >= kill.after:  # "delay"
                armed = armed if armed is not None else time.monotonic()
                fire = f"{done} committed" if time.monotonic() - armed >= kill.delay else ""
            else:
                fire = ""
            if fire:
                proc.send_signal(signal.SIGKILL)
                kill.seen = fire
                break
            time.sleep(POLL_S)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc in (0, -signal.SIGKILL), f"the run to be killed failed ({rc}):\n{log.read_text()[-3000:]}"
    kill.fired = rc == -signal.SIGKILL
    kill.interrupted = stage.state(out) if kill.fired else "nothing: it finished first"


@pytest.fixture(scope="module")
def spares(tmp_path_factory):
    pool = _Spares(tmp_path_factory.mktemp("logs"))
    pool.ready = pool._start()  # its imports overlap the first reference run
    yield pool
    pool.close()


@pytest.fixture(scope="module", autouse=True)
def _table():
    yield
    if ROWS:
        rows = [("trial", "stage", "kill planned", "seen at the kill", "on disk after it", "outcome"), *ROWS]
        widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
        print("\nfault injection: SIGKILL, then --resume, against the uninterrupted run")
        for row in rows:
            print("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip())


@pytest.fixture(scope="module")
def toy_values(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "toy"
    make_toy_dataset(num_tasks=2, episodes_per_task=4, max_steps=40, track=8, size=36, seed=0, path=path).add_values(
        0.95, reset_on_reward=True)
    return path


@pytest.fixture(scope="module")
def references(tmp_path_factory, toy_values, spares) -> Callable[[Stage], Reference]:
    """Each stage's uninterrupted run, made once."""
    made: dict[str, Reference] = {}

    def get(stage: Stage) -> Reference:
        if stage.name not in made:
            path = tmp_path_factory.mktemp("reference") / stage.name
            start = time.perf_counter()
            rc, err = _in_process(stage.argv(path, toy_values))
            assert rc == 0, err[-3000:]
            seconds = time.perf_counter() - start
            if stage.name == "collect":
                data = OfflineDataset.load(path).data
                lengths = torch.bincount(data["episode"])
                assert bool((lengths >= CHUNK_FRAMES).all()), "every chunk is one episode only if each is >= --chunk-frames"
                units = len(lengths)
            elif stage.name == "pretrain":
                units = PRETRAIN_STEPS // PRETRAIN_EVERY
            else:
                units = PPO_TOTAL // PPO_BATCH
            made[stage.name] = Reference(path, seconds, units)
        return made[stage.name]

    return get


@pytest.mark.parametrize("trial", range(TRIALS))
@pytest.mark.parametrize("stage", STAGES, ids=str)
def test_sigkill_then_resume_matches_the_uninterrupted_run(stage, trial, spares, references, toy_values, tmp_path):
    reference = references(stage)
    kill = _plan(stage, trial, reference)
    out = tmp_path / stage.name
    argv = stage.argv(out, toy_values)
    outcome = "interrupted"
    try:
        _run_and_kill(stage, argv, out, kill, spares)
        if stage.name != "collect":
            steps = _complete_steps(out)
            assert steps, f"killed before a first checkpoint: {kill.interrupted}"
            kill.resumed_from = steps[-1]
        rc, err = _in_process([*argv, "--resume"])
        defects = stage.check(reference.path, out, rc, err, kill)
    except Exception as failure:
        outcome = f"FAILED: {type(failure).__name__}: {(str(failure) or '?').splitlines()[0][:120]}"
        raise
    else:
        outcome = f"XFAIL: {'; '.join(defects)}" if defects else {
            "collect": "dataset bitwise equal", "pretrain": "encoder bitwise equal",
            "ppo": f"faithful continuation from {kill.resumed_from} frames"}[stage.name]
    finally:
        ROWS.append((str(trial), stage.name, f"{kill.mode}: {kill.planned()}", kill.seen or "-", kill.interrupted, outcome))
    assert not defects, "; ".join(defects)
