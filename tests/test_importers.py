"""Importers of published offline datasets, run on small fakes written in their real layouts.

Every expectation is computed here from the arrays the test wrote (flags, episode ids, steps,
values by plain Python loops), never taken from the package.
"""

from __future__ import annotations

import functools
import gzip
import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from vep_torchrl.cli import main
from vep_torchrl.data import (
    OfflineDataset,
    import_d4rl_atari,
    import_dqn_replay,
    import_torchrl_dataset,
)
from vep_torchrl.data.importers import dqn_replay as dqn_replay_module

H, W = 8, 8
PAD = 3  # Dopamine's stack_size - 1


# -- writers of the source formats -------------------------------------------------------
def save_gz(path: Path, arr: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(path, "wb") as f:
        np.save(f, arr)


def random_frames(rng: np.random.Generator, n: int) -> np.ndarray:
    """Frames with no all-black row (values 1..255), so none looks like padding."""
    return rng.integers(1, 256, size=(n, H, W), dtype=np.uint8)


def make_checkpoint(rng, n: int, terminal_rows, reward_rows=(), reward_dtype=np.float32):
    terminal = np.zeros(n, dtype=np.uint8)
    terminal[list(terminal_rows)] = 1
    reward = np.zeros(n, dtype=reward_dtype)
    for i in reward_rows:
        reward[i] = rng.integers(1, 4)
    return {"observation": random_frames(rng, n), "reward": reward, "terminal": terminal,
            "action": rng.integers(0, 6, size=n).astype(np.int32)}


def write_d4rl(folder: Path, arrays: dict) -> None:
    for name in ("observation", "action", "reward", "terminal"):
        save_gz(folder / f"{name}.gz", arrays[name])


def write_store(folder: Path, ckpt: int, arrays: dict) -> None:
    for name in ("observation", "action", "reward", "terminal"):
        save_gz(folder / f"$store$_{name}_ckpt.{ckpt}.gz", arrays[name])


def expected_flags(terminal: np.ndarray):
    """(terminated, truncated) of one file: a file's last row ends an episode."""
    term = terminal.astype(bool).copy()
    trunc = np.zeros_like(term)
    if not term[-1]:
        trunc[-1] = True
    return term, trunc


def expected_episodes(done) -> tuple[list[int], list[int]]:
    """Episode ids numbered from 0 and steps from 0, by a plain loop over done flags."""
    episodes, steps, ep, step = [], [], 0, 0
    for d in done:
        episodes.append(ep)
        steps.append(step)
        if d:
            ep, step = ep + 1, 0
        else:
            step += 1
    return episodes, steps


def loop_mc_values(reward, done, gamma):
    """Eq. 3 with binarised rewards, one frame at a time, backwards."""
    out, g = [0.0] * len(reward), 0.0
    for t in range(len(reward) - 1, -1, -1):
        if done[t]:
            g = 0.0
        g = (1.0 if reward[t] > 0 else 0.0) + gamma * g
        out[t] = g
    return out


def assert_frames(ds: OfflineDataset, obs: np.ndarray, reward, term, trunc) -> None:
    """Pixels, rewards, flags, episode ids and steps equal the independent expectations."""
    n = obs.shape[0]
    assert len(ds) == n
    px = ds.data.get("pixels")
    assert px.dtype == torch.uint8
    assert tuple(px.shape) == (n, 1, *obs.shape[1:])
    assert torch.equal(px[:, 0], torch.from_numpy(obs))
    got_reward = ds.data.get(("next", "reward"))
    assert tuple(got_reward.shape) == (n, 1)
    assert torch.equal(got_reward.reshape(-1), torch.as_tensor(np.asarray(reward, dtype=np.float32)))
    term = np.asarray(term, dtype=bool)
    trunc = np.asarray(trunc, dtype=bool)
    assert ds.data.get(("next", "terminated")).reshape(-1).tolist() == term.tolist()
    assert ds.data.get(("next", "truncated")).reshape(-1).tolist() == trunc.tolist()
    done = term | trunc
    assert ds.data.get(("next", "done")).reshape(-1).tolist() == done.tolist()
    episodes, steps = expected_episodes(done)
    assert ds.data.get("episode").tolist() == episodes
    assert ds.data.get("step").tolist() == steps
    assert ds.num_episodes == episodes[-1] + 1
    assert ds.metadata.num_frames == n


# -- d4rl-atari ---------------------------------------------------------------------------
@pytest.fixture
def d4rl_root(tmp_path):
    """ROOT/Pong/[run]/[epoch]/ for runs 1, 2 and epochs 1, 10; returns (root, arrays)."""
    rng = np.random.default_rng(0)
    root = tmp_path / "d4rl"
    arrays = {
        # ends with a terminal row: nothing truncated
        (1, 1): make_checkpoint(rng, 20, terminal_rows=[6, 13, 19], reward_rows=[3, 12, 18]),
        # the file cuts its last episode: the last row becomes truncated
        (1, 10): make_checkpoint(rng, 17, terminal_rows=[4, 9], reward_rows=[2, 8, 15], reward_dtype=np.int32),
        # no terminal at all: one truncated episode
        (2, 1): make_checkpoint(rng, 11, terminal_rows=[], reward_rows=[5]),
        (2, 10): make_checkpoint(rng, 14, terminal_rows=[0, 7], reward_rows=[0, 7, 11]),
    }
    for (run, epoch), a in arrays.items():
        write_d4rl(root / "Pong" / str(run) / str(epoch), a)
    # not numbered: ignored by the folder scan
    (root / "Pong" / "notes").mkdir()
    (root / "Pong" / "1" / "README").mkdir()
    return root, arrays


def expected_concat(arrays, keys):
    obs = np.concatenate([arrays[k]["observation"] for k in keys])
    reward = np.concatenate([arrays[k]["reward"].astype(np.float32) for k in keys])
    flags = [expected_flags(arrays[k]["terminal"]) for k in keys]
    term = np.concatenate([f[0] for f in flags])
    trunc = np.concatenate([f[1] for f in flags])
    return obs, reward, term, trunc


def test_d4rl_atari_import_matches_written_arrays(d4rl_root, tmp_path):
    root, arrays = d4rl_root
    out = tmp_path / "pong_mixed"
    ds = import_d4rl_atari(root, "Pong", out, epochs=[1])
    keys = [(1, 1), (2, 1)]  # runs in numeric order
    obs, reward, term, trunc = expected_concat(arrays, keys)
    assert_frames(ds, obs, reward, term, trunc)
    # the file boundary cuts run 2's only episode; run 1's file ends on a terminal row
    assert not trunc[19] and term[19] and trunc[-1]
    assert ds.validate() == []
    assert ds.task_names == ["Pong"]
    assert ds.metadata.frame_shape == (1, H, W)
    info = ds.metadata.tasks[0]
    assert info.notes["runs"] == [1, 2]
    assert info.notes["epochs"] == [1, 1]
    assert ds.metadata.extra["frames_read"] == len(obs)
    assert ds.metadata.extra["padding_frames_dropped"] == 0
    # actions are not imported
    assert "action" not in set(ds.data.keys())


def test_d4rl_atari_reload_is_memory_mapped(d4rl_root, tmp_path):
    root, arrays = d4rl_root
    out = tmp_path / "pong"
    imported = import_d4rl_atari(root, "Pong", out)
    ds = OfflineDataset.load(out)
    assert type(ds.data.get("pixels")).__name__ == "MemoryMappedTensor"
    assert ds.path == out
    keys = [(1, 1), (1, 10), (2, 1), (2, 10)]  # all runs, all epochs, numeric order
    assert_frames(ds, *expected_concat(arrays, keys))
    assert ds.validate() == []
    for key in imported.data.keys(include_nested=True, leaves_only=True):
        assert torch.equal(imported.data.get(key), ds.data.get(key)), key


@pytest.mark.parametrize(
    ("runs", "epochs", "keys"),
    [
        ([2], [10], [(2, 10)]),
        ([1], None, [(1, 1), (1, 10)]),
        (None, [10], [(1, 10), (2, 10)]),
        ([2, 1], [10, 1], [(1, 1), (1, 10), (2, 1), (2, 10)]),
    ],
)
def test_d4rl_atari_runs_and_epochs_selection(d4rl_root, tmp_path, runs, epochs, keys):
    root, arrays = d4rl_root
    ds = import_d4rl_atari(root, "Pong", tmp_path / "sel", runs=runs, epochs=epochs)
    assert_frames(ds, *expected_concat(arrays, keys))
    assert ds.metadata.tasks[0].notes["runs"] == [k[0] for k in keys]
    assert ds.metadata.tasks[0].notes["epochs"] == [k[1] for k in keys]


def write_streaming_source(folder: Path) -> None:
    rng = np.random.default_rng(1)
    for ckpt, (n, terms) in enumerate([(30, [8, 20]), (26, [12])]):
        a = make_checkpoint(rng, n, terminal_rows=terms, reward_rows=list(terms))
        for t in terms:
            a["observation"][t + 1 : t + 1 + PAD] = 0
        write_store(folder, ckpt, a)


@pytest.mark.parametrize("block_frames", [1, 2, 3, 5, 7])
def test_streaming_blocks_give_identical_dataset(tmp_path, block_frames):
    """Blocks smaller than an episode and than the file, with padding to drop across blocks."""
    folder = tmp_path / "replay_logs"
    write_streaming_source(folder)
    small = import_dqn_replay([folder], tmp_path / "small", task="T", block_frames=block_frames)
    large = import_dqn_replay([folder], tmp_path / "large", task="T", block_frames=100_000)
    assert len(small) == len(large) == 30 + 26 - 3 * PAD
    keys = set(large.data.keys(include_nested=True, leaves_only=True))
    assert set(small.data.keys(include_nested=True, leaves_only=True)) == keys
    for key in keys:
        assert torch.equal(small.data.get(key), large.data.get(key)), key
    assert small.num_episodes == large.num_episodes
    assert small.metadata.extra == large.metadata.extra
    assert small.validate() == []


def test_streaming_import_writes_metadata(tmp_path):
    folder = tmp_path / "replay_logs"
    write_streaming_source(folder)
    ds = import_dqn_replay([folder], tmp_path / "small", task="T", block_frames=5)
    assert ds.metadata.extra["frames_read"] == 56


# -- DQN Replay ($store$ names, padding) ---------------------------------------------------
def padded_checkpoint(rng, n, terminal_rows, reward_rows):
    """A checkpoint with Dopamine's 3 all-zero rows after each terminal; returns (arrays, pad rows)."""
    a = make_checkpoint(rng, n, terminal_rows=terminal_rows, reward_rows=reward_rows)
    pad_rows = [t + k for t in terminal_rows for k in range(1, PAD + 1) if t + k < n]
    for i in pad_rows:
        a["observation"][i] = 0
        a["reward"][i] = 0
        a["terminal"][i] = 0
        a["action"][i] = 0
    return a, pad_rows


@pytest.fixture
def store_folder(tmp_path):
    rng = np.random.default_rng(2)
    folder = tmp_path / "Breakout" / "1" / "replay_logs"
    ckpts = {}
    # checkpoint 0: black, unrewarded frames in mid-episode (row 14) and right after the
    # padding (row 23, the first real frame of an episode): both must be kept
    a0, pad0 = padded_checkpoint(rng, 30, terminal_rows=[5, 19], reward_rows=[4, 10, 19])
    assert pad0 == [6, 7, 8, 20, 21, 22]
    a0["observation"][[14, 23]] = 0
    a0["reward"][[14, 23]] = 0
    ckpts[0] = (a0, pad0)
    # checkpoint 1: its last episode terminates 4 rows before the end, then 3 padding rows
    a1, pad1 = padded_checkpoint(rng, 21, terminal_rows=[9, 17], reward_rows=[3, 17])
    assert pad1[-1] == 20
    ckpts[1] = (a1, pad1)
    for ckpt, (a, _) in ckpts.items():
        write_store(folder, ckpt, a)
    return folder, ckpts


def test_dqn_replay_drops_only_padding_rows(store_folder, tmp_path):
    folder, ckpts = store_folder
    ds = import_dqn_replay([folder], tmp_path / "out", task="Breakout")
    obs, reward, term, trunc = [], [], [], []
    for ckpt in (0, 1):
        a, pad = ckpts[ckpt]
        keep = np.ones(len(a["reward"]), dtype=bool)
        keep[pad] = False
        t, tr = expected_flags(a["terminal"])
        obs.append(a["observation"][keep])
        reward.append(a["reward"][keep])
        term.append(t[keep])
        trunc.append(tr[keep])
    obs, reward = np.concatenate(obs), np.concatenate(reward)
    term, trunc = np.concatenate(term), np.concatenate(trunc)
    # checkpoint 1 ends on padding: after dropping it the file ends on its terminal row
    assert term[-1] and not trunc[-1]
    assert_frames(ds, obs, reward, term, trunc)
    # the black frames that are not padding stay
    black = (obs.reshape(len(obs), -1).max(axis=1) == 0).sum()
    assert black == 2
    n_pad = sum(len(p) for _, p in ckpts.values())
    assert ds.metadata.extra["padding_frames_dropped"] == n_pad
    assert ds.metadata.extra["frames_read"] == len(obs) + n_pad
    assert ds.task_names == ["Breakout"]
    assert ds.validate() == []


def test_dqn_replay_keeps_padding_when_asked(store_folder, tmp_path):
    folder, ckpts = store_folder
    ds = import_dqn_replay([folder], tmp_path / "out", task="Breakout", drop_padding=False)
    arrays = [ckpts[0][0], ckpts[1][0]]
    flags = [expected_flags(a["terminal"]) for a in arrays]
    obs = np.concatenate([a["observation"] for a in arrays])
    reward = np.concatenate([a["reward"] for a in arrays])
    term = np.concatenate([f[0] for f in flags])
    trunc = np.concatenate([f[1] for f in flags])
    assert trunc[-1]  # the trailing padding rows form a cut episode
    assert_frames(ds, obs, reward, term, trunc)
    assert ds.metadata.extra["padding_frames_dropped"] == 0
    assert ds.validate() == []


@pytest.mark.parametrize("ckpt", [0, 1])
def test_dqn_replay_checkpoint_selection(store_folder, tmp_path, ckpt):
    folder, ckpts = store_folder
    ds = import_dqn_replay([folder], tmp_path / "out", task="B", checkpoints=[ckpt], drop_padding=False)
    a = ckpts[ckpt][0]
    assert_frames(ds, a["observation"], a["reward"], *expected_flags(a["terminal"]))
    assert ds.metadata.tasks[0].notes["files"] == [str(folder / f"$store$_observation_ckpt.{ckpt}.gz")]


def test_dqn_replay_checkpoint_selection_of_absent_number(store_folder, tmp_path):
    folder, _ = store_folder
    with pytest.raises(FileNotFoundError, match=r"none of the checkpoints \[7\]"):
        import_dqn_replay([folder], tmp_path / "out", task="B", checkpoints=[7])
    assert not (tmp_path / "out").exists()


def test_dqn_replay_metadata_counts_do_not_depend_on_progress_bar(store_folder, tmp_path, monkeypatch):
    from tqdm.auto import tqdm

    folder, ckpts = store_folder
    monkeypatch.setattr(dqn_replay_module, "tqdm", functools.partial(tqdm, disable=True))
    ds = import_dqn_replay([folder], tmp_path / "out", task="B")
    n_pad = sum(len(p) for _, p in ckpts.values())
    assert ds.metadata.extra["padding_frames_dropped"] == n_pad
    assert ds.metadata.extra["frames_read"] == len(ds) + n_pad


# -- errors ----------------------------------------------------------------------------------
def one_checkpoint(folder: Path, n=10, **overrides) -> dict:
    a = make_checkpoint(np.random.default_rng(3), n, terminal_rows=[4], reward_rows=[4])
    a.update(overrides)
    write_d4rl(folder, a)
    return a


def assert_no_finished_dataset(path: Path) -> None:
    assert not (path / "metadata.json").exists()
    assert not (path / "data").exists()
    with pytest.raises((FileNotFoundError, ValueError)):
        OfflineDataset.load(path)


def test_error_folder_without_checkpoints(tmp_path):
    empty = tmp_path / "replay_logs"
    empty.mkdir()
    (empty / "$store$_observation_ckpt.x.gz").write_bytes(b"")  # not a checkpoint name
    with pytest.raises(FileNotFoundError, match="holds no replay checkpoint"):
        import_dqn_replay([empty], tmp_path / "out", task="T")
    assert not (tmp_path / "out").exists()


def test_error_store_checkpoint_missing_a_file(tmp_path):
    folder = tmp_path / "replay_logs"
    a = make_checkpoint(np.random.default_rng(4), 6, terminal_rows=[5])
    write_store(folder, 3, a)
    (folder / "$store$_terminal_ckpt.3.gz").unlink()
    with pytest.raises(FileNotFoundError, match=r"checkpoint 3 .* lacks \['terminal'\]"):
        import_dqn_replay([folder], tmp_path / "out", task="T")


def test_error_missing_game_folder(d4rl_root, tmp_path):
    root, _ = d4rl_root
    with pytest.raises(FileNotFoundError, match=r"no folder .*Breakout.*holds \['Pong'\]"):
        import_d4rl_atari(root, "Breakout", tmp_path / "out")
    with pytest.raises(FileNotFoundError, match="match runs=None, epochs=\\[50\\]"):
        import_d4rl_atari(root, "Pong", tmp_path / "out", epochs=[50])
    assert not (tmp_path / "out").exists()


def test_error_reward_terminal_length_mismatch_leaves_no_dataset(tmp_path):
    src = tmp_path / "src"
    one_checkpoint(src, terminal=np.zeros(11, dtype=np.uint8))
    out = tmp_path / "out"
    with pytest.raises(ValueError, match=r"terminal\.gz has 11 rows but .*reward\.gz has 10"):
        import_dqn_replay([src], out, task="T")
    assert_no_finished_dataset(out)
    # once the source is fixed, the same path can be imported into
    a = one_checkpoint(src)
    ds = import_dqn_replay([src], out, task="T")
    assert_frames(ds, a["observation"], a["reward"], *expected_flags(a["terminal"]))


def test_error_observation_row_count_mismatch(tmp_path):
    src = tmp_path / "src"
    one_checkpoint(src, observation=random_frames(np.random.default_rng(5), 9))
    out = tmp_path / "out"
    with pytest.raises(ValueError, match=r"observation\.gz has 9 rows but .*reward\.gz has 10"):
        import_dqn_replay([src], out, task="T")
    assert_no_finished_dataset(out)


def test_error_gzip_with_short_npy_payload(tmp_path):
    """A whole gzip stream whose .npy data stops before the rows its header announces."""
    src = tmp_path / "src"
    one_checkpoint(src)
    buf = io.BytesIO()
    np.save(buf, random_frames(np.random.default_rng(6), 10))
    raw = buf.getvalue()
    (src / "observation.gz").write_bytes(gzip.compress(raw[: len(raw) - 3 * H * W]))
    out = tmp_path / "out"
    with pytest.raises(ValueError, match="ends early: it is truncated or corrupted"):
        import_dqn_replay([src], out, task="T", block_frames=4)
    assert_no_finished_dataset(out)


def truncate_file(path: Path) -> None:
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])


