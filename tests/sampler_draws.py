"""Drawing many samples from a sampler outside a buffer, shared by the sampler tests."""

import torch

BIG = 50_000  # one batch; statistical tests draw several


def seeded(sampler, seed=0):
    """The sampler with a generator of its own, as a buffer would give it."""
    sampler._rng = torch.Generator().manual_seed(seed)
    return sampler


def draw(sampler, storage, batches=2, batch_size=BIG):
    """``batches`` calls of ``sampler.sample``, concatenated: index and info as numpy arrays."""
    parts = [sampler.sample(storage, batch_size) for _ in range(batches)]
    index = torch.cat([p[0] for p in parts]).numpy()
    info = {k: torch.cat([p[1][k] for p in parts]).numpy() for k in parts[0][1]}
    return index, info
