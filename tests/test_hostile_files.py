"""Files a hostile re-test put where vep-torchrl writes or reads: each test reproduces one
way a user's files were overwritten, a reader blocked on a named pipe or blew up on a huge
or deeply nested file, or a message was a raw errno, and checks the safe behaviour now."""

import contextlib
import gzip
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from vep_torchrl import OfflineDataset, OfflineDatasetWriter, make_toy_dataset
from vep_torchrl.cli import main
from vep_torchrl.config import _parse
from vep_torchrl.files import BadFileError, read_json, read_text_bounded
from vep_torchrl.locks import LOCK_FILE
from vep_torchrl.runs import check_run_dir

TIMEOUT = 30  # seconds a reader may take on a hostile file before it counts as blocked


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("hostile") / "toy"
    make_toy_dataset(2, 3, track=4, max_steps=10, seed=0, path=path).add_values(0.9)
    return path


def _copy(toy: Path, tmp_path: Path, name: str = "ds") -> Path:
    shutil.copytree(toy, tmp_path / name)
    return tmp_path / name


def _snapshot(folder: Path) -> dict[str, bytes | str]:
    """Every entry under ``folder`` (hidden ones too), with its bytes or link target."""
    out = {}
    for p in sorted(folder.rglob("*")):
        key = str(p.relative_to(folder))
        out[key] = f"-> {os.readlink(p)}" if p.is_symlink() else p.read_bytes() if p.is_file() else "<dir>"
    return out


def _user_folder(tmp_path: Path, name: str = "u", **files: str) -> Path:
    folder = tmp_path / name
    folder.mkdir()
    for file, text in (files or {"notes.txt": "precious"}).items():
        (folder / file).write_text(text)
    return folder


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and "Traceback" not in err, err
    return err


def _within(fn, fifos=(), seconds: float = TIMEOUT):
    """``fn()``'s result (or the exception it raised), failing the test when it does not
    return in ``seconds``: a reader blocked on one of ``fifos`` is then freed by opening
    the pipe for writing, so that the test run goes on."""
    box = {}

    def run():
        try:
            box["result"] = fn()
        except BaseException as err:  # handed to the test
            box["error"] = err

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(seconds)
    if thread.is_alive():
        for fifo in fifos:
            with contextlib.suppress(OSError):
                os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        thread.join(5)
        pytest.fail(f"blocked for more than {seconds} s on {[str(f) for f in fifos]}")
    if "error" in box:
        return box["error"]
    return box["result"]


# -- 1. a dataset folder is owned like a run folder ------------------------------------


def test_collect_refuses_a_folder_of_user_files_and_leaves_it_as_it_was(tmp_path, capsys):
    user = _user_folder(tmp_path, **{"collect_summary.json": "precious"})
    before = _snapshot(user)
    assert main(["collect", str(user), "--games", "SpaceInvaders", "--frames", "200", "--envs", "1"]) == 2
    err = _one_error_line(capsys)
    assert "collect_summary.json" in err and "not a vep-torchrl dataset" in err
    assert _snapshot(user) == before  # not a byte, not a lock file


def test_collect_through_a_link_never_writes_into_the_folder_it_leads_to(tmp_path, capsys):
    home = _user_folder(tmp_path, "home", **{"notes.txt": "precious", "thesis.tex": "chapter 1"})
    before = _snapshot(home)
    (tmp_path / "link").symlink_to(home)
    assert main(["collect", str(tmp_path / "link"), "--games", "SpaceInvaders", "--frames", "200", "--envs", "1"]) == 2
    err = _one_error_line(capsys)
    assert "notes.txt" in err and "thesis.tex" in err
    assert _snapshot(home) == before
    for name in ("metadata.json", "data", "values", "collect_summary.json", "chunks", LOCK_FILE):
        assert not (home / name).exists()


def test_a_link_to_a_new_folder_is_followed_and_the_dataset_written_there(tmp_path):
    (tmp_path / "link").symlink_to(tmp_path / "real")
    ds = make_toy_dataset(1, 2, track=4, max_steps=10, size=16, path=tmp_path / "link")
    assert ds.path == tmp_path / "real" and (tmp_path / "real" / "metadata.json").exists()


def test_toy_refuses_a_folder_of_user_files(tmp_path, capsys):
    user = _user_folder(tmp_path)
    before = _snapshot(user)
    assert main(["toy", str(user), "--episodes", "2"]) == 2
    assert "other files (notes.txt)" in _one_error_line(capsys)
    assert _snapshot(user) == before