def test_truncated_gzip_file_fails_and_leaves_no_dataset(tmp_path):
    src = tmp_path / "src"
    one_checkpoint(src, n=40)
    truncate_file(src / "observation.gz")
    out = tmp_path / "out"
    with pytest.raises(ValueError, match="truncated or corrupted"):
        import_dqn_replay([src], out, task="T")
    assert_no_finished_dataset(out)


@pytest.mark.parametrize("name", ["observation", "reward"])
def test_truncated_gzip_file_gives_a_clear_error(tmp_path, name):
    src = tmp_path / "src"
    one_checkpoint(src, n=40)
    truncate_file(src / f"{name}.gz")
    with pytest.raises(ValueError, match="truncated"):
        import_dqn_replay([src], tmp_path / "out", task="T")
    assert main(["import", "dqn-replay", str(src), str(tmp_path / "cli")]) == 2


def test_error_path_already_holds_a_finished_dataset(d4rl_root, tmp_path):
    root, arrays = d4rl_root
    out = tmp_path / "out"
    first = import_d4rl_atari(root, "Pong", out, runs=[1], epochs=[1])
    with pytest.raises(FileExistsError, match="already holds a finished dataset"):
        import_d4rl_atari(root, "Pong", out, runs=[2])
    with pytest.raises(FileExistsError, match="already holds a finished dataset"):
        import_torchrl_dataset(write_minari_like(tmp_path / "minari", "ds-v0")[0], out)
    # the existing dataset is untouched
    again = OfflineDataset.load(out)
    assert len(again) == len(first) == len(arrays[(1, 1)]["reward"])
    assert again.validate() == []


