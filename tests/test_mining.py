"""In-batch mining by value in TripletLoss: against the naive N^3 cube of triplets, its
gradient, the empty batch, validation, the default path and the registered methods."""

import itertools
import math

import pytest
import torch
import torch.nn.functional as F

from test_losses import TABLE, Lookup, batch_of
from vep_torchrl.losses import TripletLoss
from vep_torchrl.losses.triplet import pair_distance
from vep_torchrl.models import ConvEncoder
from vep_torchrl.pretrain import METHODS, PretrainConfig, get_method

MININGS = ("batch_all", "semi_hard", "hardest")
DISTANCES = ("squared_euclidean", "euclidean", "cosine")


def cube_reference(z, v, v_thresh, margin, distance, mining, value_match="absolute"):
    """The mined triplets ``[K, 3]`` and the loss, from the full ``[N, N, N]`` cube of hinges."""
    n = len(z)
    d = pair_distance(z[:, None], z[None, :], distance)  # each pair by the default path's formula
    pos, neg = torch.zeros(n, n, dtype=torch.bool), torch.zeros(n, n, dtype=torch.bool)
    for a, b in itertools.product(range(n), repeat=2):  # pair by pair, as the docstring says
        width = v_thresh * max(v[a], v[b]) if value_match == "relative" else v_thresh
        pos[a, b], neg[a, b] = a != b and abs(v[a] - v[b]) <= width, abs(v[a] - v[b]) > width
    hinge = (d[:, :, None] - d[:, None, :] + margin).clamp_min(0)  # [a, p, n]
    if mining == "batch_all":
        triplets = (pos[:, :, None] & neg[:, None, :]).nonzero()
    elif mining == "semi_hard":
        triplets = []
        for a, p in pos.nonzero().tolist():
            band = neg[a] & (d[a, p] < d[a]) & (d[a] < d[a, p] + margin)
            if band.any():
                triplets += [(a, p, k) for k in band.nonzero().flatten().tolist()]
            elif neg[a].any():
                triplets.append((a, p, int(torch.where(neg[a], d[a], math.inf).argmin())))
        triplets = torch.tensor(triplets, dtype=torch.long).reshape(-1, 3)
    else:
        triplets = torch.tensor(
            [(a, int(torch.where(pos[a], d[a], -math.inf).argmax()), int(torch.where(neg[a], d[a], math.inf).argmin()))
             for a in range(n) if pos[a].any() and neg[a].any()], dtype=torch.long).reshape(-1, 3)
    terms = hinge[triplets[:, 0], triplets[:, 1], triplets[:, 2]]
    averaged = terms[terms > 0] if mining == "batch_all" else terms  # batch_all: over the active ones
    loss = averaged.mean() if len(averaged) else hinge.sum() * 0
    return loss, terms, d[triplets[:, 0], triplets[:, 1]], d[triplets[:, 0], triplets[:, 2]]


def random_case(seed):
    """Float64 embeddings, values on a grid of 1/20 (ties, and gaps exactly at v_thresh), and
    the shape, distance, normalisation, margin and how far the embeddings follow the values
    varying with the seed."""
    g = torch.Generator().manual_seed(seed)
    shape = [(4, 3), (2, 2, 3), (5, 3)][seed % 3]
    n = math.prod(shape)
    table = torch.randn(n, 4, generator=g, dtype=torch.float64)
    values = torch.randint(1, 21, shape, generator=g).float() / 20
    if seed % 5 < 2:  # embeddings that already order the values, as after some training: easy triplets
        table[:, 0] += 6 * values.flatten().double()
    settings = {"distance": DISTANCES[seed % 3], "normalize": seed % 2 == 0, "margin": [0.0, 0.3, 1.0, 4.0][seed % 4]}
    return table, torch.arange(n).reshape(shape), values, settings


def run_both(table, ids, values, mining, v_thresh=0.15, **settings):
    encoder = Lookup(table, dtype=torch.float64)
    out = TripletLoss(encoder, mining=mining, v_thresh=v_thresh, **settings)(batch_of(ids, mc_value=values))
    out["loss_triplet"].backward()
    z = table.clone().requires_grad_()
    embedded = F.normalize(z, dim=-1) if settings.get("normalize") else z
    reference = cube_reference(embedded, values.flatten(), v_thresh, settings.get("margin", 1.0),
                               settings.get("distance", "squared_euclidean"), mining, settings.get("value_match", "absolute"))
    reference[0].backward()
    return out, encoder.table.grad, reference, z.grad


