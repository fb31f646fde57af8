"""Nothing a user owns changes behind their back: each test reproduces one way a dataset,
a run or the terminal used to be changed, hidden or blown up without a word, and checks
the behaviour now (files readable under the umask, bounded configs, values that are not
swapped, task names that cannot spoof the output)."""

import json
import os
import re
import shutil
import stat
from pathlib import Path

import pytest

from vep_torchrl import OfflineDataset, make_toy_dataset
from vep_torchrl.cli import main

PRETRAIN = ["batch_size=4", "checkpoint_every=2", "threads=1", "log_every=1", "logger=none"]


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def _error_after_bars(err: str) -> str:
    """The one error line of a command that drew progress bars: the last line, on its own."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err and [line for line in lines if "error:" in line] == lines[-1:], err
    return lines[-1]


@pytest.fixture
def toy(tmp_path):
    ds = make_toy_dataset(2, 6, seed=0, path=tmp_path / "toy")
    ds.add_values(0.95)
    return tmp_path / "toy"


@pytest.fixture
def umask():
    """``umask(mask)`` sets the process's umask for the test; the old one comes back after."""
    before = os.umask(0o022)
    yield os.umask
    os.umask(before)


# -- files others can read: every file honours the umask, like open() ------------------------
@pytest.mark.parametrize("mask", [0o022, 0o027], ids=["umask022", "umask027"])
def test_every_file_written_has_the_mode_the_umask_gives(tmp_path, umask, mask, capsys):
    umask(mask)
    data, run = tmp_path / "toy", tmp_path / "run"
    assert main(["toy", str(data), "--tasks", "2", "--episodes", "6"]) == 0
    assert main(["values", str(data), "--gamma", "0.9"]) == 0
    assert main(["inspect", str(data), "--json", str(tmp_path / "inspect.json")]) == 0
    assert main(["pretrain", f"dataset={data}", f"run_dir={run}", "steps=2", *PRETRAIN]) == 0
    assert main(["collect", str(tmp_path / "atari"), "--games", "Phoenix", "--frames", "100", "--envs", "2"]) == 0
    assert main(["train", "env=atari:Phoenix", "encoder=random", f"run_dir={tmp_path / 'ppo'}", "ppo.num_envs=2",
                 "ppo.frames_per_batch=128", "ppo.total_frames=128", "ppo.collector_workers=0", "eval_episodes=0",
                 "encoder_arch.embed_dim=8", "checkpoint_every=128"]) == 0
    files = list(tmp_path.rglob("*"))
    assert {p.name for p in files} >= {"metadata.json", "config.json", "summary.json", "encoder.safetensors", ".lock",
                                      "trainer_rank0.pt", "manifest.json", "inspect.json", "collect_summary.json",
                                      "state.pt", "metrics.json"}
    wrong = {str(p.relative_to(tmp_path)): oct(stat.S_IMODE(p.stat().st_mode)) for p in files
             if stat.S_IMODE(p.stat().st_mode) != (0o777 if p.is_dir() else 0o666) & ~mask}
    assert not wrong, wrong  # metadata, configs, summaries and encoders were 0600, their folders 0700