# -- TorchRL memmap datasets --------------------------------------------------------------
# three episodes: 0 terminates at row 4; 1 has no done flag at its end (row 11), only the
# episode id changes; 2 is truncated at the last row
MINARI_EPISODES = [0] * 5 + [1] * 7 + [2] * 6


def write_minari_like(root: Path, dataset_id: str, *, pixels_shape=(6, 5, 3), seed=7, obs_dtype=torch.uint8,
                      with_done=True, pixels_key="observation", episodes=MINARI_EPISODES):
    """A MinariExperienceReplay root: ROOT/dataset_id/ (memmap TensorDict + env_metadata.json)."""
    g = torch.Generator().manual_seed(seed)
    n = len(episodes)
    episode = torch.tensor(episodes, dtype=torch.int64)
    if obs_dtype == torch.uint8:
        obs = torch.randint(0, 256, (n, *pixels_shape), generator=g, dtype=torch.uint8)
    else:
        obs = torch.rand((n, *pixels_shape), generator=g).to(obs_dtype)
    reward = torch.zeros(n, 1)
    reward[[3, 9, 16]] = torch.tensor([[1.0], [0.5], [2.0]])
    terminated = torch.zeros(n, 1, dtype=torch.bool)
    truncated = torch.zeros(n, 1, dtype=torch.bool)
    terminated[4] = True
    truncated[n - 1] = True
    next_td = {"reward": reward, "terminated": terminated, "truncated": truncated,
               pixels_key: torch.roll(obs, -1, 0)}
    if with_done:
        next_td["done"] = terminated | truncated
    td = TensorDict(
        {
            pixels_key: obs,
            "action": torch.randn(n, 2, generator=g),
            "state": torch.randn(n, 4, generator=g),
            "episode": episode,
            "next": next_td,
        },
        batch_size=[n],
    )
    folder = root / dataset_id
    td.memmap(folder)
    (folder / "env_metadata.json").write_text(json.dumps({"observation_space": None, "action_space": None}))
    return folder, td


