"""Sampling frequencies against the log-probabilities, MNN on hand-made examples."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from scipy.stats import chisquare

from common import sampling


def _chi2_pvalue(observed: torch.Tensor, probs: torch.Tensor) -> float:
    expected = probs.double() / probs.double().sum() * observed.sum()
    return float(chisquare(observed.numpy(), expected.numpy()).pvalue)


def test_keypoint_sets_follow_log_prob_with_multiplicities():
    """Ordered sets of N = 2 draws from a 2x3 heat map: the frequency of each of the
    36 sets agrees with exp(keypoint_log_prob), duplicates (x, x) included."""
    g = torch.Generator().manual_seed(0)
    logits = torch.tensor([[[0.5, -1.0, 2.0], [0.0, 1.0, -0.5]]])  # (1, 2, 3)
    log_density = sampling.keypoint_log_density(logits)
    assert torch.allclose(log_density.exp().sum(), torch.tensor(1.0))
    idx = sampling.sample_keypoints(log_density, 200000, 2, g)  # (1, S, 2)
    codes = idx[0, :, 0] * 6 + idx[0, :, 1]
    observed = torch.bincount(codes, minlength=36).double()
    sets = torch.tensor(list(itertools.product(range(6), repeat=2)))  # (36, 2)
    probs = sampling.keypoint_log_prob(log_density, sets.unsqueeze(0))[0].exp()
    assert torch.allclose(probs.sum(), torch.tensor(1.0))
    # A duplicate is counted twice: log P({x, x}) = 2 log P(x).
    p = log_density[0].exp()
    assert probs[2 * 6 + 2].item() == pytest.approx(p[2].item() ** 2, rel=1e-5)
    assert _chi2_pvalue(observed, probs.double()) > 1e-3


def test_keypoint_draws_keep_to_the_support_renormalised():
    """``sampling.candidates=test``: draws only from the support, with frequencies
    exp(L) / sum of exp(L) over the support, worked out by hand."""
    g = torch.Generator().manual_seed(2)
    logits = torch.tensor([[[0.5, -1.0, 2.0], [0.0, 1.0, -0.5]]])  # (1, 2, 3)
    support = torch.tensor([[[True, False, True], [False, True, False]]])
    log_density = sampling.keypoint_log_density(logits, support)
    inside = [0, 2, 4]
    z = sum(math.exp(v) for v in (0.5, 2.0, 1.0))
    for i, v in zip(inside, (0.5, 2.0, 1.0), strict=True):
        assert log_density[0, i].exp().item() == pytest.approx(math.exp(v) / z)
    assert torch.isneginf(log_density[0, [1, 3, 5]]).all()
    idx = sampling.sample_keypoints(log_density, 60000, 1, g)  # (1, S, 1)
    observed = torch.bincount(idx.flatten(), minlength=6).double()
    assert observed[[1, 3, 5]].sum() == 0
    assert _chi2_pvalue(observed[inside], log_density[0, inside].exp()) > 1e-3
    # The gradient of a draw's log-probability ignores the pixels outside.
    lg = logits.clone().requires_grad_(True)
    ld = sampling.keypoint_log_density(lg, support)
    sampling.keypoint_log_prob(ld, torch.tensor([[[2, 2, 4]]])).sum().backward()
    assert (lg.grad[support.logical_not()] == 0).all()
    # An empty support keeps every pixel (finite log-probabilities).
    empty = sampling.keypoint_log_density(logits, torch.zeros_like(support))
    torch.testing.assert_close(empty, sampling.keypoint_log_density(logits))


def _frozen_and_plain_gradients(logits, support, weights):
    """Gradients of ``sum(weights * log P)`` over the support, both ways."""
    out = []
    for freeze in (False, True):
        x = logits.clone().requires_grad_(True)
        ld = sampling.keypoint_log_density(x, support, freeze)
        kept = ld.masked_fill(~support.flatten(1), 0.0)
        (grad,) = torch.autograd.grad((weights.flatten(1) * kept).sum(), x)
        out.append((ld.detach(), grad))
    return out


def test_freeze_spread_keeps_the_values_and_projects_the_gradient():
    """Same log-densities; the gradient is the plain one with its components along
    the constant and along the standardised logits z removed over the support,
    computed here by explicit projection (z'z = n with the population std)."""
    g = torch.Generator().manual_seed(5)
    logits = 3.0 * torch.randn(2, 5, 7, generator=g)
    support = torch.rand(2, 5, 7, generator=g) < 0.6
    weights = torch.randn(2, 5, 7, generator=g)
    (plain, g_plain), (frozen, g_frozen) = _frozen_and_plain_gradients(
        logits, support, weights
    )
    assert torch.allclose(plain, frozen, atol=1e-6)
    for b in range(2):
        keep = support[b].flatten()
        gp, gf = g_plain[b].flatten()[keep], g_frozen[b].flatten()[keep]
        v = logits[b].flatten()[keep]
        n = len(v)
        z = (v - v.mean()) / v.std(correction=0)
        expected = gp - gp.mean() - z * (z @ gp) / n
        assert torch.allclose(gf, expected, atol=1e-5)
        assert not torch.allclose(gf, gp, atol=1e-3)
        # Off the support nothing flows, as without the freeze.
        assert g_frozen[b].flatten()[~keep].abs().max() == 0


def test_freeze_spread_leaves_no_gradient_along_sharpening():
    """d/da of any function of log P(a L) at a = 1 is zero when frozen; not when
    plain (the whole image as support)."""
    g = torch.Generator().manual_seed(6)
    logits = torch.randn(1, 4, 6, generator=g)
    target = torch.randn(1, 24, generator=g)
    for freeze, vanishes in ((True, True), (False, False)):
        a = torch.ones((), requires_grad=True)
        ld = sampling.keypoint_log_density(a * logits, None, freeze)
        (da,) = torch.autograd.grad((target * ld).sum(), a)
        assert (abs(float(da)) < 1e-5) == vanishes


def test_spread_fixes_the_standard_deviation_over_the_support():
    """spread=T: over the support, log P is log_softmax(T z) with z the logits
    standardised there (population std), computed here in numpy; the result is
    the same for a L + b (a > 0), so no gradient flows along sharpening or
    shifting, and off the support it is -inf."""
    g = torch.Generator().manual_seed(7)
    logits = 2.5 * torch.randn(2, 4, 6, generator=g)
    support = torch.rand(2, 4, 6, generator=g) < 0.5
    T = 0.7
    ld = sampling.keypoint_log_density(logits, support, spread=T)
    for b in range(2):
        keep = support[b].flatten().numpy()
        v = logits[b].flatten().numpy()[keep].astype(np.float64)
        z = T * (v - v.mean()) / v.std()
        expected = z - np.log(np.exp(z).sum())
        np.testing.assert_allclose(ld[b].numpy()[keep], expected, atol=1e-5)
        assert np.isneginf(ld[b].numpy()[~keep]).all()
    scaled = sampling.keypoint_log_density(3.0 * logits - 1.5, support, spread=T)
    torch.testing.assert_close(scaled, ld)
    target = torch.randn(2, 24, generator=g).masked_fill(~support.flatten(1), 0.0)
    a = torch.ones((), requires_grad=True)
    c = torch.zeros((), requires_grad=True)
    out = sampling.keypoint_log_density(a * logits + c, support, spread=T)
    da, dc = torch.autograd.grad(
        (target * out.masked_fill(out.isinf(), 0)).sum(), (a, c)
    )
    assert abs(float(da)) < 1e-5 and abs(float(dc)) < 1e-5
    x = logits.clone().requires_grad_(True)
    out = sampling.keypoint_log_density(x, support, spread=T)
    (gx,) = torch.autograd.grad((target * out.masked_fill(out.isinf(), 0)).sum(), x)
    assert gx.abs().max() > 1e-3  # the ranking still trains


def test_keypoint_log_prob_is_sum_over_draws():
    log_density = torch.log_softmax(torch.randn(1, 10), dim=1)
    idx = torch.tensor([[[3, 3, 7, 0]]])
    expected = 2 * log_density[0, 3] + log_density[0, 7] + log_density[0, 0]
    assert sampling.keypoint_log_prob(log_density, idx).item() == pytest.approx(
        expected.item()
    )


def test_keypoint_draws_without_replacement_follow_plackett_luce():
    """Gumbel top-k over a 2x3 heat map with a 5-pixel support, N = 2: each of
    the 20 ordered pairs of distinct pixels comes up with the frequency
    exp(keypoint_log_prob(replacement=False)); the probabilities are checked by
    hand (P(a then b) = p_a p_b / (1 - p_a)) and sum to 1 over the enumeration."""
    g = torch.Generator().manual_seed(3)
    logits = torch.tensor([[[0.5, -1.0, 2.0], [0.0, 1.0, -0.5]]])  # (1, 2, 3)
    support = torch.tensor([[[True, True, True], [False, True, True]]])
    log_density = sampling.keypoint_log_density(logits, support)
    idx = sampling.sample_keypoints(log_density, 200000, 2, g, replacement=False)
    assert idx.shape == (1, 200000, 2)
    assert (idx[0, :, 0] != idx[0, :, 1]).all()
    inside = [0, 1, 2, 4, 5]
    pairs = torch.tensor(list(itertools.permutations(inside, 2)))  # (20, 2)
    probs = sampling.keypoint_log_prob(
        log_density, pairs.unsqueeze(0), replacement=False
    )[0].exp()
    p = log_density[0].exp()
    for (a, b), q in zip(pairs.tolist(), probs.tolist(), strict=True):
        assert q == pytest.approx((p[a] * p[b] / (1 - p[a])).item(), rel=1e-5)
    assert probs.sum().item() == pytest.approx(1.0, abs=1e-6)
    codes = idx[0, :, 0] * 6 + idx[0, :, 1]
    observed = torch.bincount(codes, minlength=36).double()
    pair_codes = pairs[:, 0] * 6 + pairs[:, 1]
    assert observed.sum() == observed[pair_codes].sum()
    assert _chi2_pvalue(observed[pair_codes], probs.double()) > 1e-3


def test_plackett_luce_gradient_and_a_sample_of_the_whole_support():
    """The enumerated probabilities of ordered triples sum to 1 for any logits, so
    their gradient is 0; a request for more pixels than the support holds draws
    the whole support (every order of 3 pixels, probabilities summing to 1) with
    a finite gradient."""
    logits = torch.tensor([[0.3, -0.7, 1.1, 0.2]], requires_grad=True)  # (1, 4)
    ld = sampling.keypoint_log_density(logits)
    triples = torch.tensor(list(itertools.permutations(range(4), 3)))  # (24, 3)
    total = sampling.keypoint_log_prob(ld, triples[None], replacement=False).exp()
    total.sum().backward()
    assert total.sum().item() == pytest.approx(1.0, abs=1e-6)
    assert logits.grad.abs().max().item() < 1e-6

    lg = logits.detach().clone().requires_grad_(True)
    support = torch.tensor([[True, False, True, True]])
    ld = sampling.keypoint_log_density(lg, support)
    idx = sampling.sample_keypoints(ld, 5, 10, replacement=False)
    assert idx.shape == (1, 5, 3)
    assert sorted(idx[0, 0].tolist()) == [0, 2, 3]
    orders = torch.tensor(list(itertools.permutations([0, 2, 3])))  # (6, 3)
    logp = sampling.keypoint_log_prob(ld, orders[None], replacement=False)
    assert logp.exp().sum().item() == pytest.approx(1.0, abs=1e-6)
    logp[0, 0].backward()
    assert torch.isfinite(lg.grad).all()
    # With the whole support drawn, P(order) = p_a p_b / (1 - p_a) * 1.
    p = ld[0].exp()
    expected = (p[0] * p[2] / (1 - p[0])).log().item()
    assert logp[0, 0].item() == pytest.approx(expected, rel=1e-5)


def test_match_sets_follow_log_prob():
    g = torch.Generator().manual_seed(1)
    dist = torch.tensor([0.2, 0.9, 0.5, 1.3])
    draws = sampling.sample_matches(dist, 100000, 2, g)  # (S, 2)
    assert draws.shape == (100000, 2)
    observed = torch.bincount(draws[:, 0] * 4 + draws[:, 1], minlength=16).double()
    sets = torch.tensor(list(itertools.product(range(4), repeat=2)))  # (16, 2)
    probs = sampling.match_log_prob(dist, sets).exp()
    # softmax(-d) by hand for one set.
    z = sum(math.exp(-d) for d in dist.tolist())
    assert probs[1 * 4 + 1].item() == pytest.approx((math.exp(-0.9) / z) ** 2)
    assert _chi2_pvalue(observed, probs.double()) > 1e-3


def test_batched_match_sampling_shapes_and_empty():
    dist = torch.rand(5, 7)
    assert sampling.sample_matches(dist, 3, 4).shape == (5, 3, 4)
    assert sampling.sample_matches(torch.zeros(0), 3, 0).shape == (3, 0)
    assert sampling.num_match_draws(7, 0.5) == 3
    assert sampling.num_match_draws(1, 0.5) == 0


class _TorchCalls(torch.overrides.TorchFunctionMode):
    """Records the name of every torch function and tensor method called."""

    def __init__(self) -> None:
        super().__init__()
        self.names: list[str] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        self.names.append(getattr(func, "__name__", str(func)))
        return func(*args, **(kwargs or {}))


def test_sampling_on_full_resolution_map_is_one_call():
    """600 draws x 3 samples from a 1000x1500 map: one multinomial call on the
    map's device for all of them, a handful of torch calls in all, and no copy
    to the host (no .cpu(), .numpy(), .item(), .tolist()); a loop per draw or a
    CPU copy of the map fails here. Speed itself is the benchmark's business."""
    log_density = sampling.keypoint_log_density(torch.randn(1, 1000, 1500))
    with _TorchCalls() as calls:
        idx = sampling.sample_keypoints(log_density, 3, 600)
    assert calls.names.count("multinomial") == 1, calls.names
    assert not {"cpu", "numpy", "item", "tolist", "to"} & set(calls.names)
    assert len(calls.names) < 10, calls.names
    assert idx.shape == (1, 3, 600)
    assert int(idx.max()) < 1000 * 1500
    kpts = sampling.index_to_pixel(idx, 1500)
    assert kpts[..., 0].max() < 1500 and kpts[..., 1].max() < 1000


def test_index_to_pixel():
    kpts = sampling.index_to_pixel(torch.tensor([0, 4, 7]), width=4)
    assert kpts.tolist() == [[0.0, 0.0], [0.0, 1.0], [3.0, 1.0]]


def _unit(v):
    v = torch.tensor(v, dtype=torch.float32)
    return v / v.norm(dim=-1, keepdim=True)


def test_mutual_nearest_neighbours_by_hand():
    desc0 = _unit([[1.0, 0.0], [0.0, 1.0], [0.7, 0.7], [1.0, 0.05]])
    desc1 = _unit([[0.0, 1.0], [1.0, 0.1], [-1.0, 0.0]])
    m = sampling.mutual_nearest_neighbours(desc0, desc1)
    # desc0[0] and desc0[3] both have desc1[1] as nearest neighbour, which picks the
    # closer desc0[3]; desc0[2] prefers desc1[0], which prefers desc0[1].
    d = sampling.descriptor_distances(desc0, desc1)
    nn01 = d.argmin(1)
    nn10 = d.argmin(0)
    expected = [(i, int(nn01[i])) for i in range(4) if int(nn10[nn01[i]]) == i]
    assert list(zip(m.idx0.tolist(), m.idx1.tolist(), strict=True)) == expected
    assert expected == [(1, 0), (3, 1)]
    assert torch.allclose(m.dist, d[m.idx0, m.idx1])
    # Ratio: first / second nearest neighbour distance in image 1.
    row = d[3].sort().values
    assert m.ratio[1].item() == pytest.approx((row[0] / row[1]).item())


def test_duplicate_keypoints_match_once_and_distances_stay_differentiable():
    desc0 = _unit([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]).requires_grad_(True)
    desc1 = _unit([[1.0, 0.0], [0.0, 1.0]])
    m = sampling.mutual_nearest_neighbours(desc0, desc1)
    assert m.idx0.tolist() == [0, 2]
    (g,) = torch.autograd.grad(
        sampling.match_log_prob(m.dist, torch.tensor([[0, 1]])).sum(), desc0
    )
    assert torch.isfinite(g).all()


def test_mnn_empty_inputs():
    m = sampling.mutual_nearest_neighbours(torch.zeros(0, 4), torch.randn(3, 4))
    assert len(m) == 0
    bare = sampling.mutual_nearest_neighbours(
        torch.zeros(0, 4), torch.randn(3, 4), ratio=False
    )
    assert len(bare) == 0 and bare.ratio is None


def test_mnn_equals_argmin_of_the_distance_matrix_both_ways_with_copies():
    """The matches equal the definition computed a second way: argmin of the
    distance matrix along each axis, first index on ties, with several pixels
    present two or three times in both images (as i.i.d. draws give)."""
    g = torch.Generator().manual_seed(3)
    base = torch.nn.functional.normalize(torch.randn(400, 8, generator=g), dim=1)
    idx0 = torch.randint(0, 400, (350,), generator=g)  # repeats: copies
    idx1 = torch.randint(0, 400, (330,), generator=g)
    desc0 = base[idx0]
    desc1 = torch.nn.functional.normalize(
        base[idx1] + 0.05 * torch.randn(330, 8, generator=g), dim=1
    )
    desc1[100:130] = desc1[:30]  # exact copies in image 1 too
    d = sampling.descriptor_distances(desc0, desc1)
    nn01, nn10 = d.argmin(1), d.argmin(0)
    expected = [(i, int(nn01[i])) for i in range(350) if int(nn10[nn01[i]]) == i]
    m = sampling.mutual_nearest_neighbours(desc0, desc1)
    assert len(expected) > 100
    assert list(zip(m.idx0.tolist(), m.idx1.tolist(), strict=True)) == expected
    assert len(set(m.idx1.tolist())) == len(m)
    # Handed its similarities (as the marginal credit's caller does), the same
    # matches and ratios, and the similarities left as they were.
    near = sampling.nearest(desc0, desc1)
    before = near.sim.clone()
    shared = sampling.mutual_nearest_neighbours(desc0, desc1, near=near)
    assert torch.equal(shared.idx0, m.idx0) and torch.equal(shared.idx1, m.idx1)
    assert torch.equal(shared.ratio, m.ratio) and torch.equal(near.sim, before)


def test_mnn_distances_and_gradient_equal_the_full_matrix_ones():
    """Only the matches' distances carry a graph: values and gradients equal those
    taken through the whole distance matrix (the second method, by autograd), and
    ``ratio=False`` changes nothing but the ratio."""
    g = torch.Generator().manual_seed(0)
    base = torch.randn(300, 16, generator=g)
    desc0 = torch.nn.functional.normalize(base, dim=1).requires_grad_(True)
    noisy = base[torch.randperm(300, generator=g)[:250]]
    desc1 = torch.nn.functional.normalize(
        noisy + 0.5 * torch.randn(250, 16, generator=g), dim=1
    ).requires_grad_(True)
    weights = torch.rand(300, generator=g)
    m = sampling.mutual_nearest_neighbours(desc0, desc1)
    assert len(m) > 50
    full = sampling.descriptor_distances(desc0, desc1)[m.idx0, m.idx1]
    assert torch.allclose(m.dist, full, atol=1e-6)
    grads = [
        torch.autograd.grad((d * weights[m.idx0]).sum(), (desc0, desc1))
        for d in (m.dist, full)
    ]
    for a, b in zip(*grads, strict=True):
        assert torch.allclose(a, b, atol=1e-5)
    bare = sampling.mutual_nearest_neighbours(desc0, desc1, ratio=False)
    assert bare.ratio is None
    assert torch.equal(bare.idx0, m.idx0) and torch.equal(bare.idx1, m.idx1)
    assert torch.equal(bare.dist, m.dist)


def test_ratio_second_neighbour_is_a_distinct_keypoint_by_hand():
    """Key points are drawn with replacement: image 1 holds pixel (10, 10) twice
    and its neighbour (12, 11). The second neighbour of a match must be a
    different key point outside the test procedure's NMS window of the first
    (radius 4), as at test time; descriptors alone give the copy, ratio 1."""
    desc0 = _unit([[1.0, 0.0, 0.0]])
    desc1 = _unit([[1.0, 0.1, 0.0], [1.0, 0.1, 0.0], [1.0, 0.15, 0.0], [0.5, 1.0, 0.0]])
    kpts1 = torch.tensor([[10.0, 10.0], [10.0, 10.0], [12.0, 11.0], [30.0, 10.0]])
    m = sampling.mutual_nearest_neighbours(desc0, desc1, kpts1)
    assert m.idx0.tolist() == [0] and m.idx1.tolist() == [0]
    d = sampling.descriptor_distances(desc0, desc1)[0]
    assert m.ratio[0].item() == pytest.approx((d[0] / d[3]).item())
    assert m.ratio[0].item() < 0.5
    # Nothing outside the window: no second neighbour, ratio 1 (as for M = 1).
    alone = sampling.mutual_nearest_neighbours(desc0, desc1[:3], kpts1[:3])
    assert alone.ratio.tolist() == [1.0]


def test_per_point_terms_sum_to_the_log_probability():
    log_density = torch.log_softmax(torch.randn(2, 50), -1)
    idx = torch.stack([torch.randperm(50)[:20] for _ in range(6)]).view(2, 3, 20)
    for replacement in (True, False):
        terms = sampling.keypoint_log_prob(log_density, idx, replacement, True)
        total = sampling.keypoint_log_prob(log_density, idx, replacement)
        assert terms.shape == (2, 3, 20)
        assert torch.allclose(terms.sum(-1), total, atol=1e-5)


def test_plackett_luce_on_a_sparse_support_equals_the_full_width_formula():
    """A 3000-of-300k-pixel support (``candidates=rank``): draws stay on it and are
    distinct, and their terms and gradient equal the whole-image formula in float64,
    ``log P(x_j) - log(sum of P over the pixels not yet drawn)``, written out."""
    torch.manual_seed(0)
    H, W, n = 60, 500, 3000
    logits = torch.randn(1, H, W, dtype=torch.float64, requires_grad=True)
    support = torch.zeros(1, H * W, dtype=torch.bool)
    support[0, torch.randperm(H * W)[:n]] = True
    support = support.view(1, H, W)
    ld = sampling.keypoint_log_density(logits, support)
    g = torch.Generator().manual_seed(1)
    idx = sampling.sample_keypoints(ld, 3, 200, g, replacement=False)  # (1, 3, 200)
    assert support.flatten()[idx.flatten()].all()
    assert all(len(set(row.tolist())) == 200 for row in idx[0])
    terms = sampling.keypoint_log_prob(ld, idx, replacement=False, per_point=True)
    (grad,) = torch.autograd.grad(terms.sum(), logits)

    x = logits.detach().clone().requires_grad_(True)
    p = sampling.keypoint_log_density(x, support)[0].exp()  # (H * W,)
    expected = []
    for row in idx[0].tolist():
        left = p.clone()
        for j in row:
            expected.append(torch.log(p[j]) - torch.log(left.sum()))
            left = torch.cat([left[:j], left.new_zeros(1), left[j + 1 :]])
    expected = torch.stack(expected).view(1, 3, 200)
    (expected_grad,) = torch.autograd.grad(expected.sum(), x)
    torch.testing.assert_close(terms, expected)
    torch.testing.assert_close(grad, expected_grad)