# -- configs that cannot blow up: aliases bounded before expansion, config files bounded -------
def _billion_laughs(levels: int = 9) -> str:
    lines = ['l0: &l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    lines += [f"l{i}: &l{i} [{', '.join([f'*l{i - 1}'] * 9)}]" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


def test_yaml_aliases_are_bounded_before_anything_is_built():
    from vep_torchrl.config import MAX_YAML_VALUES, _parse

    with pytest.raises(ValueError, match=r"^bomb.yaml: its aliases \(\*name\) expand to more than 100,000 values"):
        _parse(_billion_laughs(), source="bomb.yaml")  # 9**9 values in nine lines
    with pytest.raises(ValueError, match="refers to the value it is part of"):
        _parse("a: &a [1, *a]")
    with pytest.raises(ValueError, match="nests too deeply"):
        _parse("[" * 5000 + "]" * 5000)
    # what configs do with aliases still reads: shared values and merge keys
    assert _parse("x: &x {k: 1}\ny: {<<: *x, z: 2}\nz: [*x, *x]") == {"x": {"k": 1}, "y": {"k": 1, "z": 2}, "z": [{"k": 1}] * 2}
    assert len(_parse(_billion_laughs(levels=5))) == 5 and MAX_YAML_VALUES > 9**5


def test_an_alias_bomb_config_is_refused_at_once_and_claims_nothing(tmp_path):
    import subprocess
    import sys
    import time

    run = tmp_path / "exp"
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text(f"run_dir: {run}\n" + "\n".join(f"# {line}" for line in _billion_laughs().splitlines())
                    + "\ncollect:\n  notes: &n0 [x, x, x, x, x, x, x, x, x]\n"
                    + "".join(f"  n{i}: &n{i} [{', '.join([f'*n{i - 1}'] * 9)}]\n" for i in range(1, 9)))
    start = time.perf_counter()
    # on the code before, this took over 60 s and 1.5 GB and grew, in dataclasses.asdict
    proc = subprocess.run([sys.executable, "-m", "vep_torchrl.cli", "experiment", "--config", str(bomb)],
                          capture_output=True, text=True, timeout=120)
    seconds = time.perf_counter() - start
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [f"error: {bomb}: its aliases (*name) expand to more than 100,000 values; "
                                               "write the values out, or use fewer aliases (a config needs a few hundred)."]
    assert not run.exists() and seconds < 60


def test_an_oversized_config_file_is_refused_before_it_is_read(tmp_path, capsys):
    big = tmp_path / "big.yaml"
    big.write_text("steps: 3\n" + "# padding\n" * 200_000)  # 2 MB of comments: valid YAML
    assert main(["pretrain", "--config", str(big)]) == 2
    err = _one_line_error(capsys)
    assert err == (f"error: config file {big} is 1.9 MiB, more than the 1 MiB a config may take: give --config a YAML file "
                   "of settings (data belongs in a dataset).")
    big.write_bytes(b"steps: 3\n\xff\xfe")
    assert main(["pretrain", "--config", str(big)]) == 2
    assert "is not UTF-8 text" in _one_line_error(capsys)


# -- values are owned data: vep collect --resume never rewrites what it did not write -------------
def _tree(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file() and p.name != ".lock"}


def test_collect_resume_on_a_finished_toy_dataset_refuses_other_games_and_keeps_the_values(tmp_path, capsys):
    data = tmp_path / "d"
    assert main(["toy", str(data), "--tasks", "2", "--episodes", "6"]) == 0
    assert main(["values", str(data), "--gamma", "0.7"]) == 0
    before = _tree(data)
    capsys.readouterr()
    # the reproduction: this returned 0, kept the toy tasks and rewrote the values with gamma 0.95
    assert main(["collect", str(data), "--games", "DemonAttack", "--frames", "5000", "--resume"]) == 2
    err = _one_line_error(capsys)
    assert err.startswith(f"error: {data} holds a finished dataset, written for tasks ['toy_0', 'toy_1'], not ['DemonAttack']")
    assert _tree(data) == before and OfflineDataset.load(data).value_config["gamma"] == 0.7


def test_collect_resume_on_a_finished_collection_returns_at_once_or_names_what_differs(tmp_path, capsys):
    data = tmp_path / "d"
    args = ["collect", str(data), "--games", "DemonAttack", "--frames", "200", "--envs", "2"]
    assert main(args) == 0
    assert main(["values", str(data), "--gamma", "0.7", "--reset-on-reward"]) == 0
    before = _tree(data)
    capsys.readouterr()
    assert main([*args, "--resume"]) == 2  # the default --gamma 0.95 would have replaced the user's values
    assert _one_line_error(capsys) == (
        f"error: --resume: {data / 'values'} holds values computed with gamma 0.7, and this request asks for gamma 0.95: "
        f"pass the same --gamma to finish the collection, or recompute the values with `vep values {data}` "
        "(nothing was changed).")
    for extra, named in ((["--seed", "1"], "(seed was 0, now 1)"), (["--games", "SpaceInvaders"], "not ['SpaceInvaders']"),
                         (["--policy", "{kind: sticky, repeat: 0.5}"], "policy was {'kind': 'random'}, now {'kind': 'sticky'")):
        assert main([*args, "--resume", *extra]) == 2
        assert named in _one_line_error(capsys)
    assert main([*args, "--resume", "--gamma", "0.7"]) == 0  # the same request: nothing to do
    assert "already complete: nothing was written" in capsys.readouterr().out
    assert _tree(data) == before
    # killed after the dataset was finished but before its values: the resume writes them
    for name in ("values", "collect_summary.json"):
        target = data / name
        shutil.rmtree(target) if target.is_dir() else target.unlink()
    assert main([*args, "--resume"]) == 0
    assert OfflineDataset.load(data).value_config["gamma"] == 0.95 and (data / "collect_summary.json").exists()


# -- a clean terminal: VEP_DEBUG, SIGTERM, full disks and long names ------------------------------
def _failing(monkeypatch, err: BaseException) -> None:
    def command(args):
        raise err

    monkeypatch.setattr("vep_torchrl.cli.commands.cmd_report", command)


@pytest.mark.parametrize("value, debugging", [("0", False), ("false", False), ("no", False), ("on", False), ("", False),
                                              ("1", True), ("true", True), ("YES", True)])
def test_vep_debug_is_on_only_for_1_true_or_yes(monkeypatch, capsys, value, debugging):
    monkeypatch.setenv("VEP_DEBUG", value)  # VEP_DEBUG=0 used to show the traceback
    _failing(monkeypatch, ZeroDivisionError("boom"))
    if debugging:
        with pytest.raises(ZeroDivisionError):
            main(["report", "runs/x"])
    else:
        assert main(["report", "runs/x"]) == 1
        assert "unexpected ZeroDivisionError: boom" in _one_line_error(capsys)


def test_a_full_disk_anywhere_is_the_one_documented_line(monkeypatch, capsys, tmp_path):
    import errno

    _failing(monkeypatch, OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "run" / "encoder.safetensors")))
    assert main(["report", "runs/x"]) == 1
    err = _one_line_error(capsys)
    assert err.startswith("error: no space left on /") and f"while writing {tmp_path / 'run' / 'encoder.safetensors'}" in err
    assert err.endswith("; nothing committed was lost: free some space and run it again (--resume continues a collection "
                        "or a run)")