def minari_expected_flags(n):
    term = np.zeros(n, dtype=bool)
    trunc = np.zeros(n, dtype=bool)
    term[4] = True
    trunc[11] = True  # episode id change without a done flag
    trunc[n - 1] = True
    return term, trunc


def test_fake_minari_folder_loads_in_torchrl(tmp_path):
    from torchrl.data.datasets import MinariExperienceReplay

    folder, td = write_minari_like(tmp_path / "minari", "fake/pixels-v0")
    rb = MinariExperienceReplay("fake/pixels-v0", batch_size=4, root=tmp_path / "minari", download=False)
    assert len(rb) == td.numel()
    batch = rb.sample()
    assert batch.batch_size == torch.Size([4])
    assert batch.get("observation").shape == (4, 6, 5, 3)
    stored = rb[:]
    for key in td.keys(include_nested=True, leaves_only=True):
        assert torch.equal(stored.get(key), td.get(key)), key
    # the same folder imports
    ds = import_torchrl_dataset(folder, tmp_path / "out")
    assert len(ds) == td.numel()
    assert ds.task_names == ["pixels-v0"]


def test_torchrl_import_channels_last_and_flags(tmp_path):
    folder, td = write_minari_like(tmp_path / "minari", "pen-pixels-v0")
    ds = import_torchrl_dataset(folder, tmp_path / "out", task="Pen")
    n = td.numel()
    obs = td.get("observation")
    want_px = obs.permute(0, 3, 1, 2)
    px = ds.data.get("pixels")
    assert tuple(px.shape) == (n, 3, 6, 5)
    assert torch.equal(px, want_px)
    # pixel [i, c, y, x] is source [i, y, x, c]
    assert int(px[7, 2, 4, 1]) == int(obs[7, 4, 1, 2])
    assert torch.equal(ds.data.get(("next", "reward")), td.get(("next", "reward")))
    term, trunc = minari_expected_flags(n)
    assert ds.data.get(("next", "terminated")).reshape(-1).tolist() == term.tolist()
    assert ds.data.get(("next", "truncated")).reshape(-1).tolist() == trunc.tolist()
    episodes, steps = expected_episodes(term | trunc)
    assert ds.data.get("episode").tolist() == episodes == MINARI_EPISODES
    assert ds.data.get("step").tolist() == steps
    assert {"action", "state"}.isdisjoint(ds.data.keys())
    assert ds.task_names == ["Pen"]
    assert ds.metadata.frame_shape == (3, 6, 5)
    assert ds.validate() == []
    reloaded = OfflineDataset.load(tmp_path / "out")
    assert torch.equal(reloaded.data.get("pixels"), want_px)