@pytest.mark.parametrize("mining", MININGS)
def test_mining_equals_the_cube_of_triplets_and_its_gradient(mining):
    active = inactive = inside_margin = beyond = 0  # the draws must exercise every kind of mined triplet
    for seed in range(24):
        table, ids, values, settings = random_case(seed)
        out, grad, (loss, terms, d_pos, d_neg), reference_grad = run_both(table, ids, values, mining, **settings)
        assert len(terms) > 0, seed  # the grid leaves every case some triplets
        assert out["loss_triplet"].item() == pytest.approx(loss.item(), rel=1e-9, abs=1e-12), (seed, settings)
        assert int(out["mined_triplets"]) == len(terms) and int(out["active_triplets"]) == int((terms > 0).sum()), seed
        assert out["mean_hinge"].item() == pytest.approx(terms.mean().item(), rel=1e-9, abs=1e-12)
        assert out["distance_positive"].item() == pytest.approx(d_pos.mean().item(), rel=1e-9)
        assert out["distance_negative"].item() == pytest.approx(d_neg.mean().item(), rel=1e-9)
        assert out["active_share"].item() == pytest.approx((terms > 0).double().mean().item())
        torch.testing.assert_close(grad, reference_grad, rtol=1e-8, atol=1e-10)
        valid = cube_reference(table, values.flatten(), 0.15, 0.0, "euclidean", "batch_all")[1]  # by values alone
        assert int(out["valid_triplets"]) == len(valid)
        active, inactive = active + int((terms > 0).sum()), inactive + int((terms == 0).sum())
        # semi_hard: band triplets have a hinge in (0, margin), its fallbacks 0 or >= margin
        inside = int(((terms > 0) & (terms < settings["margin"])).sum())
        inside_margin, beyond = inside_margin + inside, beyond + len(terms) - inside
    assert active > 0 and inactive > 0 and (mining != "semi_hard" or (inside_margin > 0 and beyond > 0))


@pytest.mark.parametrize("mining", MININGS)
def test_relative_value_match_equals_the_cube_with_windows_that_scale_with_the_value(mining):
    differs = 0
    for seed in range(12):
        table, ids, values, settings = random_case(seed)
        out, grad, (loss, terms, _, _), reference_grad = run_both(table, ids, values, mining, v_thresh=0.3,
                                                                  value_match="relative", **settings)
        assert out["loss_triplet"].item() == pytest.approx(loss.item(), rel=1e-9, abs=1e-12), (seed, settings)
        assert int(out["mined_triplets"]) == len(terms), seed
        torch.testing.assert_close(grad, reference_grad, rtol=1e-8, atol=1e-10)
        absolute = cube_reference(table, values.flatten(), 0.3, 0.0, "euclidean", "batch_all")[1]
        differs += int(out["valid_triplets"]) != len(absolute)
    assert differs > 0  # the draws tell the two windows apart
    # a window of 0.1 of the larger value: 0.05 and 0.054 match, 0.07 matches neither (absolute 0.1: all three match)
    loss = TripletLoss(Lookup(TABLE), mining="batch_all", v_thresh=0.1, value_match="relative")
    values = torch.tensor([[0.05, 0.054, 0.07]])
    assert int(loss(batch_of([[0, 1, 2]], mc_value=values))["valid_triplets"]) == 2  # (0.05, 0.054, 0.07), (0.054, 0.05, 0.07)
    absolute = TripletLoss(Lookup(TABLE), mining="batch_all", v_thresh=0.1)
    assert int(absolute(batch_of([[0, 1, 2]], mc_value=values))["valid_triplets"]) == 0  # every pair a positive
    with pytest.raises(ValueError, match=r"value_match must be one of \('absolute', 'relative'\), got 'ratio'"):
        TripletLoss(Lookup(TABLE), mining="batch_all", value_match="ratio")


