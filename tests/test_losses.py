"""Pretraining losses against hand-computed values on small tensors, and gradient flow."""

import itertools
import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from vep_torchrl.losses import ContrastiveLoss, InfoNCELoss, TripletLoss, ValueRegressionLoss, VIPLoss
from vep_torchrl.models import ConvEncoder


class Lookup(nn.Module):
    """An "encoder" returning fixed embeddings: frame k (a 1x1x1 uint8 image holding k) -> table[k]."""

    def __init__(self, table, dtype=torch.float32):
        super().__init__()
        self.table = nn.Parameter(torch.as_tensor(table, dtype=dtype))
        self.embed_dim = self.table.shape[1]

    def forward(self, pixels):
        return self.table[pixels.reshape(*pixels.shape[:-3]).long()]


def batch_of(ids, **extra):
    ids = torch.as_tensor(ids)
    return TensorDict({"pixels": ids.to(torch.uint8)[..., None, None, None], **extra}, batch_size=ids.shape)


TABLE = [[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [3.0, 1.0], [-1.0, 1.0], [0.5, -0.5]]


def dist(a, b, kind):
    a, b = TABLE[a], TABLE[b]
    if kind == "squared_euclidean":
        return sum((x - y) ** 2 for x, y in zip(a, b, strict=True))
    if kind == "euclidean":
        return math.sqrt(sum((x - y) ** 2 for x, y in zip(a, b, strict=True)))
    dot = sum(x * y for x, y in zip(a, b, strict=True))
    na, nb = math.sqrt(sum(x * x for x in a)), math.sqrt(sum(y * y for y in b))
    return 1.0 - dot / max(na * nb, 1e-8)


@pytest.mark.parametrize("distance", ["squared_euclidean", "euclidean", "cosine"])
@pytest.mark.parametrize("margin", [0.0, 0.5, 2.0])
def test_triplet_loss_matches_eq1_by_hand(distance, margin):
    triplets = [[1, 2, 3], [3, 4, 5], [5, 1, 2], [4, 3, 1]]
    loss = TripletLoss(Lookup(TABLE), margin=margin, distance=distance)
    out = loss(batch_of(triplets))
    hinge = [max(0.0, dist(a, p, distance) - dist(a, n, distance) + margin) for a, p, n in triplets]
    assert out["loss_triplet"].item() == pytest.approx(sum(hinge) / len(hinge), rel=1e-5, abs=1e-6)
    assert out["active_share"].item() == pytest.approx(sum(h > 0 for h in hinge) / len(hinge))
    assert out["distance_positive"].item() == pytest.approx(sum(dist(a, p, distance) for a, p, _ in triplets) / 4, rel=1e-5)


def test_infonce_matches_eq2_by_hand():
    triplets = [[1, 2, 3], [3, 4, 5], [5, 1, 2]]
    tau = 0.5

    def cos(i, j):
        return 1.0 - dist(i, j, "cosine")

    for in_batch in (True, False):
        loss = InfoNCELoss(Lookup(TABLE), temperature=tau, in_batch=in_batch)
        out = loss(batch_of(triplets))
        terms = []
        for a, p, n in triplets:
            candidates = [t[1] for t in triplets] + [t[2] for t in triplets] if in_batch else [p, n]
            denom = sum(math.exp(cos(a, c) / tau) for c in candidates)
            terms.append(-math.log(math.exp(cos(a, p) / tau) / denom))
        assert out["loss_infonce"].item() == pytest.approx(sum(terms) / len(terms), rel=1e-5)


def test_contrastive_loss_is_the_authors_pair_loss():
    # two samples of S=2 rows: anchors and positives of a sample share a label, negatives are alone
    ids = [[[0, 1, 2], [3, 4, 5]], [[1, 3, 0], [2, 5, 4]]]
    # generic embeddings: no distance sits exactly on a margin, where "non-zero" is moot
    table = torch.randn(6, 3, generator=torch.Generator().manual_seed(0)).tolist()
    loss = ContrastiveLoss(Lookup(table), pos_margin=0.1, neg_margin=1.0)
    out = loss(batch_of(ids))
    norm = [[x / math.sqrt(sum(y * y for y in v)) for x in v] for v in table]
    items = []  # (embedding id, label)
    for b, sample in enumerate(ids):
        items += [(row[k], b) for row in sample for k in (0, 1)]
    items += [(row[2], 2 + 10 * b + s) for b, sample in enumerate(ids) for s, row in enumerate(sample)]
    pos, neg = [], []
    for (i, li), (j, lj) in itertools.permutations(items, 2):
        d = math.dist(norm[i], norm[j])
        if li == lj:
            pos.append(max(0.0, d - 0.1))
        else:
            neg.append(max(0.0, 1.0 - d))

    def mean_nonzero(xs):
        nz = [x for x in xs if x > 0]
        return sum(nz) / max(len(nz), 1)

    assert out["loss_positive_pairs"].item() == pytest.approx(mean_nonzero(pos), rel=1e-5)
    assert out["loss_negative_pairs"].item() == pytest.approx(mean_nonzero(neg), rel=1e-5)


def test_vip_loss_matches_its_formula():
    tuples = [[0, 1, 2, 3], [4, 5, 1, 2], [3, 0, 4, 5]]  # (start, goal, t, t1)
    gamma, eps = 0.9, 1e-8

    def value(x, g):
        return -math.dist(TABLE[x], TABLE[g])

    for negatives in (0, 2):
        loss = VIPLoss(Lookup(TABLE), gamma=gamma, num_negatives=negatives, l1=0.01, l2=0.02, eps=eps)
        torch.manual_seed(3)
        out = loss(batch_of(tuples, step=torch.tensor([[0, 9, 3, 4], [1, 5, 5, 6], [0, 7, 2, 3]])))
        torch.manual_seed(3)
        perms = [torch.randperm(3).tolist() for _ in range(negatives)]
        reward = [-1.0, 0.0, -1.0]  # r = (t == goal) - 1 from the steps
        adv = [r + gamma * value(t1, g) - value(t, g) for r, (_, g, t, t1) in zip(reward, tuples, strict=True)]
        for perm in perms:
            adv += [-1.0 + gamma * value(tuples[perm[i]][3], g) - value(tuples[perm[i]][2], g) for i, (_, g, _, _) in enumerate(tuples)]
        expected = (1 - gamma) * sum(-value(s, g) for s, g, _, _ in tuples) / 3 + math.log(eps + sum(math.exp(-a) for a in adv) / len(adv))
        assert out["loss_vip"].item() == pytest.approx(expected, rel=1e-5)
        flat = [TABLE[i] for tup in tuples for i in tup]
        reg = 0.01 * sum(sum(abs(x) for x in v) for v in flat) / 12 + 0.02 * sum(math.hypot(*v) for v in flat) / 12
        assert out["loss_regularization"].item() == pytest.approx(reg, rel=1e-5)


def test_value_regression_is_mse_of_a_linear_head():
    loss = ValueRegressionLoss(Lookup(TABLE))
    with torch.no_grad():
        loss.head.weight.copy_(torch.tensor([[0.5, -1.0]]))
        loss.head.bias.fill_(0.25)
    frames = [1, 2, 3, 5]
    values = torch.tensor([0.9, 0.1, 0.5, 1.0])
    out = loss(batch_of(frames, mc_value=values))
    pred = [0.5 * TABLE[f][0] - TABLE[f][1] + 0.25 for f in frames]
    assert out["loss_value"].item() == pytest.approx(sum((p - v) ** 2 for p, v in zip(pred, values.tolist(), strict=True)) / 4, rel=1e-5)
    with pytest.raises(KeyError, match="add_values"):
        loss(batch_of(frames))


def test_losses_check_the_tuple_size():
    with pytest.raises(ValueError, match=r"3-tuples \(\[B, 3\]"):
        TripletLoss(Lookup(TABLE))(batch_of([[0, 1], [2, 3]]))
    with pytest.raises(ValueError, match="4-tuples"):
        VIPLoss(Lookup(TABLE))(batch_of([[0, 1, 2]]))
    with pytest.raises(ValueError, match="distance must be"):
        TripletLoss(Lookup(TABLE), distance="manhattan")
    with pytest.raises(ValueError, match="temperature"):
        InfoNCELoss(Lookup(TABLE), temperature=0)
    with pytest.raises(ValueError, match="margin"):
        TripletLoss(Lookup(TABLE), margin=-1)


@pytest.mark.parametrize("make_loss,shape", [
    (lambda e: TripletLoss(e), (4, 3)),
    (lambda e: TripletLoss(e, mining="batch_all", v_thresh=0.3, normalize=True, margin=0.2), (4, 3)),
    (lambda e: TripletLoss(e, mining="hardest", v_thresh=0.3), (2, 2, 3)),
    (lambda e: InfoNCELoss(e), (4, 3)),
    (lambda e: ContrastiveLoss(e), (4, 2, 3)),
    (lambda e: VIPLoss(e), (4, 4)),
    (lambda e: ValueRegressionLoss(e), (6,)),
])
def test_gradients_reach_every_encoder_parameter(make_loss, shape):
    torch.manual_seed(0)
    encoder = ConvEncoder(in_channels=1, image_size=36, embed_dim=8)
    loss = make_loss(encoder)
    pixels = torch.randint(0, 256, (*shape, 1, 36, 36), dtype=torch.uint8)
    batch = TensorDict({"pixels": pixels, "mc_value": torch.rand(shape), "step": torch.arange(4).expand(*shape[:-1], 4) if shape == (4, 4) else torch.zeros(shape, dtype=torch.long)}, batch_size=shape)
    out = loss(batch)
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    assert torch.isfinite(total)
    total.backward()
    for name, p in encoder.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