def test_torchrl_import_keeps_extra_keys(tmp_path):
    folder, td = write_minari_like(tmp_path / "minari", "pen-pixels-v0")
    ds = import_torchrl_dataset(folder, tmp_path / "out", extra_keys=["state"])
    assert torch.equal(ds.data.get("state"), td.get("state"))
    assert torch.equal(OfflineDataset.load(tmp_path / "out").data.get("state"), td.get("state"))


@pytest.mark.parametrize(("shape", "channels_last"), [((3, 7, 6), None), ((3, 5, 3), False)])
def test_torchrl_import_channels_first_images(tmp_path, shape, channels_last):
    folder, td = write_minari_like(tmp_path / "m", "cf-v0", pixels_shape=shape)
    ds = import_torchrl_dataset(folder, tmp_path / "out", channels_last=channels_last)
    assert torch.equal(ds.data.get("pixels"), td.get("observation"))
    assert ds.metadata.frame_shape == shape


@pytest.mark.parametrize("block_frames", [1, 3, 6])
def test_torchrl_import_blocks_identical(tmp_path, block_frames):
    folder, _ = write_minari_like(tmp_path / "minari", "ds-v0")
    small = import_torchrl_dataset(folder, tmp_path / "small", block_frames=block_frames)
    large = import_torchrl_dataset(folder, tmp_path / "large")
    keys = set(large.data.keys(include_nested=True, leaves_only=True))
    assert set(small.data.keys(include_nested=True, leaves_only=True)) == keys
    for key in keys:
        assert torch.equal(small.data.get(key), large.data.get(key)), key


