"""Frame stacks for pretraining (the ant maze's 27-channel encoder input)."""

from __future__ import annotations

import pytest
import torch

from vep_torchrl.data import OfflineDataset
from vep_torchrl.pretrain import PretrainConfig, Pretrainer
from vep_torchrl.samplers import FrameStackSampler, StackFrames, TimeContrastiveSampler


def numbered_dataset(path, lengths=(5, 1, 7, 3), size=8):
    """Frames whose pixels hold their global index; episodes of ``lengths``; a reward at each end."""
    episodes, start = [], 0
    for k, n in enumerate(lengths):
        index = torch.arange(start, start + n)
        pixels = index.view(-1, 1, 1, 1).expand(n, 2, size, size).to(torch.uint8)
        reward = torch.zeros(n)
        reward[-1] = 1.0
        episodes.append({"pixels": pixels.clone(), "reward": reward, "task": k % 2})
        start += n
    ds = OfflineDataset.from_episodes(episodes, tasks=["a", "b"], path=path)
    ds.add_values(gamma=0.9)
    return ds, lengths


def test_stacks_hold_the_last_frames_of_the_same_episode(tmp_path):
    ds, lengths = numbered_dataset(tmp_path / "d")
    starts = torch.repeat_interleave(torch.cumsum(torch.tensor((0, *lengths[:-1])), 0), torch.tensor(lengths))
    rb = ds.as_replay_buffer(FrameStackSampler(TimeContrastiveSampler(d_thresh=1), 3), batch_size=64,
                             generator=torch.Generator().manual_seed(0), transform=StackFrames(3))
    for _ in range(20):
        batch = rb.sample()
        assert batch["pixels"].shape == (64, 3, 6, 8, 8)
        newest = batch["pixels"][..., 4, 0, 0].long()  # channels 4-5: the newest frame
        expected = torch.stack([torch.maximum(newest + d, starts[newest]) for d in (-2, -1, 0)], -1)
        got = batch["pixels"][..., ::2, 0, 0].long()  # the first channel of each of the 3 frames
        assert torch.equal(got, expected)
        assert torch.equal(batch["episode"], ds.data["episode"][newest])  # other entries: the newest frame's
    with pytest.raises(ValueError, match="integer >= 1"):
        FrameStackSampler(TimeContrastiveSampler(), 0)


def test_pretraining_on_frame_stacks_builds_a_stacked_encoder(tmp_path):
    numbered_dataset(tmp_path / "d", lengths=(20, 30, 25, 20), size=36)
    config = PretrainConfig(dataset=str(tmp_path / "d"), method="tcn", steps=2, batch_size=4, frame_stack=3, checkpoint_every=2,
                            encoder={"class": "ConvEncoder", "embed_dim": 8}, run_dir=str(tmp_path / "run"), logger="none")
    trainer = Pretrainer(config)
    assert trainer.encoder.input_shape == (6, 36, 36)
    trainer.run()
    assert trainer.step == 2


class FirstPixels(torch.nn.Module):
    """An 'encoder' of 3 stacked 2-channel frames that returns each frame's first pixel."""

    in_channels = 6

    def forward(self, pixels):
        return pixels[:, ::2, 0, 0].float()


def test_diagnostics_embed_each_frame_with_its_episodes_previous_frames(tmp_path):
    from vep_torchrl.diagnostics import embed_frames

    ds, lengths = numbered_dataset(tmp_path / "d")
    starts = torch.repeat_interleave(torch.cumsum(torch.tensor((0, *lengths[:-1])), 0), torch.tensor(lengths))
    frames = embed_frames(FirstPixels(), ds, frames_per_task=100, batch=3)
    assert len(frames["z"]) == sum(lengths)  # every frame is valued (a reward ends every episode)
    newest = frames["z"][:, -1].long()
    expected = torch.stack([torch.maximum(newest + d, starts[newest]) for d in (-2, -1, 0)], -1)
    assert torch.equal(frames["z"].long(), expected)
    assert torch.equal(frames["episode"], ds.data["episode"][newest]) and torch.equal(frames["step"], ds.data["step"][newest])
    odd = FirstPixels()
    odd.in_channels = 5
    with pytest.raises(ValueError, match="not a whole number of the dataset's 2-channel frames"):
        embed_frames(odd, ds)