def _minari_like(root: Path) -> Path:
    td = TensorDict({"observation": torch.randint(0, 256, (6, 8, 8, 3), dtype=torch.uint8),
                     "next": {"reward": torch.tensor([[0.0], [1.0], [0.0], [0.0], [0.0], [1.0]]),
                              "done": torch.tensor([[False], [True], [False], [False], [False], [True]])}}, batch_size=[6])
    td.memmap(root / "src-v0")
    return root / "src-v0"


def _dqn_logs(root: Path) -> Path:
    logs = root / "replay_logs"
    logs.mkdir()
    arrays = {"observation": np.random.default_rng(0).integers(1, 256, (6, 8, 8), dtype=np.uint8),
              "reward": np.array([0, 0, 1, 0, 0, 2], dtype=np.float32), "terminal": np.array([0, 0, 1, 0, 0, 1], dtype=np.uint8)}
    for name, array in arrays.items():
        with gzip.open(logs / f"$store$_{name}_ckpt.0.gz", "wb") as f:
            np.save(f, array)
    return logs


@pytest.mark.parametrize("importer", ["torchrl", "dqn-replay"])
def test_every_importer_refuses_a_folder_of_user_files(tmp_path, capsys, importer):
    source = _minari_like(tmp_path) if importer == "torchrl" else _dqn_logs(tmp_path)
    user = _user_folder(tmp_path)
    before = _snapshot(user)
    assert main(["import", importer, str(source), str(user), "--task", "T"]) == 2
    assert "other files (notes.txt)" in _one_error_line(capsys)
    assert _snapshot(user) == before


@pytest.mark.parametrize("array", ["observation", "reward", "terminal"])
def test_the_dqn_importer_refuses_a_named_pipe_for_an_array_at_once_leaving_nothing(tmp_path, capsys, array):
    logs = _dqn_logs(tmp_path)
    fifo = logs / f"$store$_{array}_ckpt.0.gz"
    fifo.unlink()
    os.mkfifo(fifo)
    out = tmp_path / "out"
    assert _within(lambda: main(["import", "dqn-replay", str(logs), str(out), "--task", "T"]), fifos=[fifo]) == 2
    err = _one_error_line(capsys)
    assert f"{fifo} is a named pipe (FIFO), not a regular file" in err, err
    assert not out.exists()


@pytest.mark.parametrize("writer", ["OfflineDatasetWriter", "save", "concat", "from_episodes"])
def test_every_dataset_writer_refuses_a_folder_of_user_files(tmp_path, toy, writer):
    user = _user_folder(tmp_path, **{"notes.txt": "precious", "values": "not a folder"})
    before = _snapshot(user)
    ds = OfflineDataset.load(toy)
    episode = {"pixels": torch.zeros(3, 1, 8, 8, dtype=torch.uint8), "reward": torch.tensor([0.0, 0.0, 1.0])}
    write = {"OfflineDatasetWriter": lambda: OfflineDatasetWriter(user, ["a"]),
             "save": lambda: ds.save(user),
             "concat": lambda: OfflineDataset.concat([ds, ds], path=user),
             "from_episodes": lambda: OfflineDataset.from_episodes([episode], path=user)}[writer]
    with pytest.raises(FileExistsError, match=r"other files \(notes.txt\), not a vep-torchrl dataset"):
        write()
    assert _snapshot(user) == before


def test_resume_refuses_a_dataset_with_user_files_beside_it(tmp_path, toy, capsys):
    path = _copy(toy, tmp_path)
    (path / "notes.txt").write_text("precious")
    before = _snapshot(path)
    with pytest.raises(FileExistsError, match=r"other files \(notes.txt\)"):
        OfflineDatasetWriter(path, ["toy_0", "toy_1"], resume=True)
    assert main(["toy", str(path), "--tasks", "2", "--episodes", "3"]) == 2
    assert "notes.txt" in _one_error_line(capsys)
    assert _snapshot(path) == before


def test_a_lock_file_that_is_a_link_is_never_written_through(tmp_path):
    precious = tmp_path / "precious.txt"
    precious.write_text("years of work")
    folder = tmp_path / "ds"
    folder.mkdir()
    (folder / LOCK_FILE).symlink_to(precious)
    with pytest.raises(FileExistsError, match=r"\.lock is a symbolic link"):
        OfflineDatasetWriter(folder, ["a"])
    assert precious.read_text() == "years of work"
    assert [p.name for p in folder.iterdir()] == [LOCK_FILE]