def test_torchrl_import_without_episode_key_or_terminated(tmp_path):
    """D4RL-like: only ("next", "done"), every done counts as terminated; open end truncated."""
    n = 9
    g = torch.Generator().manual_seed(8)
    obs = torch.randint(0, 256, (n, 7, 6), generator=g, dtype=torch.uint8)  # one channel, [N, H, W]
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[[2, 5]] = True
    td = TensorDict({"pixels": obs, "next": {"reward": torch.arange(n, dtype=torch.float32).unsqueeze(-1),
                                              "done": done}}, batch_size=[n])
    td.memmap(tmp_path / "src")
    ds = import_torchrl_dataset(tmp_path / "src", tmp_path / "out")
    assert torch.equal(ds.data.get("pixels"), obs.unsqueeze(1))
    term = done.reshape(-1).numpy()
    trunc = np.zeros(n, dtype=bool)
    trunc[-1] = True  # the dataset stops mid-episode
    assert ds.data.get(("next", "terminated")).reshape(-1).tolist() == term.tolist()
    assert ds.data.get(("next", "truncated")).reshape(-1).tolist() == trunc.tolist()
    assert ds.data.get("episode").tolist() == expected_episodes(term | trunc)[0]
    assert ds.validate() == []


def test_torchrl_pixels_key_selection(tmp_path):
    n = len(MINARI_EPISODES)
    folder, td = write_minari_like(tmp_path / "minari", "two-v0")
    g = torch.Generator().manual_seed(9)
    gray = torch.randint(0, 256, (n, 10, 11), generator=g, dtype=torch.uint8)
    # add a second image under "pixels": by default it wins over "observation"
    td2 = td.clone()
    td2.set("pixels", gray)
    td2.memmap(tmp_path / "both")
    default = import_torchrl_dataset(tmp_path / "both", tmp_path / "default")
    assert torch.equal(default.data.get("pixels"), gray.unsqueeze(1))
    chosen = import_torchrl_dataset(tmp_path / "both", tmp_path / "chosen", pixels_key="observation")
    assert torch.equal(chosen.data.get("pixels"), td.get("observation").permute(0, 3, 1, 2))
    with pytest.raises(KeyError) as err:
        import_torchrl_dataset(folder, tmp_path / "rgb", pixels_key="rgb")
    assert "has no key 'rgb'" in err.value.args[0]
    state_only = TensorDict({"state": td.get("state"), "next": td.get("next").exclude("observation")},
                            batch_size=[n])
    state_only.memmap(tmp_path / "state_only")
    with pytest.raises(KeyError) as err:
        import_torchrl_dataset(tmp_path / "state_only", tmp_path / "so")
    assert "has neither 'pixels' nor 'observation'" in err.value.args[0]


