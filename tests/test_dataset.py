"""The dataset contract: construction, chunked writing, concat, save/load, memmap, buffers."""

import json
import os

import numpy as np
import pytest
import torch
from tensordict import MemoryMappedTensor
from torchrl.data import RandomSampler, TensorDictReplayBuffer

from vep_torchrl import OfflineDataset, OfflineDatasetWriter, TaskInfo, make_toy_dataset
from vep_torchrl.data.values import monte_carlo_values


def episodes(gen, n, shape=(1, 6, 6), task=0):
    out = []
    for _ in range(n):
        length = int(torch.randint(3, 12, (1,), generator=gen))
        reward = (torch.rand(length, generator=gen) < 0.3).float()
        reward[-1] = 1.0
        out.append(
            {
                "pixels": torch.randint(0, 256, (length, *shape), generator=gen, dtype=torch.uint8),
                "reward": reward,
                "terminated": bool(torch.rand(1, generator=gen) < 0.7),
                "task": task,
            }
        )
    return out


def test_from_arrays_builds_episode_step_and_flags():
    pixels = np.arange(7 * 4, dtype=np.uint8).reshape(7, 2, 2)  # [N, H, W] -> one channel
    reward = np.array([0, 0, 1, 0, 0, 0, 1], dtype=np.float32)
    done = np.array([0, 0, 1, 0, 0, 0, 1], dtype=bool)
    ds = OfflineDataset.from_arrays(pixels, reward, done=done, tasks=["a"])
    assert ds.frame_shape == (1, 2, 2)
    assert ds.data["episode"].tolist() == [0, 0, 0, 1, 1, 1, 1]
    assert ds.data["step"].tolist() == [0, 1, 2, 0, 1, 2, 3]
    assert ds.data["next", "terminated"].squeeze(-1).tolist() == done.tolist()
    assert not ds.data["next", "truncated"].any()
    assert ds.data["next", "reward"].shape == (7, 1)
    assert ds.num_episodes == 2 and ds.validate() == []


def test_from_arrays_terminated_truncated_and_task_array():
    n = 6
    term = torch.tensor([0, 1, 0, 0, 0, 0]).bool()
    trunc = torch.tensor([0, 0, 0, 1, 0, 1]).bool()
    task = torch.tensor([1, 1, 0, 0, 1, 1])
    ds = OfflineDataset.from_arrays(
        torch.zeros(n, 1, 3, 3, dtype=torch.uint8), torch.ones(n), terminated=term, truncated=trunc,
        task=task, tasks=["x", "y"],
    )
    assert torch.equal(ds.data["next", "done"].squeeze(-1), term | trunc)
    assert ds.data["task"].tolist() == task.tolist()
    assert ds.validate() == []
    with pytest.raises(ValueError, match=r"task ids span 0\.\.2 but this dataset has 2 task"):
        OfflineDataset.from_arrays(torch.zeros(n, 1, 3, 3, dtype=torch.uint8), torch.ones(n),
                                   terminated=term | trunc, task=torch.tensor([0, 0, 1, 1, 2, 2]), tasks=["x", "y"])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"pixels": torch.zeros(4, 1, 2, 2)}, "pixels must be uint8"),
        ({"pixels": torch.zeros(4, 2, dtype=torch.uint8)}, r"shape \[N, C, H, W\]"),
        ({"reward": torch.zeros(3)}, "reward has 3 entries for 4 frames"),
        ({"done": None}, "give the episode ends"),
        ({"done": torch.tensor([0, 1, 0, 0]).bool()}, r"last frame \(3\) does not end an episode"),
    ],
)
def test_from_arrays_errors(kwargs, match):
    args = {"pixels": torch.zeros(4, 1, 2, 2, dtype=torch.uint8), "reward": torch.zeros(4),
            "done": torch.tensor([0, 0, 0, 1]).bool()}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        OfflineDataset.from_arrays(args.pop("pixels"), args.pop("reward"), **args)