def test_a_dataset_folder_whose_parts_are_links_out_is_refused_on_resume(tmp_path):
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "mine.txt").write_text("precious")
    folder = tmp_path / "ds"
    writer = OfflineDatasetWriter(folder, ["a"], chunk_frames=2)
    writer.add_episode(torch.zeros(2, 1, 8, 8, dtype=torch.uint8), torch.tensor([0.0, 1.0]))
    writer.flush()
    writer._lock.release()
    (folder / "damaged_chunks").symlink_to(outside)  # where a damaged chunk would be moved
    with pytest.raises(FileExistsError, match="symbolic link"):
        OfflineDatasetWriter(folder, ["a"], resume=True)
    assert sorted(p.name for p in outside.iterdir()) == ["mine.txt"]


# -- 2. readers never block or explode -------------------------------------------------


@pytest.mark.parametrize("where", ["metadata.json", "data/meta.json", "values/config.json", "values/manifest.json",
                                   "data/manifest.json"])
def test_a_named_pipe_in_a_dataset_is_refused_at_once_naming_it(tmp_path, toy, where):
    path = _copy(toy, tmp_path)
    (path / where).unlink()
    os.mkfifo(path / where)
    err = _within(lambda: OfflineDataset.load(path), fifos=[path / where])
    assert isinstance(err, (ValueError, RuntimeError)), err
    assert str(path / where) in str(err) and "named pipe" in str(err)


def test_inspect_pretrain_and_the_unseen_probe_never_block_on_a_named_pipe(tmp_path, toy, capsys):
    path = _copy(toy, tmp_path)
    fifo = path / "values" / "config.json"
    fifo.unlink()
    os.mkfifo(fifo)
    run = tmp_path / "run"
    for argv in (["inspect", str(path)],
                 ["pretrain", f"dataset={path}", f"run_dir={run}", "steps=2", "batch_size=8", "device=cpu", "threads=1"],
                 ["pretrain", f"dataset={toy}", f"run_dir={run}", "steps=2", "batch_size=8", "device=cpu", "threads=1",
                  "probe.every=1", f"probe.unseen={path}"]):
        assert _within(lambda argv=argv: main(argv), fifos=[fifo]) == 1
        err = _one_error_line(capsys)
        assert f"{fifo} is a named pipe (FIFO)" in err, err
        assert not run.exists()


@pytest.mark.parametrize("command", ["pretrain", "train", "experiment"])
def test_a_named_pipe_as_the_config_file_is_refused_at_once_as_a_pipe(tmp_path, capsys, command):
    fifo = tmp_path / "config.yaml"
    os.mkfifo(fifo)
    assert _within(lambda: main([command, "--config", str(fifo)]), fifos=[fifo]) == 2
    err = _one_error_line(capsys)
    assert f"{fifo} is a named pipe (FIFO), not a regular file" in err and "does not exist" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.yaml"]  # nothing made beside it


def test_a_huge_metadata_file_is_refused_before_it_is_read(tmp_path, toy):
    path = _copy(toy, tmp_path)
    with open(path / "metadata.json", "r+b") as f:
        f.truncate(100 << 20)  # sparse: 100 MiB of nothing
    with pytest.raises(ValueError, match=r"metadata.json is 100.0 MiB, more than the 64.0 MiB a dataset metadata may take"):
        OfflineDataset.load(path)


@pytest.mark.parametrize("depth", [100_000, 500])
def test_deeply_nested_json_is_refused_naming_the_file(tmp_path, toy, depth):
    path = _copy(toy, tmp_path)
    (path / "metadata.json").write_text("[" * depth + "]" * depth)
    with pytest.raises(ValueError, match=r"metadata.json nests (too deeply|deeper than 100 levels)"):
        OfflineDataset.load(path)


def test_a_run_folder_with_a_hostile_config_is_judged_without_blocking_or_recursing(tmp_path):
    fifo_run, deep_run = tmp_path / "fifo", tmp_path / "deep"
    fifo_run.mkdir()
    os.mkfifo(fifo_run / "config.json")
    deep_run.mkdir()
    (deep_run / "config.json").write_text("[" * 100_000 + "]" * 100_000)
    for run in (fifo_run, deep_run):
        err = _within(lambda run=run: check_run_dir(run, "pretrain", resume=False), fifos=[run / "config.json"])
        assert isinstance(err, FileExistsError) and "other files (config.json)" in str(err), err