def test_torchrl_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"no meta\.json"):
        import_torchrl_dataset(tmp_path / "minari", tmp_path / "out")  # the root, not root/id
    floats, _ = write_minari_like(tmp_path / "f", "f-v0", obs_dtype=torch.float32)
    with pytest.raises(ValueError, match="not uint8 images"):
        import_torchrl_dataset(floats, tmp_path / "out")
    no_done, _ = write_minari_like(tmp_path / "nd", "nd-v0", with_done=False)
    with pytest.raises(KeyError, match=r"lacks \('next', 'done'\)"):
        import_torchrl_dataset(no_done, tmp_path / "out")
    ok, _ = write_minari_like(tmp_path / "ok", "ok-v0")
    with pytest.raises(KeyError) as err:
        import_torchrl_dataset(ok, tmp_path / "out", extra_keys=["state", "qpos"])
    assert "has no key(s) ['qpos']" in err.value.args[0]
    assert_no_finished_dataset(tmp_path / "out")


def test_torchrl_ambiguous_channel_axis(tmp_path):
    folder, td = write_minari_like(tmp_path / "m", "amb-v0", pixels_shape=(3, 5, 3))
    obs = td.get("observation")
    with pytest.raises(ValueError, match="cannot tell the channel axis"):
        import_torchrl_dataset(folder, tmp_path / "out")
    assert_no_finished_dataset(tmp_path / "out")
    last = import_torchrl_dataset(folder, tmp_path / "last", channels_last=True)
    assert torch.equal(last.data.get("pixels"), obs.permute(0, 3, 1, 2))
    assert last.metadata.frame_shape == (3, 3, 5)