def test_open_end_is_marked_truncated_when_allowed():
    ds = OfflineDataset.from_arrays(torch.zeros(4, 1, 2, 2, dtype=torch.uint8), torch.zeros(4),
                                    done=torch.tensor([0, 1, 0, 0]).bool(), allow_open_end=True)
    assert ds.data["next", "truncated"].squeeze(-1).tolist() == [False, False, False, True]


def test_from_episodes_in_memory_equals_on_disk(tmp_path):
    eps = episodes(torch.Generator().manual_seed(0), 25)
    mem = OfflineDataset.from_episodes(eps, chunk_frames=17)
    disk = OfflineDataset.from_episodes(eps, path=tmp_path / "ds", chunk_frames=17)
    assert (mem.data == disk.data).all()
    assert isinstance(disk.data["pixels"], MemoryMappedTensor)
    want = torch.cat([e["pixels"] for e in eps])
    assert torch.equal(disk.data["pixels"], want)
    assert disk.num_episodes == 25 and disk.validate() == []
    trunc_eps = [i for i, e in enumerate(eps) if not e["terminated"]]
    ends = disk.data["next", "done"].squeeze(-1)
    assert disk.data["episode"][ends & disk.data["next", "truncated"].squeeze(-1)].tolist() == trunc_eps
    meta = json.loads((tmp_path / "ds" / "metadata.json").read_text())
    assert meta["num_frames"] == len(disk) and meta["frame_shape"] == [1, 6, 6]
    assert "torch" in meta["versions"] and "torchrl" in meta["versions"]
    assert not (tmp_path / "ds" / "chunks").exists()


def test_writer_keeps_finished_chunks_after_a_crash_and_resumes(tmp_path):
    gen = torch.Generator().manual_seed(1)
    eps = episodes(gen, 30)
    path = tmp_path / "ds"
    with pytest.raises(RuntimeError, match="collector died"):
        with OfflineDatasetWriter(path, ["t"], chunk_frames=20) as w:
            for i, e in enumerate(eps):
                if i == 20:
                    raise RuntimeError("collector died")
                w.add_episode(e["pixels"], e["reward"], terminated=e["terminated"])
    chunks = sorted(p.name for p in (path / "chunks").iterdir())
    assert chunks and all(c.startswith("chunk_") for c in chunks)
    with pytest.raises(ValueError, match="unfinished dataset"):
        OfflineDataset.load(path)
    with pytest.raises(FileExistsError, match="resume=True"):
        OfflineDatasetWriter(path, ["t"])
    w = OfflineDatasetWriter(path, ["t"], chunk_frames=20, resume=True)
    committed = w.num_episodes
    assert 0 < committed <= 20
    for e in eps[committed:]:
        w.add_episode(e["pixels"], e["reward"], terminated=e["terminated"])
    ds = w.close()
    ref = OfflineDataset.from_episodes(eps)
    assert (ds.data == ref.data).all()
    assert ds.validate() == []


def test_a_writer_stopped_between_consolidation_and_metadata_resumes_to_the_same_dataset(tmp_path, monkeypatch):
    eps = episodes(torch.Generator().manual_seed(2), 12)
    path = tmp_path / "ds"
    writer = OfflineDatasetWriter(path, ["t"], chunk_frames=20)
    for e in eps:
        writer.add_episode(e["pixels"], e["reward"], terminated=e["terminated"])

    def killed(self, path):
        raise KeyboardInterrupt  # the kill lands after data/ is renamed into place, before metadata.json
    with monkeypatch.context() as patch:
        patch.setattr("vep_torchrl.data.schema.DatasetMetadata.save", killed)
        with pytest.raises(KeyboardInterrupt):
            writer.close()
    writer._lock.release()  # what the killed process's exit does to its flock
    assert (path / "data").is_dir() and not (path / "metadata.json").exists() and any((path / "chunks").iterdir())
    ds = OfflineDatasetWriter(path, ["t"], chunk_frames=20, resume=True).close()
    assert (ds.data == OfflineDataset.from_episodes(eps).data).all() and ds.validate() == []
    assert sorted(p.name for p in path.iterdir()) == ["data", "metadata.json"]