def test_a_full_disk_while_an_encoder_is_saved_is_the_no_space_line(monkeypatch, tmp_path):
    from vep_torchrl.data import memmap_io
    from vep_torchrl.errors import NoSpaceError
    from vep_torchrl.models import build_encoder, save_encoder

    encoder = build_encoder({"embed_dim": 8}, (3, 64, 64))
    save_encoder(encoder, tmp_path / "enc")
    before = _tree(tmp_path / "enc")
    usage = shutil.disk_usage("/")
    monkeypatch.setattr(memmap_io.shutil, "disk_usage", lambda _: usage._replace(free=1 << 20))
    with pytest.raises(NoSpaceError, match=r"^no space left on .*: needed \d+ MB, free 1 MB; nothing committed was lost"):
        save_encoder(encoder, tmp_path / "enc")  # was "unexpected SafetensorError"
    assert _tree(tmp_path / "enc") == before and [p.name for p in tmp_path.iterdir()] == ["enc"]


def test_a_file_name_too_long_is_one_short_line(monkeypatch, capsys, tmp_path):
    long = "k" * 5000
    assert main(["pretrain", f"dataset={tmp_path / long}", f"run_dir={tmp_path / 'run'}"]) in (1, 2)
    err = _one_line_error(capsys)
    assert len(err) < 300 and long not in err, err
    from vep_torchrl.data.memmap_io import check_key

    with pytest.raises(ValueError, match=r"is 5000 characters, more than the 200 a key may have"):
        check_key(long)