# -- values and the command line ---------------------------------------------------------
def test_add_values_after_import(d4rl_root, tmp_path):
    root, arrays = d4rl_root
    out = tmp_path / "out"
    ds = import_d4rl_atari(root, "Pong", out)
    ds.add_values(0.95)
    _, reward, term, trunc = expected_concat(arrays, [(1, 1), (1, 10), (2, 1), (2, 10)])
    want = torch.tensor(loop_mc_values(reward.tolist(), (term | trunc).tolist(), 0.95), dtype=torch.float32)
    torch.testing.assert_close(ds.data.get("mc_value"), want)
    reloaded = OfflineDataset.load(out)
    assert reloaded.has_values
    torch.testing.assert_close(reloaded.data.get("mc_value"), want)
    assert reloaded.validate() == []


def test_cli_import_d4rl_atari(d4rl_root, tmp_path, capsys):
    root, arrays = d4rl_root
    out = tmp_path / "cli_out"
    assert main(["import", "d4rl-atari", str(root), str(out), "--game", "Pong", "--epochs", "10"]) == 0
    assert "wrote OfflineDataset" in capsys.readouterr().out
    ds = OfflineDataset.load(out)
    assert_frames(ds, *expected_concat(arrays, [(1, 10), (2, 10)]))
    assert ds.task_names == ["Pong"]
    # again at the same path: a clean error, exit code 2
    assert main(["import", "d4rl-atari", str(root), str(out), "--game", "Pong"]) == 2
    assert "already holds a finished dataset" in capsys.readouterr().err
    # no --game
    assert main(["import", "d4rl-atari", str(root), str(tmp_path / "x")]) == 2
    assert "needs --game" in capsys.readouterr().err
    assert main(["values", str(out), "--gamma", "0.9"]) == 0
    assert OfflineDataset.load(out).validate() == []


def test_cli_import_dqn_replay_and_torchrl(store_folder, tmp_path):
    folder, ckpts = store_folder
    out = tmp_path / "dqn"
    assert main(["import", "dqn-replay", str(folder), str(out), "--epochs", "1", "--keep-padding"]) == 0
    ds = OfflineDataset.load(out)
    a = ckpts[1][0]
    assert_frames(ds, a["observation"], a["reward"], *expected_flags(a["terminal"]))
    assert ds.task_names == ["replay_logs"]
    src, td = write_minari_like(tmp_path / "minari", "cli-v0")
    assert main(["import", "torchrl", str(src), str(tmp_path / "trl"), "--task", "Cli"]) == 0
    trl = OfflineDataset.load(tmp_path / "trl")
    assert trl.task_names == ["Cli"]
    assert torch.equal(trl.data.get("pixels"), td.get("observation").permute(0, 3, 1, 2))


def test_vep_import_refuses_what_fails_the_dataset_checks(tmp_path, monkeypatch, capsys):
    import json

    import vep_torchrl.data as data_module
    from vep_torchrl import make_toy_dataset
    from vep_torchrl.cli import main

    def bad_import(source, path, **kwargs):  # an importer whose output disagrees with its metadata
        make_toy_dataset(num_tasks=1, episodes_per_task=2, size=36, path=path)
        meta = json.loads((Path(path) / "metadata.json").read_text())
        meta["frame_shape"] = [3, 36, 36]
        (Path(path) / "metadata.json").write_text(json.dumps(meta))
        return OfflineDataset.load(path)

    monkeypatch.setattr(data_module, "import_torchrl_dataset", bad_import)
    assert main(["import", "torchrl", str(tmp_path / "src"), str(tmp_path / "out")]) == 1
    err = capsys.readouterr()
    assert "wrote" not in err.out and len(err.err.strip().splitlines()) == 1
    assert err.err.startswith(f"error: {tmp_path / 'out'} fails the dataset checks") and "metadata.json says (3, 36, 36)" in err.err