def test_writer_rejects_mismatched_frames_and_unknown_tasks():
    w = OfflineDatasetWriter(None, ["a", "b"])
    w.add_episode(torch.zeros(3, 1, 4, 4, dtype=torch.uint8), torch.zeros(3))
    with pytest.raises(ValueError, match=r"do not match the dataset's keys.*pixels"):
        w.add_episode(torch.zeros(3, 1, 5, 5, dtype=torch.uint8), torch.zeros(3))
    with pytest.raises(ValueError, match="unknown task 'c'"):
        w.add_episode(torch.zeros(3, 1, 4, 4, dtype=torch.uint8), torch.zeros(3), task="c")
    with pytest.raises(ValueError, match="task names must be unique"):
        OfflineDatasetWriter(None, ["a", "a"])
    with pytest.raises(ValueError, match="no frames were written"):
        OfflineDatasetWriter(None, ["a"]).close()


def test_save_load_round_trip_keeps_values_and_does_not_read_pixels(tmp_path):
    ds = make_toy_dataset(2, 6, seed=3)
    ds.add_values(0.9, reset_on_reward=True)
    saved = ds.save(tmp_path / "toy")
    loaded = OfflineDataset.load(tmp_path / "toy")
    assert isinstance(loaded.data["pixels"], MemoryMappedTensor)
    assert loaded.data["pixels"].filename.startswith(str(tmp_path / "toy" / "data"))
    assert (loaded.data == ds.data).all()
    assert loaded.value_config == {"gamma": 0.9, "reset_on_reward": True, "binarize": True, "normalize": False}
    assert loaded.task_names == ["toy_0", "toy_1"] and saved.validate() == []
    with pytest.raises(FileExistsError, match="already holds a dataset"):
        ds.save(tmp_path / "toy")


def test_add_values_replaces_values_without_touching_frames(tmp_path):
    ds = make_toy_dataset(1, 5, seed=4, path=tmp_path / "toy")
    frames_before = {p: os.path.getmtime(p) for p in (tmp_path / "toy" / "data").rglob("*.memmap")}
    ds.add_values(0.95)
    ds.add_values(0.5, reset_on_reward=True)
    loaded = OfflineDataset.load(tmp_path / "toy")
    want = monte_carlo_values(loaded.data["next", "reward"], loaded.data["next", "done"], gamma=0.5,
                              reset_on_reward=True).squeeze(-1)
    torch.testing.assert_close(loaded.data["mc_value"], want)
    assert loaded.value_config["gamma"] == 0.5
    assert {p: os.path.getmtime(p) for p in frames_before} == frames_before
    assert not any(p.name.startswith(".") for p in (tmp_path / "toy").iterdir())


def test_concat_renumbers_episodes_and_merges_tasks_by_name(tmp_path):
    a = make_toy_dataset(2, 4, seed=5)
    b = OfflineDataset.from_episodes(episodes(torch.Generator().manual_seed(6), 5, shape=(1, 84, 84)),
                                     tasks=[TaskInfo("toy_1", env="vep_torchrl.data.toy")])
    b.data.set("state", torch.zeros(len(b), 1))
    a.add_values(0.95)
    for path in (None, tmp_path / "multi"):
        c = OfflineDataset.concat([a, b], path=path)
        assert c.task_names == ["toy_0", "toy_1"]
        assert len(c) == len(a) + len(b) and c.num_episodes == a.num_episodes + b.num_episodes
        assert torch.equal(c.data["task"][len(a):], torch.ones(len(b), dtype=torch.long))
        assert torch.unique(c.data["episode"]).numel() == c.num_episodes
        assert not c.has_values  # recomputed on the whole multi-task dataset
        assert c.validate() == []
        assert torch.equal(c.data["pixels"][len(a):], b.data["pixels"])
    with pytest.raises(ValueError, match="different frame shapes"):
        OfflineDataset.concat([a, OfflineDataset.from_episodes(episodes(torch.Generator(), 2))])
    clash = OfflineDataset.from_episodes(episodes(torch.Generator(), 2, shape=(1, 84, 84)),
                                         tasks=[TaskInfo("toy_0", env="ALE/Pong-v5")])
    clash.data.set("state", torch.zeros(len(clash), 1))
    with pytest.raises(ValueError, match="task 'toy_0' comes from env"):
        OfflineDataset.concat([a, clash])


