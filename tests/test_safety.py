"""Datasets and run folders that cannot hurt their user: each test reproduces one way a
hostile or damaged folder used to run code, write on read, clobber a run, race another
process or die without a message, and checks the safe behaviour now."""

import errno
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from tensordict import NonTensorData, TensorDict

from vep_torchrl import OfflineDataset, OfflineDatasetWriter, make_toy_dataset
from vep_torchrl.cli import main
from vep_torchrl.collect import collect_atari
from vep_torchrl.data import import_torchrl_dataset, memmap_io
from vep_torchrl.errors import CheckpointError, DatasetError, NoSpaceError, RunLockedError, UnsafeFileError
from vep_torchrl.experiment import ExperimentConfig, _check_unchanged
from vep_torchrl.locks import LOCK_FILE, FolderLock
from vep_torchrl.runs import load_state, save_state


class _Payload:
    """What a hostile dataset pickles: unpickling it would create the marker file."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _tree(path: Path) -> dict[str, str]:
    return {str(p.relative_to(path)): _digest(p) for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture
def toy(tmp_path):
    ds = make_toy_dataset(2, 6, seed=0, path=tmp_path / "toy")
    ds.add_values(0.95)
    return tmp_path / "toy"


def _add_entry(dataset: Path, key: str, value) -> None:
    """Rewrite ``dataset/data`` with one more entry, as a hostile sender would."""
    data = TensorDict.load_memmap(dataset / "data").clone()
    data.set(key, value)
    shutil.rmtree(dataset / "data")
    data.memmap(dataset / "data")


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


# -- 1. a dataset folder never runs code -----------------------------------------------------
@pytest.mark.parametrize("opener", ["load", "inspect", "pretrain", "import"])
def test_a_pickled_entry_is_refused_and_never_unpickled(toy, tmp_path, capsys, opener):
    marker = tmp_path / "marker"
    _add_entry(toy, "evil", NonTensorData(_Payload(str(marker)), batch_size=[len(OfflineDataset.load(toy))]))
    assert list((toy / "data" / "evil").glob("*.pickle")) or list((toy / "data" / "evil").glob("*.pkl"))
    if opener == "load":
        with pytest.raises(UnsafeFileError, match=r"entry 'evil' is a NonTensorData"):
            OfflineDataset.load(toy)
    elif opener == "import":
        with pytest.raises(UnsafeFileError, match=r"entry 'evil' is a NonTensorData"):
            import_torchrl_dataset(toy / "data", tmp_path / "imported")
        assert not (tmp_path / "imported" / "metadata.json").exists()
    else:
        argv = ["inspect", str(toy)] if opener == "inspect" else ["pretrain", f"dataset={toy}", f"run_dir={tmp_path / 'run'}", "steps=2"]
        assert main(argv) == 1
        err = _one_line_error(capsys)
        assert "entry 'evil' is a NonTensorData" in err and "valid" not in capsys.readouterr().out
    assert not marker.exists()


def test_a_non_tensor_entry_without_pickle_is_refused_too(toy):
    _add_entry(toy, "note", NonTensorData("hello", batch_size=[len(OfflineDataset.load(toy))]))
    with pytest.raises(UnsafeFileError, match=r"entry 'note' is a NonTensorData.*do not hold"):
        OfflineDataset.load(toy)


def test_a_foreign_class_in_meta_json_is_refused(toy):
    meta = json.loads((toy / "data" / "meta.json").read_text())
    meta["_class"] = "mypackage:MyTensorClass"
    (toy / "data" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(UnsafeFileError, match="not a plain TensorDict"):
        OfflineDataset.load(toy)


# -- 2. reading never writes --------------------------------------------------------------
def test_a_truncated_memmap_is_an_error_naming_both_sizes_and_is_left_as_it_was(toy, capsys):
    pixels = toy / "data" / "pixels.memmap"
    size = pixels.stat().st_size
    os.truncate(pixels, size - 1000)
    before = _digest(pixels)
    with pytest.raises(DatasetError, match=rf"pixels.memmap is {size - 1000} bytes but its metadata says {size} .*truncated"):
        OfflineDataset.load(toy)
    assert main(["inspect", str(toy)]) == 1
    assert f"is {size - 1000} bytes but its metadata says {size}" in _one_line_error(capsys)
    assert pixels.stat().st_size == size - 1000 and _digest(pixels) == before  # not zero-extended


def test_a_symlink_leaving_the_dataset_is_refused_and_its_target_untouched(toy, tmp_path):
    outside = tmp_path / "elsewhere.bin"
    pixels = toy / "data" / "pixels.memmap"
    shutil.copy(pixels, outside)
    os.truncate(outside, outside.stat().st_size // 2)  # a short target: the old loader grew it
    pixels.unlink()
    pixels.symlink_to(outside)
    before = _digest(outside)
    with pytest.raises(UnsafeFileError, match=r"outside the dataset folder"):
        OfflineDataset.load(toy)
    assert _digest(outside) == before


def test_a_symlink_inside_the_dataset_is_fine(toy):
    pixels = toy / "data" / "pixels.memmap"
    inner = toy / "pixels_copy.bin"
    shutil.move(pixels, inner)
    pixels.symlink_to(inner)
    assert len(OfflineDataset.load(toy)) > 0


def test_reading_and_in_place_writes_never_reach_the_files(toy):
    files = [p for p in toy.rglob("*") if p.is_file()]
    before = _tree(toy)
    for p in files:
        p.chmod(0o444)  # a dataset shared read-only
    try:
        ds = OfflineDataset.load(toy)
        batch = ds.as_replay_buffer(batch_size=8, generator=torch.Generator().manual_seed(0)).sample()
        assert batch["pixels"].shape[0] == 8
        ds.data["pixels"][0] = 255  # copy-on-write: stays in this process
        assert int(ds.data["pixels"][0].min()) == 255
    finally:
        for p in files:
            p.chmod(0o644)
    assert _tree(toy) == before


def test_a_missing_reward_file_is_one_line_naming_it(toy, capsys):
    (toy / "data" / "next" / "reward.memmap").unlink()
    assert main(["inspect", str(toy)]) == 1
    err = _one_line_error(capsys)
    assert "reward.memmap is missing" in err


# -- 6. checksums: inspect --verify, and resume redoes damaged chunks ---------------------
def test_inspect_verify_finds_a_changed_byte_that_the_size_check_cannot(toy, capsys):
    assert main(["inspect", str(toy), "--verify"]) == 0
    assert "every file's SHA-256 verified" in capsys.readouterr().out
    pixels = toy / "data" / "pixels.memmap"
    raw = bytearray(pixels.read_bytes())
    raw[100] ^= 0xFF
    pixels.write_bytes(bytes(raw))
    assert main(["inspect", str(toy)]) == 0  # sizes only, by default
    capsys.readouterr()
    assert main(["inspect", str(toy), "--verify"]) == 1
    assert "pixels.memmap has changed since it was written (SHA-256 mismatch)" in capsys.readouterr().err


GAMES = ["SpaceInvaders", "Phoenix"]
COLLECT = {"num_envs": 2, "chunk_frames": 100, "max_episode_frames": 120}  # several short segments per game


def _interrupted_collection(path: Path, crash_on_game) -> None:
    """Collect the first game, then die as the second starts."""
    crash_on_game("Phoenix")
    with pytest.raises(OSError, match="killed"):
        collect_atari(str(path), GAMES, 300, **COLLECT)
    crash_on_game(None)


@pytest.fixture(scope="module")
def reference_collection(tmp_path_factory):
    path = tmp_path_factory.mktemp("reference") / "d"
    collect_atari(str(path), GAMES, 300, **COLLECT)
    return OfflineDataset.load(path)


def _assert_same_data(a: OfflineDataset, b: OfflineDataset) -> None:
    keys = sorted(a.data.keys(True, True), key=str)
    assert keys == sorted(b.data.keys(True, True), key=str)
    for key in keys:
        assert torch.equal(a.data[key], b.data[key]), key
    assert a.num_episodes == b.num_episodes


@pytest.mark.parametrize("damage", ["file", "folder", "byte"])
def test_resume_redoes_a_damaged_or_missing_chunk_and_equals_the_uninterrupted_run(
    tmp_path, crash_on_game, reference_collection, damage
):
    path = tmp_path / "d"
    _interrupted_collection(path, crash_on_game)
    chunks = sorted((path / "chunks").glob("chunk_*"))
    assert len(chunks) >= 3
    victim = chunks[1]
    if damage == "file":
        (victim / "pixels.memmap").unlink()
    elif damage == "folder":
        shutil.rmtree(victim)
    else:
        raw = bytearray((victim / "pixels.memmap").read_bytes())
        raw[7] ^= 0x01
        (victim / "pixels.memmap").write_bytes(bytes(raw))
    if damage == "folder":
        collect_atari(str(path), GAMES, 300, resume=True, **COLLECT)
    else:
        with pytest.warns(UserWarning, match=rf"{victim.name} is damaged .* set aside"):
            collect_atari(str(path), GAMES, 300, resume=True, **COLLECT)
        assert (path / "damaged_chunks" / victim.name).exists()
    resumed = OfflineDataset.load(path)
    assert resumed.validate() == [] and resumed.verify() == []
    _assert_same_data(resumed, reference_collection)


def test_resume_with_other_collection_settings_is_refused(tmp_path, crash_on_game):
    path = tmp_path / "d"
    _interrupted_collection(path, crash_on_game)
    with pytest.raises(ValueError, match=r"was written with other settings \(seed was 0, now 1\)"):
        collect_atari(str(path), GAMES, 300, resume=True, seed=1, **COLLECT)


# -- 7. a full disk is a message, and nothing committed is lost -------------------------------
def _no_space(monkeypatch, free: int = 1 << 20):
    usage = shutil.disk_usage("/")
    monkeypatch.setattr(memmap_io.shutil, "disk_usage", lambda _: usage._replace(free=free))


def test_a_full_disk_before_writing_is_one_line_and_leaves_nothing(tmp_path, monkeypatch, capsys):
    _no_space(monkeypatch)
    assert main(["toy", str(tmp_path / "toy")]) == 1
    err = _one_line_error(capsys)
    assert "no space left on" in err and "needed" in err and "free 1 MB" in err and "run it again" in err
    assert not list((tmp_path / "toy").glob("**/*.memmap"))


def test_a_full_disk_mid_write_keeps_the_committed_chunks(tmp_path, monkeypatch):
    writer = OfflineDatasetWriter(tmp_path / "d", ["a"], chunk_frames=10)
    frames = torch.zeros(10, 1, 4, 4, dtype=torch.uint8)
    writer.add_episode(frames, torch.ones(10))  # one committed chunk
    committed = _tree(tmp_path / "d" / "chunks")

    def enospc(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(memmap_io.os, "posix_fallocate", enospc)
    with pytest.raises(NoSpaceError, match="nothing committed was lost"):
        writer.add_episode(frames, torch.ones(10))
    monkeypatch.undo()
    assert _tree(tmp_path / "d" / "chunks") == committed  # the temporary chunk is gone, the first intact
    del writer
    resumed = OfflineDatasetWriter(tmp_path / "d", ["a"], chunk_frames=10, resume=True)
    assert resumed.committed_frames_per_task() == [10]
    resumed.add_episode(frames, torch.ones(10))
    assert len(resumed.close()) == 20


def test_a_full_disk_at_a_checkpoint_keeps_the_previous_state(tmp_path, monkeypatch):
    path = tmp_path / "state.pt"
    save_state({"step": 1}, path)
    _no_space(monkeypatch)
    with pytest.raises(NoSpaceError, match="no space left on"):
        save_state({"step": 2, "big": torch.zeros(1 << 20)}, path)
    assert load_state(path) == {"step": 1} and not list(tmp_path.glob(".*tmp"))


# -- 8 (checkpoints). a corrupt trainer state never suggests weights_only=False ----------------
@pytest.mark.parametrize("content", ["garbage", "pickle"])
def test_a_corrupt_or_hostile_checkpoint_is_refused_without_unsafe_advice(tmp_path, content):
    path = tmp_path / "state.pt"
    marker = tmp_path / "marker"
    if content == "garbage":
        path.write_bytes(b"not a checkpoint" * 10)
    else:
        torch.save({"x": _Payload(str(marker))}, path)
    with pytest.raises(CheckpointError) as info:
        load_state(path)
    assert "weights_only=False" not in str(info.value) and "Delete this checkpoint folder" in str(info.value)
    assert not marker.exists()


# -- 3. run folders are never clobbered -----------------------------------------------------
def test_pretrain_refuses_a_folder_holding_other_files_and_leaves_them(toy, tmp_path, capsys):
    run = tmp_path / "mine"
    run.mkdir()
    (run / "notes.txt").write_text("my thesis")
    (run / "encoder").mkdir()
    (run / "encoder" / "weights.bin").write_bytes(b"precious")
    before = _tree(run)
    assert main(["pretrain", f"dataset={toy}", f"run_dir={run}", "steps=2"]) == 2
    err = _one_line_error(capsys)
    assert f"{run} holds other files (encoder, notes.txt), not a pretrain run" in err
    assert _tree(run) == before


def test_train_into_a_finished_run_is_refused_and_the_run_kept(tmp_path, capsys):
    run = tmp_path / "run"
    argv = ["train", "env=toy:2", "encoder=random", "ppo.total_frames=256", "eval_episodes=0", f"run_dir={run}"]
    assert main(argv) == 0
    before = _tree(run)
    capsys.readouterr()
    assert main(argv) == 2
    assert f"{run} holds a finished train run: use --resume (it returns at once) or a new run_dir." in _one_line_error(capsys)
    assert main([*argv[:-1], "ppo.total_frames=512", f"run_dir={run}"]) == 2
    assert _tree(run) == before
    assert main(["pretrain", f"run_dir={run}", "dataset=x", "--resume"]) == 2  # a train run is not a pretrain run
    assert "holds a train run, not a pretrain run" in capsys.readouterr().err
    assert _tree(run) == before


# -- 4. locks --------------------------------------------------------------------------------
def _hold_lock(folder: Path) -> subprocess.Popen:
    """Another process that takes ``folder``'s lock and sleeps."""
    code = (
        "import sys, time\nfrom vep_torchrl.locks import FolderLock\n"
        f"lock = FolderLock({str(folder)!r}).acquire()\nprint('locked', flush=True)\ntime.sleep(120)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "locked"
    return proc


def test_a_second_process_fails_at_once_naming_the_holder_and_a_killed_holder_is_taken_over(toy, tmp_path, capsys):
    run = tmp_path / "run"
    holder = _hold_lock(run)
    try:
        with pytest.raises(RunLockedError, match=rf"{run} is in use by process {holder.pid} on "):
            FolderLock(run).acquire()
        started = time.perf_counter()
        assert main(["pretrain", f"dataset={toy}", f"run_dir={run}", "steps=2"]) == 1
        assert f"is in use by process {holder.pid}" in _one_line_error(capsys)
        assert time.perf_counter() - started < 30
        assert not (run / "config.json").exists()
        with pytest.raises(RunLockedError, match=f"process {holder.pid}"):
            OfflineDatasetWriter(run, ["a"])  # a dataset being written is locked the same way
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert json.loads((run / LOCK_FILE).read_text())["pid"] == holder.pid  # the stale lock is still there ...
    assert main(["pretrain", f"dataset={toy}", f"run_dir={run}", "steps=2"]) == 0  # ... and taken over
    assert (run / "summary.json").exists()


def test_two_pretrain_processes_on_one_run_dir_do_not_mix(toy, tmp_path):
    run = tmp_path / "run"
    argv = [sys.executable, "-m", "vep_torchrl.cli", "pretrain", f"dataset={toy}", f"run_dir={run}", "steps=150", "batch_size=8"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen([*argv, f"seed={s}"], stderr=subprocess.PIPE, text=True, env=env) for s in (0, 1)]
    outcomes = [(p.wait(), p.stderr.read()) for p in procs]
    codes = sorted(code for code, _ in outcomes)
    assert codes == [0, 1] or codes == [0, 2], outcomes  # one ran; the other was locked out or found the finished run
    winner = next(s for s, (code, _) in zip((0, 1), outcomes, strict=True) if code == 0)
    config = json.loads((run / "config.json").read_text())["config"]
    encoder = json.loads((run / "encoder" / "config.json").read_text())
    assert config["seed"] == winner and encoder["training"]["seed"] == winner


# -- 5. vep experiment checks every step first ------------------------------------------------
def test_experiment_refuses_a_bad_step_key_before_collecting(tmp_path, capsys):
    run = tmp_path / "exp"
    assert main(["experiment", f"run_dir={run}", "pretrain.stepz=5"]) == 2
    err = _one_line_error(capsys)
    assert "pretrain (vep)" in err and "stepz" in err
    assert not (run / "data").exists() and not (run / "experiment.json").exists()
    assert main(["experiment", f"run_dir={run}", "collect.frames_per_gaem=5"]) == 2
    assert "collect: unknown setting(s) ['frames_per_gaem']" in _one_line_error(capsys)


def test_a_change_to_a_step_that_has_not_begun_is_not_a_changed_config(tmp_path):
    root = tmp_path / "exp"
    root.mkdir()
    first = ExperimentConfig.from_dict({**ExperimentConfig().to_dict(), "run_dir": str(root)})
    (root / "experiment.json").write_text(json.dumps({"config": first.to_dict()}))
    (root / "data").mkdir()  # collection began; pretraining did not
    changed = ExperimentConfig.from_dict({**first.to_dict(), "pretrain": {"steps": 5}})
    _check_unchanged(root, changed)
    (root / "pretrain" / "vep").mkdir(parents=True)
    (root / "pretrain" / "vep" / "config.json").write_text("{}")
    with pytest.raises(ValueError, match=r"pretrain was .* and those steps have begun"):
        _check_unchanged(root, changed)
    with pytest.raises(ValueError, match=r"collect was \{\}"):
        _check_unchanged(root, ExperimentConfig.from_dict({**first.to_dict(), "collect": {"seed": 3}}))


def _as_legacy(chunk: Path) -> None:
    """Make ``chunk`` look written by the vep-torchrl before manifests and segment keys."""
    info = json.loads((chunk / "chunk.json").read_text())
    for key in ("key", "extra_metadata", "task_frames"):
        info.pop(key, None)
    (chunk / "chunk.json").write_text(json.dumps(info))
    (chunk / "manifest.json").unlink()


def test_a_chunk_from_before_manifests_is_kept_on_resume_and_counted(tmp_path):
    writer = OfflineDatasetWriter(tmp_path / "d", ["a"], chunk_frames=10)
    writer.add_episode(torch.zeros(10, 1, 4, 4, dtype=torch.uint8), torch.ones(10))
    del writer
    (chunk,) = (tmp_path / "d" / "chunks").glob("chunk_*")
    _as_legacy(chunk)
    resumed = OfflineDatasetWriter(tmp_path / "d", ["a"], chunk_frames=10, resume=True)
    assert resumed.committed_frames_per_task() == [10] and chunk.exists()  # not set aside as damaged
    assert len(resumed.close()) == 10


def test_a_collection_begun_before_segment_keys_is_refused_not_mixed(tmp_path, crash_on_game):
    path = tmp_path / "d"
    _interrupted_collection(path, crash_on_game)
    for chunk in (path / "chunks").glob("chunk_*"):
        _as_legacy(chunk)
    before = _tree(path / "chunks")
    with pytest.raises(ValueError, match=r"begun by an older vep-torchrl .* collect into a new folder"):
        collect_atari(str(path), GAMES, 300, resume=True, **COLLECT)
    assert _tree(path / "chunks") == before