def test_a_lock_file_that_is_a_named_pipe_never_blocks(tmp_path):
    folder = tmp_path / "ds"
    folder.mkdir()
    os.mkfifo(folder / LOCK_FILE)
    err = _within(lambda: OfflineDatasetWriter(folder, ["a"]), fifos=[folder / LOCK_FILE])
    assert isinstance(err, FileExistsError) and ".lock is a named pipe (FIFO)" in str(err), err


@pytest.mark.parametrize("kind", ["fifo", "folder", "device", "not utf-8", "invalid"])
def test_the_one_reader_names_the_file_and_what_it_is(tmp_path, kind):
    file = tmp_path / "x.json"
    if kind == "fifo":
        os.mkfifo(file)
    elif kind == "folder":
        file.mkdir()
    elif kind == "device":
        file = Path(os.devnull)
    else:
        file.write_bytes(b"\xff\xfe{" if kind == "not utf-8" else b"{nope")
    expected = {"fifo": "is a named pipe (FIFO)", "folder": "is a folder", "device": "is a character device",
                "not utf-8": "is not UTF-8 text", "invalid": "is not valid JSON"}[kind]
    err = _within(lambda: read_json(file, what="sampler state"), fifos=[file] if kind == "fifo" else ())
    assert isinstance(err, BadFileError) and isinstance(err, ValueError), err
    assert str(err).startswith(str(file)) and expected in str(err)
    if kind != "device":
        with pytest.raises(BadFileError, match="more than the 4 bytes"):
            (tmp_path / "big.txt").write_text("12345")
            read_text_bounded(tmp_path / "big.txt", max_bytes=4)


# -- 3. the small ones -----------------------------------------------------------------


def test_a_closed_pipe_ends_quietly_with_the_status_of_the_work(toy):
    proc = subprocess.Popen([sys.executable, "-m", "vep_torchrl.cli", "inspect", str(toy)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env={**os.environ, "OMP_NUM_THREADS": "1"})
    proc.stdout.close()  # `vep inspect D | true`: the reader is gone before the first line
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 0, err
    assert "Errno 32" not in err and "Broken pipe" not in err and "Traceback" not in err, err


def test_inspect_of_a_file_or_a_named_pipe_says_it_wants_a_dataset_folder(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    os.mkfifo(tmp_path / "pipe")
    for name, kind in (("file", "a regular file"), ("pipe", "a named pipe (FIFO)")):
        assert _within(lambda name=name: main(["inspect", str(tmp_path / name)]), fifos=[tmp_path / "pipe"]) == 2
        err = _one_error_line(capsys)
        assert f"{tmp_path / name} is {kind}, not a dataset folder" in err and "Errno" not in err, err


def test_the_unseen_probe_refuses_the_pretraining_dataset_itself_or_a_copy(tmp_path, toy, capsys):
    copy = _copy(toy, tmp_path, "copy")
    for unseen, how in ((toy, "is the pretraining dataset itself"), (copy, "holds the pretraining dataset's frames")):
        run = tmp_path / f"run_{unseen.name}"
        argv = ["pretrain", f"dataset={toy}", f"run_dir={run}", "steps=2", "batch_size=8", "device=cpu", "threads=1",
                "probe.every=1", f"probe.unseen={unseen}"]
        assert main(argv) == 2
        err = _one_error_line(capsys)
        assert f"probe.unseen {unseen} {how}" in err, err
        assert not run.exists()


def test_the_yaml_bound_tells_a_big_plain_file_from_an_alias_bomb():
    plain = "".join(f"x{i:x}: 0\n" for i in range(85_000))  # 85,000 keys, no alias
    assert len(plain.encode()) < 1 << 20  # under the file bound: the value count refuses it
    with pytest.raises(ValueError, match="more than 100,000 values written out") as caught:
        _parse(plain, source="big.yaml")
    assert "alias" not in str(caught.value)
    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [*{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}]\n" for p, c in zip("abcdefgh", "bcdefghi", strict=True))
    with pytest.raises(ValueError, match=r"its aliases \(\*name\) expand to more than 100,000 values"):
        _parse(bomb, source="bomb.yaml")