def test_replay_buffer_over_memmap_is_read_only_and_seeded(tmp_path):
    ds = make_toy_dataset(2, 5, seed=7, path=tmp_path / "toy")
    rb1 = ds.as_replay_buffer(batch_size=16, generator=torch.Generator().manual_seed(0))
    rb2 = ds.as_replay_buffer(batch_size=16, generator=torch.Generator().manual_seed(0))
    assert isinstance(rb1, TensorDictReplayBuffer) and isinstance(rb1._sampler, RandomSampler)
    assert len(rb1) == len(ds)
    s1, s2 = rb1.sample(), rb2.sample()
    assert torch.equal(s1["index"], s2["index"])
    assert torch.equal(s1["pixels"], ds.data["pixels"][s1["index"]])
    with pytest.raises(RuntimeError, match="doesn't allow writing"):
        rb1.extend(ds.data[:2])


def test_sampled_frames_are_read_from_the_files_and_equal_the_map(tmp_path):
    import pickle

    from vep_torchrl.data.dataset import DatasetStorage, read_rows

    ds = make_toy_dataset(2, 5, seed=7, path=tmp_path / "toy")
    pixels, n = ds.data["pixels"], len(ds)
    gen = torch.Generator().manual_seed(0)
    # any shape, repeats, runs of consecutive rows, negative rows, no rows
    for index in (torch.randint(0, n, (8, 3), generator=gen), torch.tensor([4, 5, 6, 5, -1, 0]),
                  torch.arange(n), torch.zeros(0, dtype=torch.long), np.array([[2, 3], [1, 0]])):
        assert torch.equal(read_rows(pixels, index), pixels[torch.as_tensor(index)])
    with pytest.raises(IndexError):
        read_rows(pixels, torch.tensor([n]))
    step = ds.data["step"]  # any dtype, and tensors that are not maps are indexed
    assert torch.equal(read_rows(step, torch.tensor([3, 1])), step[torch.tensor([3, 1])])
    assert torch.equal(read_rows(pixels.clone(), torch.tensor([3])), pixels[torch.tensor([3])])

    storage = ds.as_storage()
    assert isinstance(storage, DatasetStorage)
    index = torch.randint(0, n, (16, 3), generator=gen)
    want = ds.data[index]
    for got in (storage.get(index), pickle.loads(pickle.dumps(storage)).get(index)):
        assert set(got.keys(True, True)) == set(want.keys(True, True)) and got.batch_size == want.batch_size
        assert all(torch.equal(got[k], want[k]) for k in want.keys(True, True))
    # slices stay the memory-mapped views the samplers index from
    assert isinstance(storage.get(slice(None))["pixels"], MemoryMappedTensor)
    assert torch.equal(storage.get(3)["pixels"], pixels[3])
    # a dataset in memory reads as before
    memory = make_toy_dataset(2, 5, seed=7)
    assert torch.equal(memory.as_storage().get(index)["pixels"], memory.data["pixels"][index])