def test_sigterm_ends_a_pretraining_run_like_ctrl_c_and_the_resume_finishes_it(toy, tmp_path):
    import signal
    import subprocess
    import sys
    import time

    run = tmp_path / "run"
    argv = [sys.executable, "-m", "vep_torchrl.cli", "pretrain", f"dataset={toy}", f"run_dir={run}", *PRETRAIN, "prefetch=2"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen([*argv, "steps=100000"], stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.time() + 120
    while not list(run.glob("checkpoints/step_*/COMPLETE")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.2)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert _error_after_bars(err) == (  # no traceback, no leaked-semaphore warning
        "error: terminated (SIGTERM); what was committed is kept: pretrain, train and collect continue with --resume, "
        "experiment by running it again")
    assert "leaked" not in err and (run / ".lock").read_text() == ""  # the lock was released
    step = int(sorted(run.glob("checkpoints/step_*/COMPLETE"))[-1].read_text())
    done = subprocess.run([*argv, f"steps={step + 2}", "--resume"], capture_output=True, text=True, env=env, timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads((run / "summary.json").read_text())["steps"] == step + 2


# -- task names: validated when written, escaped when printed ---------------------------------------
@pytest.mark.parametrize("name, why", [("\x1b[2Jvalid", r"holds 1 control or formatting character\(s\) \(\\x1b\)"),
                                       ("ok\rspoofed", r"\(\\r\)"), ("abc\u202edef", r"\(\\u202e\)"),
                                       ("   ", "is blank"), ("x" * 201, "is 201 characters, more than 200")])
def test_a_task_name_that_could_spoof_the_terminal_is_refused_before_anything_is_written(tmp_path, name, why):
    from vep_torchrl import OfflineDatasetWriter

    with pytest.raises(ValueError, match=rf"^tasks\[1\]: task name .* {why}; task names are printed"):
        OfflineDatasetWriter(tmp_path / "d", ["fine", name])
    assert not (tmp_path / "d").exists()
    with pytest.raises(ValueError, match=r"\['a'\] appear more than once"):
        OfflineDatasetWriter(tmp_path / "d", ["a", "b", "a"])


def test_task_names_read_from_a_file_are_escaped_when_printed(toy, capsys):
    meta = json.loads((toy / "metadata.json").read_text())
    meta["tasks"][0]["name"] = "\x1b[2J\x1b[32mall fine\u202e"  # written by hand: clears the screen, hides the rest
    (toy / "metadata.json").write_text(json.dumps(meta))
    assert main(["inspect", str(toy)]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out and "\u202e" not in out and "\\x1b[2J\\x1b[32mall fine\\u202e" in out
    meta["tasks"][1]["name"] = meta["tasks"][0]["name"]
    (toy / "metadata.json").write_text(json.dumps(meta))
    assert main(["inspect", str(toy)]) == 2  # two tasks of one name: which one a name means would be a guess
    assert _one_line_error(capsys).startswith(f"error: {toy / 'metadata.json'}: field 'tasks' names ['\\x1b[2J")


# -- settings that imply absurd memory or data are refused before anything is allocated ------------
@pytest.mark.parametrize("setting, message", [
    # bounded where it is declared, before the memory estimate (which tests/test_hostile_settings.py reaches)
    ("encoder.embed_dim=1000000000", r"^error: encoder\.embed_dim is at most 65,536, got 1000000000\.$"),
    ("batch_size=100000", r"^error: batch_size=100000 is more than the 764 frames of .*: lower batch_size \(at most 764\)"),
    ("frame_stack=500", r"^error: frame_stack is at most 64, got 500\.$"),  # bounded where declared
])
def test_settings_the_dataset_or_machine_cannot_hold_are_refused_at_once(toy, tmp_path, capsys, setting, message):
    import time

    run = tmp_path / "run"
    start = time.perf_counter()
    assert main(["pretrain", f"dataset={toy}", f"run_dir={run}", "steps=2", *PRETRAIN, setting]) == 2
    assert re.match(message, _one_line_error(capsys)) and time.perf_counter() - start < 30
    assert not run.exists()  # nothing claimed


def test_encoder_parameters_are_counted_without_allocating():
    from vep_torchrl.models import build_encoder
    from vep_torchrl.models.encoders import encoder_parameters

    spec = {"class": "DMCVBEncoder", "embed_dim": 16}
    assert encoder_parameters(spec, (3, 64, 64)) == sum(p.numel() for p in build_encoder(spec, (3, 64, 64)).parameters())


# -- values are owned data: runs record what they trained on, swaps are whole and locked ------------
def test_a_run_records_the_fingerprints_and_resume_refuses_other_values(toy, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["pretrain", f"dataset={toy}", f"run_dir={run}", "steps=2", *PRETRAIN]) == 0
    recorded = json.loads((run / "summary.json").read_text())["dataset_fingerprint"]
    assert recorded == json.loads((run / "config.json").read_text())["dataset_fingerprint"] == OfflineDataset.load(toy).fingerprint
    assert set(recorded) == {"frames", "values"} and all(len(v) == 64 for v in recorded.values())
    assert main(["values", str(toy), "--gamma", "0.7"]) == 0  # someone recomputes the values the run trained on
    changed = OfflineDataset.load(toy).fingerprint
    assert changed["frames"] == recorded["frames"] and changed["values"] != recorded["values"]
    capsys.readouterr()
    for steps in (2, 4):  # the finished run, and continuing it: both would have gone on with the new values
        assert main(["pretrain", f"dataset={toy}", f"run_dir={run}", f"steps={steps}", *PRETRAIN, "--resume"]) == 2
        assert _one_line_error(capsys) == (
            f"error: --resume: {run} trained on {toy} up to step 2: the dataset changed since (values fingerprint was "
            f"{recorded['values'][:12]}, now {changed['values'][:12]}; frames fingerprint {recorded['frames'][:12]}, "
            "unchanged): restore the values it trained on (or recompute them with the same settings), or start a new run_dir.")
    assert main(["values", str(toy), "--gamma", "0.95"]) == 0  # the same settings give the same values, byte for byte
    assert OfflineDataset.load(toy).fingerprint == recorded
    assert main(["pretrain", f"dataset={toy}", f"run_dir={run}", "steps=4", *PRETRAIN, "--resume"]) == 0


def test_a_reader_keeps_the_values_it_mapped_and_a_second_writer_is_locked_out(toy, capsys):
    from vep_torchrl.locks import FolderLock

    reader = OfflineDataset.load(toy)
    old = reader.data["mc_value"].clone()
    OfflineDataset.load(toy).add_values(0.5)  # vep values while a pretraining run reads the dataset
    assert reader.data["mc_value"].equal(old) and reader.value_config["gamma"] == 0.95  # the old values, whole
    assert not OfflineDataset.load(toy).data["mc_value"].equal(old)
    assert not (toy / ".lock").exists()  # a finished dataset is left without a lock file
    with FolderLock(toy, "dataset"):  # another process writing the dataset (a collection, vep values)
        assert main(["values", str(toy), "--gamma", "0.7"]) == 1
        assert re.match(rf"error: {toy} is in use by process {os.getpid()} on .*: wait for it to finish, or choose another "
                        "dataset\\.$", _one_line_error(capsys))
    assert OfflineDataset.load(toy).value_config["gamma"] == 0.5


def test_vep_values_is_refused_while_another_process_reads_the_dataset(toy, capsys):
    import signal
    import subprocess
    import sys

    code = ("import time\nfrom vep_torchrl import OfflineDataset\n"
            f"ds = OfflineDataset.load({str(toy)!r})\nprint('reading', flush=True)\ntime.sleep(120)\n")
    reader = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)  # as a pretraining run
    try:
        assert reader.stdout.readline().strip() == "reading"
        before = _tree(toy)
        assert main(["values", str(toy), "--gamma", "0.7"]) == 1  # it swapped the values under the reader
        assert _one_line_error(capsys) == (f"error: {toy} is being read by process(es) {reader.pid} (a pretraining or "
                                           "evaluation): wait for it to finish, or copy the dataset and write there; "
                                           "nothing was changed.")
        assert _tree(toy) == before
        OfflineDataset.load(toy)  # other readers read on meanwhile
    finally:
        reader.send_signal(signal.SIGKILL)
        reader.wait()
    assert main(["values", str(toy), "--gamma", "0.7"]) == 0  # the reader is gone: its lock went with it


_KILL_AT = """
import os, sys
from vep_torchrl import OfflineDataset
from vep_torchrl.data import dataset, memmap_io
point, renames = sys.argv[2], []
real_rename, real_write, real_digest = os.rename, memmap_io.write_memmap, memmap_io.file_digest
def rename(a, b):  # os.rename itself: the swap's two renames, values -> .old_values and .new_values -> values
    swap = os.path.basename(b) in (".old_values", "values")
    renames.extend([b] if swap else [])
    if swap and point == "between the renames" and len(renames) == 2:
        os._exit(9)  # as SIGKILL: no cleanup runs
    real_rename(a, b)
    if swap and point == "after the swap" and len(renames) == 2:
        os._exit(9)
def write(parts, directory, **kw):
    out = real_write(parts, directory, **kw)
    if point == "before the swap":  # the new folder is complete, not yet swapped in
        os._exit(9)
    return out
def digest(path, *args):
    if point == "while writing":  # the new values' files are written, their manifest is not
        os._exit(9)
    return real_digest(path, *args)
dataset.os.rename, dataset.write_memmap, memmap_io.file_digest = rename, write, digest
OfflineDataset.load(sys.argv[1]).add_values(0.5)
"""


@pytest.mark.parametrize("point", ["while writing", "before the swap", "between the renames", "after the swap"])
def test_a_kill_while_values_are_rewritten_loses_nothing_and_mixes_nothing(toy, point):
    import gc
    import subprocess
    import sys

    loaded = OfflineDataset.load(toy)
    new = OfflineDataset(loaded.data.exclude("mc_value").clone(), loaded.metadata).add_values(0.5)  # in memory only
    old = {"values": loaded.data["mc_value"].clone(), "config": loaded.value_config, "fingerprint": loaded.fingerprint}
    del loaded  # a reader here would hold the writer off (see the next test)
    gc.collect()
    proc = subprocess.run([sys.executable, "-c", _KILL_AT, str(toy), point], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 9, proc.stderr
    left = {p.name for p in toy.iterdir()}
    assert ("values" in left, ".old_values" in left) == {"while writing": (True, False), "before the swap": (True, False),
                                                         "between the renames": (False, True), "after the swap": (True, True)}[point]
    after = OfflineDataset.load(toy)  # a reader, then: the old values or the new ones, whole
    swapped = point == "after the swap"
    assert after.value_config == (new.value_config if swapped else old["config"]) and after.validate() == [] and after.verify() == []
    assert after.data["mc_value"].equal(new.data["mc_value"] if swapped else old["values"])
    assert (after.fingerprint["values"] == old["fingerprint"]["values"]) is not swapped
    OfflineDataset.load(toy).add_values(0.5)  # the next writer finds the folder as the kill left it, and finishes
    final = OfflineDataset.load(toy)
    assert final.data["mc_value"].equal(new.data["mc_value"]) and final.verify() == []
    assert sorted(p.name for p in toy.iterdir()) == ["data", "metadata.json", "values"]


def test_the_experiment_reuses_a_finished_pretraining_only_on_the_values_it_trained_on(tmp_path, capsys):
    args = ["experiment", "train_games=[SpaceInvaders]", "test_games=[Phoenix]", "methods=[vep]", "seeds=[0]",
            "collect={frames_per_game: 300, num_envs: 2, chunk_frames: 100}", "diagnostics={}",
            "pretrain={steps: 2, batch_size: 8, checkpoint_every: 2, log_every: 1}",
            "train={ppo: {num_envs: 2, frames_per_batch: 64, total_frames: 64, minibatch: 32, collector_workers: 0}, "
            "eval_episodes: 0, checkpoint_every: 64}", f"run_dir={tmp_path}"]
    assert main(args) == 0
    data = tmp_path / "data"
    trained = json.loads((tmp_path / "pretrain" / "vep" / "summary.json").read_text())["dataset_fingerprint"]
    assert main(["values", str(data), "--gamma", "0.7", "--reset-on-reward"]) == 0
    capsys.readouterr()
    assert main(args) == 2  # it recomputed them with its own settings and went on, without a word
    assert _one_line_error(capsys).startswith(f"error: {data / 'values'} holds values computed with {{'gamma': 0.7}}, not "
                                              "the experiment's")
    ds = OfflineDataset.load(data)
    ds._write_values(data, ds.data["mc_value"] * 0.5, {**ds.value_config, "gamma": 0.95})  # other values, same settings
    now = OfflineDataset.load(data).fingerprint
    assert main(args) == 2
    assert _one_line_error(capsys) == (
        f"error: {tmp_path / 'pretrain' / 'vep'} is finished: the dataset changed since (values fingerprint was "
        f"{trained['values'][:12]}, now {now['values'][:12]}; frames fingerprint {trained['frames'][:12]}, unchanged): "
        "restore the values it trained on, or use a new run_dir.")


# -- one validation path: what vep inspect rejects, no command uses --------------------------------
def _damage(dataset: Path, how: str) -> str:
    """Damage ``dataset`` as a hand edit or a bad copy would; returns what the refusal names."""
    meta_file, data_meta = dataset / "metadata.json", dataset / "data" / "meta.json"
    meta, data = json.loads(meta_file.read_text()), json.loads(data_meta.read_text())
    if how == "device":
        data["device"] = "cuda:0"
        named = f"{data_meta}: field 'device' is 'cuda:0'; dataset files are mapped on the CPU"
    elif how == "no pixels":
        del data["pixels"]
        (dataset / "data" / "pixels.memmap").unlink()
        named = f"{dataset} fails the dataset checks (1 problem(s): pixels: missing)"
    elif how == "task ids":
        meta["tasks"] = meta["tasks"][:1]
        named = f"{dataset} fails the dataset checks (1 problem(s): task: ids must lie in 0..0 (the tasks in metadata.json))"
    else:
        meta["frame_shape"] = [3, 84, 84]
        named = f"{dataset} fails the dataset checks (1 problem(s): pixels: frames are (1, 84, 84) but metadata.json says (3, 84, 84))"
    meta_file.write_text(json.dumps(meta))
    data_meta.write_text(json.dumps(data))
    return named


@pytest.mark.parametrize("how", ["device", "no pixels", "task ids", "frame shape"])
def test_every_command_refuses_a_dataset_that_vep_inspect_rejects(toy, tmp_path, capsys, how):
    from vep_torchrl.models import build_encoder, save_encoder

    save_encoder(build_encoder({"embed_dim": 8}, (1, 84, 84)), tmp_path / "enc")
    named = _damage(toy, how)
    before = _tree(toy)
    for argv in (["inspect", str(toy)], ["values", str(toy)], ["evaluate", str(tmp_path / "enc"), str(toy)],
                 ["pretrain", f"dataset={toy}", f"run_dir={tmp_path / 'run'}", "steps=2", *PRETRAIN]):
        code = main(argv)
        err = capsys.readouterr().err
        if argv[0] == "inspect" and how != "device":  # inspect lists the problems, one a line
            assert code == 1 and named.split("(1 problem(s): ")[1].rstrip(")") in err
            continue
        assert code == 1 and len(err.strip().splitlines()) == 1 and err.startswith(f"error: {named}"), (argv, err)
    assert not (tmp_path / "run").exists() and _tree(toy) == before  # nothing claimed, nothing written


def test_a_device_in_any_meta_json_entry_is_named(toy):
    from vep_torchrl.errors import DatasetError

    file = toy / "data" / "next" / "meta.json"  # a nested folder's entry, not only the top folder
    meta = json.loads(file.read_text())
    meta["reward"]["device"] = "cuda:0"
    file.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=rf"^{file}: entry 'next/reward': field 'device' is 'cuda:0'; dataset files are "
                                           "mapped on the CPU"):
        OfflineDataset.load(toy)


def test_damaged_checkpoints_are_refused_with_their_path_whatever_their_bytes(toy, tmp_path, capsys):
    import torch

    from vep_torchrl.models import build_encoder, load_encoder, save_encoder

    run, ppo = tmp_path / "run", tmp_path / "ppo"
    assert main(["pretrain", f"dataset={toy}", f"run_dir={run}", "steps=2", *PRETRAIN]) == 0
    state = run / "checkpoints" / "step_00000002" / "trainer_rank0.pt"
    torch.save({"step": 2}, state)  # a dict without its keys: was "missing key 'model'", no file named
    capsys.readouterr()
    assert main(["pretrain", f"dataset={toy}", f"run_dir={run}", "steps=4", *PRETRAIN, "--resume"]) == 1
    assert _one_line_error(capsys).startswith(f"error: {state} does not hold what a vep-torchrl checkpoint holds (no entry "
                                              "'model'); it is damaged or from another version.")
    train = ["train", "env=atari:Phoenix", "encoder=random", f"run_dir={ppo}", "ppo.num_envs=2", "ppo.frames_per_batch=64",
             "ppo.minibatch=32", "ppo.collector_workers=0", "eval_episodes=0", "encoder_arch.embed_dim=8", "checkpoint_every=64"]
    assert main([*train, "ppo.total_frames=64"]) == 0
    capsys.readouterr()
    ppo_state = ppo / "checkpoints" / "step_00000064" / "state.pt"
    for junk in (os.urandom(4096), b"PK\x03\x04" + os.urandom(200), b""):  # random bytes, a broken zip, nothing
        ppo_state.write_bytes(junk)
        assert main([*train, "ppo.total_frames=128", "--resume"]) == 1
        assert _one_line_error(capsys).startswith(f"error: {ppo_state} is corrupt or not a vep-torchrl checkpoint (")
    encoder = save_encoder(build_encoder({"embed_dim": 8}, (1, 84, 84)), tmp_path / "enc")
    for junk, named in ((b"\xff\xfe" + os.urandom(64), "is corrupted"), (b'"just a string"', "holds a JSON str"),
                        (b'{"class": "ConvEncoder", "kwargs": {"embed_dim": "x"}}', "cannot be built from its kwargs")):
        (encoder / "config.json").write_bytes(junk)
        with pytest.raises(ValueError, match=rf"^{encoder / 'config.json'}:? .*{named}"):
            load_encoder(encoder)


# -- nothing claimed before it is real -------------------------------------------------------------
def test_a_run_that_fails_before_its_first_checkpoint_leaves_nothing_behind(toy, tmp_path, capsys, monkeypatch):
    from vep_torchrl.pretrain import Pretrainer

    run, argv = tmp_path / "run", ["pretrain", f"dataset={toy}", f"run_dir={tmp_path / 'run'}", "steps=4", *PRETRAIN]
    real = Pretrainer.train_step

    def failing_at(step):
        def train_step(self, batch):
            if self.step + 1 == step:
                raise RuntimeError(f"failed at step {step}")
            return real(self, batch)
        return train_step

    monkeypatch.setattr(Pretrainer, "train_step", failing_at(1))
    assert main(argv) == 1 and _error_after_bars(capsys.readouterr().err) == "error: failed at step 1"  # on its own line
    assert not run.exists()  # it wrote config.json and claimed the folder: the same command then asked for --resume
    run.mkdir()  # a folder the user made stays, empty
    assert main(argv) == 1 and sorted(run.iterdir()) == []
    monkeypatch.setattr(Pretrainer, "train_step", failing_at(3))  # after the checkpoint at step 2: kept for --resume
    assert main(argv) == 1
    assert [p.name for p in (run / "checkpoints").iterdir()] == ["step_00000002"]
    monkeypatch.undo()
    capsys.readouterr()
    assert main([*argv, "--resume"]) == 0 and json.loads((run / "summary.json").read_text())["steps"] == 4


@pytest.mark.parametrize("resume", [False, True])
def test_a_run_in_use_is_reported_as_in_use_with_or_without_resume(toy, tmp_path, capsys, resume):
    import signal
    import subprocess
    import sys

    run = tmp_path / "run"
    assert main(["pretrain", f"dataset={toy}", f"run_dir={run}", "steps=2", *PRETRAIN]) == 0
    (run / "summary.json").unlink()  # an unfinished run, as while it trains
    code = f"from vep_torchrl.locks import FolderLock\nimport time\nlock = FolderLock({str(run)!r}).acquire()\nprint('locked', flush=True)\ntime.sleep(120)\n"
    holder = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        capsys.readouterr()
        # it was told to pass --resume (without it), as if the run were free
        assert main(["pretrain", f"dataset={toy}", f"run_dir={run}", "steps=4", *PRETRAIN, *(["--resume"] if resume else [])]) == 1
        assert re.match(rf"error: {run} is in use by process {holder.pid} on .*: wait for it to finish, or choose another "
                        "run_dir\\.$", _one_line_error(capsys))
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()


@pytest.mark.parametrize("setting, named", [("ppo.frames_per_batch=100000000", r"ppo\.frames_per_batch=100000000 ")])
def test_ppo_settings_the_machine_cannot_hold_are_refused_with_the_estimate(tmp_path, capsys, setting, named):
    run = tmp_path / "ppo"
    assert main(["train", "env=atari:Phoenix", "encoder=random", f"run_dir={run}", setting]) == 2
    err = _one_line_error(capsys)
    assert re.search(named, err) and re.search(r"needs at least [\d.]+ [GT]B of memory, and this machine has [\d.]+ [KMGT]B available", err)
    assert not run.exists()  # claimed while the env was probed, and given back


def test_an_experiment_refused_by_its_checks_leaves_no_folder_and_no_lock(tmp_path, capsys):
    run = tmp_path / "exp"
    assert main(["experiment", f"run_dir={run}", "pretrain.stepz=5"]) == 2
    assert "stepz" in _one_line_error(capsys) and not run.exists()  # it was left holding only its .lock
    run.mkdir()
    assert main(["experiment", f"run_dir={run}", "collect.frames_per_gaem=5"]) == 2
    assert "frames_per_gaem" in _one_line_error(capsys) and list(run.iterdir()) == []  # the user's folder stays, empty


def test_resume_on_a_dataset_recreated_at_the_same_path_names_the_frames(toy, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["pretrain", f"dataset={toy}", f"run_dir={run}", "steps=2", *PRETRAIN]) == 0
    before = OfflineDataset.load(toy).fingerprint
    shutil.rmtree(toy)
    make_toy_dataset(2, 6, seed=1, path=toy).add_values(0.95)  # other episodes under the same name
    now = OfflineDataset.load(toy).fingerprint
    capsys.readouterr()
    assert main(["pretrain", f"dataset={toy}", f"run_dir={run}", "steps=4", *PRETRAIN, "--resume"]) == 2
    assert (f"(values fingerprint was {before['values'][:12]}, now {now['values'][:12]}; frames fingerprint was "
            f"{before['frames'][:12]}, now {now['frames'][:12]})") in _one_line_error(capsys)