@pytest.mark.parametrize("mining", MININGS)
def test_mining_at_the_vep_batch_size(mining):
    # 96 frames: the 32 triplets of a VEP step, about 130,000 valid (a, p, n) at v_thresh 0.1
    g = torch.Generator().manual_seed(7)
    table = torch.randn(96, 16, generator=g, dtype=torch.float64)
    values = torch.rand(32, 3, generator=g)
    out, grad, (loss, terms, _, _), reference_grad = run_both(
        table, torch.arange(96).reshape(32, 3), values, mining, v_thresh=0.1, margin=0.2, normalize=True)
    assert int(out["valid_triplets"]) > 100_000
    assert out["loss_triplet"].item() == pytest.approx(loss.item(), rel=1e-9)
    assert int(out["mined_triplets"]) == len(terms) and int(out["active_triplets"]) == int((terms > 0).sum())
    torch.testing.assert_close(grad, reference_grad, rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("mining", MININGS)
def test_distances_exactly_at_the_band_edges(mining):
    # embeddings at integers on a line: Euclidean distances are exact integers on both sides, so
    # d_an == d_ap and d_an == d_ap + margin occur; neither edge is in the semi-hard band, and a
    # zero hinge is not active
    g = torch.Generator().manual_seed(3)
    table = F.pad(torch.randint(0, 6, (18, 1), generator=g).double(), (0, 2))
    values = torch.randint(1, 11, (6, 3), generator=g).float() / 10
    encoder = Lookup(table, dtype=torch.float64)
    out = TripletLoss(encoder, mining=mining, v_thresh=0.15, margin=2.0, distance="euclidean")(
        batch_of(torch.arange(18).reshape(6, 3), mc_value=values))
    loss, terms, _, _ = cube_reference(table, values.flatten(), 0.15, 2.0, "euclidean", mining)
    every = cube_reference(table, values.flatten(), 0.15, 2.0, "euclidean", "batch_all")[1]
    assert (every == 0).any() and (every == 2.0).any() and (every == 1.0).any()  # both edges and the band's inside
    assert out["loss_triplet"].item() == pytest.approx(loss.item(), rel=1e-12)
    assert int(out["mined_triplets"]) == len(terms) and int(out["active_triplets"]) == int((terms > 0).sum())


def test_frames_at_zero_distance_keep_the_gradient_finite():
    # a frame drawn twice: zero distances, where a Euclidean norm has no derivative
    table = torch.randn(5, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    ids = torch.tensor([[0, 0, 1], [2, 3, 4], [0, 3, 1]])
    values = torch.tensor([[0.5, 0.5, 0.9], [0.55, 0.2, 0.45], [0.5, 0.2, 0.9]])
    for distance in DISTANCES:
        encoder = Lookup(table, dtype=torch.float64)
        out = TripletLoss(encoder, distance=distance, mining="batch_all", margin=0.5)(batch_of(ids, mc_value=values))
        out["loss_triplet"].backward()
        z = table.clone().requires_grad_()
        loss = cube_reference(z[ids.flatten()], values.flatten(), 0.1, 0.5, distance, "batch_all")[0]
        loss.backward()
        assert out["loss_triplet"].item() == pytest.approx(loss.item(), rel=1e-9)
        torch.testing.assert_close(encoder.table.grad, z.grad, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("mining", MININGS)
@pytest.mark.parametrize("values", [[[0.5, 0.52, 0.47], [0.5, 0.5, 0.53]],  # all within v_thresh: no negative
                                    [[0.1, 0.3, 0.5], [0.7, 0.9, 1.0]]])  # all apart: no positive
def test_a_batch_without_valid_triplets_gives_a_zero_loss_that_steps(mining, values):
    encoder = Lookup(TABLE)
    before = encoder.table.detach().clone()
    out = TripletLoss(encoder, mining=mining, v_thresh=0.08)(batch_of([[0, 1, 2], [3, 4, 5]], mc_value=torch.tensor(values)))
    assert out["loss_triplet"].item() == 0.0 and out["loss_triplet"].requires_grad
    assert int(out["valid_triplets"]) == int(out["mined_triplets"]) == int(out["active_triplets"]) == 0
    assert math.isnan(out["distance_positive"].item()) and math.isnan(out["active_share"].item())
    optimizer = torch.optim.Adam(encoder.parameters(), lr=0.1)
    out["loss_triplet"].backward()
    optimizer.step()
    assert torch.equal(encoder.table.grad, torch.zeros_like(before)) and torch.equal(encoder.table.detach(), before)


def test_mining_settings_are_checked():
    with pytest.raises(ValueError, match=r"mining must be one of \('none', 'batch_all', 'semi_hard', 'hardest'\), got 'all'"):
        TripletLoss(Lookup(TABLE), mining="all")
    for bad in (None, 0, 0.0, 1.0, 1.5, True, "0.1"):
        with pytest.raises(ValueError, match=r"mining='hardest' needs v_thresh in \(0, 1\).*loss\.v_thresh=0\.1"):
            TripletLoss(Lookup(TABLE), mining="hardest", v_thresh=bad)
    TripletLoss(Lookup(TABLE), v_thresh=None)  # unused without mining
    with pytest.raises(ValueError, match="normalize must be true or false"):
        TripletLoss(Lookup(TABLE), normalize="yes")
    mined = TripletLoss(Lookup(TABLE), mining="batch_all")
    with pytest.raises(ValueError, match=r"batch has no 'mc_value'.*`vep values DATA --gamma 0\.95 --reset-on-reward`.*loss\.mining=none"):
        mined(batch_of([[0, 1, 2]]))
    mined.set_keys(value="v")  # the value key is configurable, as the pixel key
    assert int(mined(batch_of([[0, 1, 2], [3, 4, 5]], v=torch.tensor([[0.1, 0.15, 0.6], [0.62, 0.9, 0.2]])))["valid_triplets"]) > 0
    assert "loss_triplet" in TripletLoss(Lookup(TABLE))(batch_of([[0, 1, 2]]))  # no values needed without mining


@pytest.mark.parametrize("normalize", [False, True])
def test_without_mining_the_loss_is_eq1_on_the_sampler_triplets(normalize):
    torch.manual_seed(0)
    encoder = Lookup(torch.randn(30, 5))
    ids = torch.randperm(30).reshape(10, 3)
    out = TripletLoss(encoder, margin=0.7, normalize=normalize)(batch_of(ids, mc_value=torch.rand(10, 3)))
    z = encoder.table[ids]
    if normalize:
        z = F.normalize(z, dim=-1)
    hinge = ((z[:, 0] - z[:, 1]).pow(2).sum(-1) - (z[:, 0] - z[:, 2]).pow(2).sum(-1) + 0.7).clamp_min(0.0)
    assert set(out.keys()) == {"loss_triplet", "distance_positive", "distance_negative", "active_share"}
    assert torch.equal(out["loss_triplet"], hinge.mean())  # bit for bit, the values in the batch unused
    assert torch.equal(out["active_share"], (hinge > 0).float().mean())


def test_default_vep_mines_and_vep_eq1_keeps_the_paper_loss(capsys):
    method = get_method("vep")
    assert method.needs_values and method.sampler_kwargs == {"v_thresh": 0.1}
    loss = method.make_loss(Lookup(TABLE))
    assert (loss.mining, loss.mine_by, loss.normalize, loss.margin, loss.v_thresh, loss.distance) == (
        "batch_all", "value", True, 0.2, 0.1, "euclidean")
    eq1 = get_method("vep_eq1").make_loss(Lookup(TABLE))
    assert (eq1.mining, eq1.normalize, eq1.margin) == ("none", False, 1.0)  # the paper's Eq. 1 as written
    for name in ("vep", "vep_eq1", "tcn", "som"):
        loss = METHODS[name].make_loss(Lookup(TABLE), mining="semi_hard", v_thresh=0.05, margin=1.0)
        assert (loss.mining, loss.v_thresh, loss.margin) == ("semi_hard", 0.05, 1.0), name
    assert get_method("tcn").make_loss(Lookup(TABLE)).mining == "none"  # the baselines mine only when asked
    config = PretrainConfig.load(None, ["dataset=data", "method=tcn", "loss.mining=hardest", "loss.normalize=true"])
    config.validate()
    assert config.loss == {"mining": "hardest", "normalize": True}
    from vep_torchrl.cli import main

    assert main(["pretrain", "--list"]) == 0
    assert "TripletLoss({'mining': 'batch_all', 'distance': 'euclidean', 'normalize': True, 'margin': 0.2, 'v_thresh': 0.1})" in capsys.readouterr().out


def test_tcn_with_mining_needs_values_in_its_batch():
    from vep_torchrl import make_toy_dataset
    from vep_torchrl.samplers import TimeContrastiveSampler

    data = make_toy_dataset(num_tasks=1, episodes_per_task=2, size=36)
    loss = get_method("tcn").make_loss(ConvEncoder(in_channels=1, image_size=36, embed_dim=8), mining="batch_all")
    batch = data.as_replay_buffer(TimeContrastiveSampler(2), batch_size=8, generator=torch.Generator().manual_seed(0)).sample()
    with pytest.raises(ValueError, match="batch has no 'mc_value': the dataset holds no values"):
        loss(batch)
    data.add_values(gamma=0.95, reset_on_reward=True)
    batch = data.as_replay_buffer(TimeContrastiveSampler(2), batch_size=8, generator=torch.Generator().manual_seed(0)).sample()
    assert torch.isfinite(loss(batch)["loss_triplet"])


def test_mining_on_a_method_without_values_is_refused_before_the_run_starts(tmp_path):
    from vep_torchrl import make_toy_dataset
    from vep_torchrl.pretrain import PretrainConfig, Pretrainer

    make_toy_dataset(num_tasks=2, episodes_per_task=3, size=36, path=tmp_path / "toy")
    config = PretrainConfig(dataset=str(tmp_path / "toy"), method="tcn", run_dir=str(tmp_path / "run"), steps=2,
                            loss={"mining": "batch_all"})
    with pytest.raises(ValueError, match=r"method 'tcn' with loss.mining=batch_all needs Monte Carlo values"):
        Pretrainer(config)
    assert not (tmp_path / "run").exists()  # nothing written


def time_masks(episode, step, d_thresh, neg_radius):
    """Positive pairs and negatives by time, pair by pair in Python."""
    n = len(episode)
    pos = torch.zeros(n, n, dtype=torch.bool)
    neg = torch.zeros(n, n, dtype=torch.bool)
    for a, b in itertools.product(range(n), repeat=2):
        same = int(episode[a]) == int(episode[b])
        gap = abs(int(step[a]) - int(step[b]))
        pos[a, b] = a != b and same and gap <= d_thresh
        neg[a, b] = not same or gap > neg_radius
    return pos, neg


def masked_cube(z, pos, neg, margin, distance, mining):
    """cube_reference with given masks: the values are made so that their gaps reproduce them
    is impossible in general, so the cube is rebuilt here from the masks directly."""
    d = pair_distance(z[:, None], z[None, :], distance)
    hinge = (d[:, :, None] - d[:, None, :] + margin).clamp_min(0)
    if mining == "batch_all":
        triplets = (pos[:, :, None] & neg[:, None, :]).nonzero()
        terms = hinge[triplets[:, 0], triplets[:, 1], triplets[:, 2]]
        return terms[terms > 0].mean() if (terms > 0).any() else hinge.sum() * 0, terms
    triplets = torch.tensor(
        [(a, int(torch.where(pos[a], d[a], -math.inf).argmax()), int(torch.where(neg[a], d[a], math.inf).argmin()))
         for a in range(len(z)) if pos[a].any() and neg[a].any()], dtype=torch.long).reshape(-1, 3)
    terms = hinge[triplets[:, 0], triplets[:, 1], triplets[:, 2]]
    return terms.mean(), terms


@pytest.mark.parametrize("mining", ["batch_all", "hardest"])
def test_mining_by_time_equals_the_cube_over_episode_and_step_pairs(mining):
    for seed in range(12):
        g = torch.Generator().manual_seed(seed)
        table = torch.randn(18, 4, generator=g, dtype=torch.float64)
        episode = torch.randint(0, 3, (6, 3), generator=g)
        step = torch.randint(0, 8, (6, 3), generator=g)
        d_thresh, neg_radius = 1 + seed % 3, [None, 4][seed % 2]
        encoder = Lookup(table, dtype=torch.float64)
        loss = TripletLoss(encoder, mining=mining, mine_by="time", d_thresh=d_thresh, neg_radius=neg_radius, margin=0.5)
        out = loss(batch_of(torch.arange(18).reshape(6, 3), episode=episode, step=step))  # no values needed
        out["loss_triplet"].backward()
        z = table.clone().requires_grad_()
        pos, neg = time_masks(episode.flatten(), step.flatten(), d_thresh, neg_radius or d_thresh)
        reference, terms = masked_cube(z, pos, neg, 0.5, "squared_euclidean", mining)
        reference.backward()
        assert int(out["valid_triplets"]) == int((pos[:, :, None] & neg[:, None, :]).sum())
        assert int(out["mined_triplets"]) == len(terms) > 0, seed
        assert out["loss_triplet"].item() == pytest.approx(reference.item(), rel=1e-9), seed
        torch.testing.assert_close(encoder.table.grad, z.grad, rtol=1e-8, atol=1e-10)


def test_mining_by_time_settings_and_missing_keys_are_named():
    for bad in (0, 1.5, True, None):
        with pytest.raises(ValueError, match=r"mine_by='time' needs d_thresh.*an integer >= 1"):
            TripletLoss(Lookup(TABLE), mining="batch_all", mine_by="time", d_thresh=bad)
    with pytest.raises(ValueError, match=r"neg_radius must be an integer >= d_thresh=3"):
        TripletLoss(Lookup(TABLE), mining="batch_all", mine_by="time", d_thresh=3, neg_radius=2)
    with pytest.raises(ValueError, match=r"mine_by must be one of \('value', 'time'\), got 'episode'"):
        TripletLoss(Lookup(TABLE), mining="batch_all", mine_by="episode")
    loss = TripletLoss(Lookup(TABLE), mining="batch_all", mine_by="time", d_thresh=2)
    with pytest.raises(ValueError, match=r"by their episodes and time steps and the batch has no 'step'.*loss\.mining=none"):
        loss(batch_of([[0, 1, 2]], episode=torch.zeros(1, 3, dtype=torch.long)))


def test_tcn_mined_by_time_trains_on_data_without_values(tmp_path):
    from vep_torchrl import make_toy_dataset
    from vep_torchrl.pretrain import Pretrainer

    make_toy_dataset(num_tasks=2, episodes_per_task=3, size=36, path=tmp_path / "toy")
    config = PretrainConfig(dataset=str(tmp_path / "toy"), method="tcn", run_dir=str(tmp_path / "run"), steps=3,
                            batch_size=8, loss={"mining": "batch_all", "mine_by": "time", "d_thresh": 2, "normalize": True,
                                                "margin": 0.2})
    summary = Pretrainer(config).run()
    assert summary["steps"] == 3 and math.isfinite(summary["final"]["loss_triplet"]) and summary["final"]["mined_triplets"] > 0


def pair_loss_reference(table, values, v_thresh, pos_margin, neg_margin):
    """The margin pair loss over every ordered pair of frames, labelled by value, in Python."""
    norm = F.normalize(torch.as_tensor(table, dtype=torch.float64), dim=-1).tolist()
    flat = values.flatten().tolist()
    pos, neg = [], []
    for i, j in itertools.permutations(range(len(flat)), 2):
        d = math.dist(norm[i], norm[j])
        if abs(flat[i] - flat[j]) <= v_thresh:
            pos.append(max(0.0, d - pos_margin))
        else:
            neg.append(max(0.0, neg_margin - d))

    def mean_nonzero(xs):
        nz = [x for x in xs if x > 0]
        return sum(nz) / max(len(nz), 1)

    return mean_nonzero(pos), mean_nonzero(neg)


def test_pair_loss_matched_by_value_equals_its_pairs():
    from vep_torchrl.losses import ContrastiveLoss

    for seed in range(6):
        g = torch.Generator().manual_seed(seed)
        shape = [(4, 3), (2, 2, 3)][seed % 2]
        n = math.prod(shape)
        table = torch.randn(n, 3, generator=g, dtype=torch.float64)
        values = torch.randint(1, 11, shape, generator=g).double() / 10  # ties and gaps at v_thresh
        out = ContrastiveLoss(Lookup(table, dtype=torch.float64), pos_margin=0.05, match="value", v_thresh=0.2)(
            batch_of(torch.arange(n).reshape(shape), mc_value=values))
        pos, neg = pair_loss_reference(table, values, 0.2, 0.05, 1.0)
        assert out["loss_positive_pairs"].item() == pytest.approx(pos, rel=1e-9)
        assert out["loss_negative_pairs"].item() == pytest.approx(neg, rel=1e-9)
    with pytest.raises(ValueError, match="match must be 'sample'"):
        ContrastiveLoss(Lookup(TABLE), match="values")
    with pytest.raises(ValueError, match=r"match='value' needs v_thresh in \(0, 1\)"):
        ContrastiveLoss(Lookup(TABLE), match="value", v_thresh=0)
    with pytest.raises(ValueError, match=r"batch has no 'mc_value'.*loss\.match=sample"):
        ContrastiveLoss(Lookup(TABLE), match="value")(batch_of([[0, 1, 2]]))