def test_validate_reports_each_problem_with_its_key(tmp_path):
    ds = make_toy_dataset(2, 4, seed=8)
    ds.add_values(0.95)
    data = ds.data.clone()
    data["step"][5] = 99
    data["task"][3] = 1
    data["next", "reward"][0] = float("nan")
    data["next", "done"][10] = ~data["next", "done"][10]
    data["mc_value"][len(ds) - 1] += 0.5
    problems = OfflineDataset(data, ds.metadata, value_config=ds.value_config).validate()
    keys = {p.key for p in problems}
    assert {"step", "task", "next/reward", "next/done", "episode"} <= keys
    assert any("non-finite reward nan at frame 0" in p.cause for p in problems)
    assert any(p.key == "step" and "frames 4->5" in p.cause for p in problems)
    missing = OfflineDataset(ds.data.exclude("step"), ds.metadata).validate()
    assert [str(p) for p in missing] == ["step: missing"]


def test_validate_catches_wrong_values_and_metadata():
    ds = make_toy_dataset(1, 4, seed=9)
    ds.add_values(0.95)
    ds.data["mc_value"][0] += 0.25
    ds.metadata.num_frames += 1
    problems = {p.key: p.cause for p in ds.validate()}
    assert "metadata" in problems and "num_frames" in problems["metadata"]


def test_values_disagreeing_with_rewards_are_reported():
    ds = make_toy_dataset(1, 4, seed=9)
    ds.add_values(0.95)
    ds.data["mc_value"][0] += 0.25
    problems = ds.validate()
    assert len(problems) == 1 and problems[0].key == "mc_value"
    assert "1 value(s) disagree" in problems[0].cause and "frame 0" in problems[0].cause


def test_summary_counts_against_direct_computation():
    ds = make_toy_dataset(2, 10, seed=10)
    ds.add_values(0.95)
    s = ds.summary(bins=5)
    for t, row in enumerate(s["tasks"]):
        m = ds.data["task"] == t
        r = ds.data["next", "reward"].squeeze(-1)[m]
        assert row["frames"] == int(m.sum())
        assert row["episodes"] == torch.unique(ds.data["episode"][m]).numel()
        assert row["rewarded_frames"] == int((r > 0).sum())
        assert row["valued_frames"] == int((ds.data["mc_value"][m] > 0).sum())
        assert sum(row["value_histogram"]["counts"]) == row["valued_frames"]
        assert row["episode_return_mean"] == pytest.approx(float(r.sum()) / row["episodes"])
        episodes = ds.data["episode"][m]
        per_episode = [float(r[episodes == e].sum()) for e in torch.unique(episodes)]
        expected = np.percentile(per_episode, [0, 25, 50, 75, 100])  # numpy's linear interpolation
        assert list(row["episode_return_quantiles"].values()) == pytest.approx(expected.tolist())


def test_toy_dataset_is_deterministic_and_value_is_visible():
    a, b = make_toy_dataset(2, 10, seed=11), make_toy_dataset(2, 10, seed=11)
    assert (a.data == b.data).all()
    assert not torch.equal(make_toy_dataset(2, 10, seed=12).data["pixels"][:50], a.data["pixels"][:50])
    # the marker's height (the state) determines the frame within a task
    d = a.data
    same = (d["task"] == 0) & (d["state"].squeeze(-1) == d["state"][0, 0])
    assert torch.equal(d["pixels"][same], d["pixels"][same][:1].expand_as(d["pixels"][same]))
    # both successes (terminated with reward) and failures (truncated) occur
    ends = d["next", "done"].squeeze(-1)
    assert d["next", "terminated"][ends].any() and d["next", "truncated"][ends].any()


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="no dataset at"):
        OfflineDataset.load(tmp_path / "nothing")
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "metadata.json").write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        OfflineDataset.load(tmp_path / "broken")
    (tmp_path / "broken" / "metadata.json").write_text(json.dumps({"tasks": []}))
    with pytest.raises(ValueError, match="lacks the field"):
        OfflineDataset.load(tmp_path / "broken")
