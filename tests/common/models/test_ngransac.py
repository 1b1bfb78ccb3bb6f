"""The NG-RANSAC network: the public weights load strictly and guide towards inliers,
the forward pass agrees with a numpy re-derivation, save/load round trips, and the
initialisation target and KL loss agree with independent computations."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch

from common.geometry import essential_from_pose, sampson_error_sq
from common.models.ngransac import (
    NGRansacNet,
    init_kl_loss,
    init_target_log_weights,
    load_ngransac,
    ngransac_inputs,
    sampson_error_sq_torch,
    save_ngransac,
)
from tests.helpers.scenes import synthetic_matches

WEIGHTS = Path(__file__).resolve().parents[3] / ".." / "shared" / "weights"
PUBLIC = [
    WEIGHTS / "ngransac_weights_e2e_E_rs_r0.80_.net",
    WEIGHTS / "ngransac_weights_e2e_E_r1.00_.net",
]


def random_inputs(B: int, K: int, seed: int = 0) -> torch.Tensor:
    g = np.random.default_rng(seed)
    pts0 = g.normal(0, 0.4, (B, K, 2))
    pts1 = g.normal(0, 0.4, (B, K, 2))
    return ngransac_inputs(pts0, pts1, g.uniform(0.5, 1.0, (B, K)))


def numpy_forward(state: dict, x: np.ndarray, blocks: int = 12) -> np.ndarray:
    """CNNet.forward re-derived in numpy (eval-mode BatchNorm) for ``(K, 5)`` input."""

    def conv(name, h):
        W = state[f"{name}.weight"].double().numpy()[:, :, 0, 0]
        return h @ W.T + state[f"{name}.bias"].double().numpy()

    def inorm(h):  # over the K correspondences, biased variance, eps 1e-5
        return (h - h.mean(0)) / np.sqrt(h.var(0) + 1e-5)

    def bnorm(name, h):
        p = {k: state[f"{name}.{k}"].double().numpy() for k in ("weight", "bias")}
        m = state[f"{name}.running_mean"].double().numpy()
        v = state[f"{name}.running_var"].double().numpy()
        return (h - m) / np.sqrt(v + 1e-5) * p["weight"] + p["bias"]

    relu = lambda h: np.maximum(h, 0.0)  # noqa: E731
    h = relu(conv("p_in", x))
    for i in range(blocks):
        res = h
        h = relu(bnorm(f"{i}s1", inorm(conv(f"{i}s0", h))))
        h = relu(bnorm(f"{i}s3", inorm(conv(f"{i}s2", h))))
        h = h + res
    z = conv("p_out", h)[:, 0]
    log_w = -np.logaddexp(0.0, -z)  # logsigmoid
    return log_w - np.logaddexp.reduce(log_w)


@pytest.mark.parametrize("path", PUBLIC, ids=lambda p: p.name)
def test_public_weights_load_strictly_and_normalise(path):
    raw = torch.load(path, map_location="cpu", weights_only=True)
    assert len(raw) == 172
    model = load_ngransac(path)
    assert not model.training
    state = model.state_dict()
    assert list(state) == list(raw)  # same names, same order
    assert all(torch.equal(state[k], raw[k]) for k in raw)
    with torch.no_grad():
        log_w = model(random_inputs(2, 300))
    assert log_w.shape == (2, 300)
    assert torch.isfinite(log_w).all()
    torch.testing.assert_close(
        torch.logsumexp(log_w, 1), torch.zeros(2), atol=1e-5, rtol=0
    )


def test_forward_matches_numpy_rederivation():
    model = load_ngransac(PUBLIC[0]).double()
    x = random_inputs(1, 150, seed=1).double()
    with torch.no_grad():
        got = model(x)[0].numpy()
    expected = numpy_forward(model.state_dict(), x[0, :, :, 0].T.numpy())
    np.testing.assert_allclose(got, expected, atol=1e-9)


def test_both_input_layouts_agree():
    model = load_ngransac(PUBLIC[1])
    x = random_inputs(3, 64, seed=2)  # (B, 5, K, 1)
    with torch.no_grad():
        a = model(x)
        b = model(x[..., 0].transpose(1, 2))  # (B, K, 5)
    torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="K >= 2"):
        model(x[:, :, :1])
    with pytest.raises(ValueError, match=r"\(B, 5, K, 1\)"):
        model(torch.zeros(1, 4, 10, 1))


@pytest.mark.parametrize("path", PUBLIC, ids=lambda p: p.name)
def test_public_weights_put_mass_on_inliers(path):
    """Trained on real SIFT matches, the public networks must rank synthetic inliers
    above uniform outliers: a check of the whole architecture with real weights."""
    model = load_ngransac(path)
    pts0, pts1, _, _, inlier = synthetic_matches(400, 0.5, seed=3)
    ratio = np.random.default_rng(0).uniform(0.6, 0.95, 400)
    with torch.no_grad():
        log_w = model(ngransac_inputs(pts0, pts1, ratio))[0].numpy()
    auc = (log_w[inlier][:, None] > log_w[~inlier][None]).mean()
    assert auc > 0.8
    # Half the matches, over 93% of the mass (0.96 and 0.99 here; dropping the ReLU
    # after p_in, a plausible slip, gives 0.88).
    assert np.exp(log_w[inlier]).sum() > 0.93


def test_batchnorm_train_and_eval_modes_agree_on_public_weights():
    """InstanceNorm before every BatchNorm makes the batch statistics ~(0, 1) for any
    batch size, and the public running statistics are (0, 1): the mode barely
    matters (log weights within 0.02), so the public test's eval() and training's
    train() see the same network."""
    model = load_ngransac(PUBLIC[0])
    x = random_inputs(3, 200, seed=4)
    with torch.no_grad():
        eval_out = model(x)
        trained = copy.deepcopy(model).train()
        for B in (1, 3):
            train_out = trained(x[:B])
            torch.testing.assert_close(train_out, eval_out[:B], atol=2e-2, rtol=0)


def test_save_load_round_trip(tmp_path):
    torch.manual_seed(0)
    model = NGRansacNet()
    with torch.no_grad():  # non-trivial running statistics, as after training
        for name, buf in model.named_buffers():
            if "running" in name:
                buf.uniform_(0.5, 1.5)
    model.eval()
    path = tmp_path / "weights.net"
    save_ngransac(model, path)
    # The public files' format: torch's legacy pickle of a plain state dict.
    assert path.read_bytes()[:2] == PUBLIC[0].read_bytes()[:2] == b"\x80\x02"
    loaded = load_ngransac(path)
    x = random_inputs(2, 100, seed=5)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x), model(x), atol=0, rtol=0)
    assert not (tmp_path / "weights.net.tmp").exists()


def test_load_errors_name_file_and_key(tmp_path):
    state = torch.load(PUBLIC[0], map_location="cpu", weights_only=True)
    missing = dict(state)
    del missing["5s2.weight"]
    torch.save(missing, tmp_path / "missing.net")
    with pytest.raises(ValueError, match=r"missing\.net.*missing key\(s\) 5s2\.weight"):
        load_ngransac(tmp_path / "missing.net")
    extra = dict(state, **{"12s0.weight": torch.zeros(128, 128, 1, 1)})
    torch.save(extra, tmp_path / "extra.net")
    with pytest.raises(ValueError, match=r"extra\.net.*unexpected key\(s\) 12s0\."):
        load_ngransac(tmp_path / "extra.net")
    shaped = dict(state, **{"p_in.weight": torch.zeros(128, 4, 1, 1)})
    torch.save(shaped, tmp_path / "shaped.net")
    with pytest.raises(ValueError, match=r"shaped\.net: key p_in\.weight has shape"):
        load_ngransac(tmp_path / "shaped.net")
    (tmp_path / "junk.net").write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match=r"junk\.net"):
        load_ngransac(tmp_path / "junk.net")
    torch.save([1, 2], tmp_path / "list.net")
    with pytest.raises(ValueError, match=r"list\.net: expected a state dict"):
        load_ngransac(tmp_path / "list.net")
    with pytest.raises(FileNotFoundError, match=r"absent\.net"):
        load_ngransac(tmp_path / "absent.net")


def test_inputs_layout_and_errors():
    pts0 = np.array([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]])
    pts1 = -pts0
    ratio = np.array([0.7, 0.8, 0.9])
    x = ngransac_inputs(pts0, pts1, ratio)
    assert x.shape == (1, 5, 3, 1) and x.dtype == torch.float32
    # Channel order of the public dataset: x0, y0, x1, y1, ratio.
    expected = np.stack([pts0[:, 0], pts0[:, 1], pts1[:, 0], pts1[:, 1], ratio])
    np.testing.assert_allclose(x[0, :, :, 0].numpy(), expected, rtol=1e-6)
    with pytest.raises(ValueError, match="pts0/pts1"):
        ngransac_inputs(pts0, pts1[:2], ratio)
    with pytest.raises(ValueError, match="ratio"):
        ngransac_inputs(pts0, pts1, ratio[:2])


def test_sampson_torch_matches_numpy_geometry():
    g = np.random.default_rng(6)
    pts0, pts1 = g.normal(0, 0.5, (2, 3, 40, 2))  # two (B, K, 2) with B = 3
    Es = g.normal(size=(3, 3, 3))
    got = sampson_error_sq_torch(
        torch.tensor(pts0), torch.tensor(pts1), torch.tensor(Es)
    )
    for b in range(3):
        np.testing.assert_allclose(
            got[b].numpy(), sampson_error_sq(pts0[b], pts1[b], Es[b]), rtol=1e-12
        )


def test_init_target_is_the_normalised_gaussian_of_sampson_errors():
    pts0, pts1, R, t, inlier = synthetic_matches(200, 0.5, seed=7)
    E = essential_from_pose(R, t)
    thr = 1e-3
    log_q = init_target_log_weights(
        torch.tensor(pts0), torch.tensor(pts1), torch.tensor(E), thr
    ).numpy()
    w = np.exp(-sampson_error_sq(pts0, pts1, E) / (2 * thr**2))  # the C++ gtdist
    np.testing.assert_allclose(np.exp(log_q), w / w.sum(), rtol=1e-9, atol=1e-300)
    # Most mass on the true inliers (some uniform outliers land near their line).
    assert np.exp(log_q[inlier]).sum() > 0.95
    # Far from E every linear-space weight underflows (0/0 in the C++); log space
    # still gives the distribution, concentrated on the least bad correspondence.
    far = init_target_log_weights(
        torch.tensor(pts0[~inlier]), torch.tensor(pts1[~inlier]), torch.tensor(E), 1e-6
    )
    assert torch.isfinite(far).all()
    assert float(torch.logsumexp(far, 0)) == pytest.approx(0.0, abs=1e-12)


def normalised_log_weights(z: torch.Tensor) -> torch.Tensor:
    """The network's head on raw outputs ``z``: logsigmoid, then normalised over K."""
    lw = torch.nn.functional.logsigmoid(z)
    return lw - torch.logsumexp(lw, -1, keepdim=True)


def test_kl_zero_at_target_positive_elsewhere_and_matches_numpy():
    g = np.random.default_rng(8)
    log_q = torch.log_softmax(torch.tensor(g.normal(size=(2, 30))), -1)
    assert float(init_kl_loss(log_q, log_q)) == pytest.approx(0.0, abs=1e-12)
    log_p = torch.log_softmax(torch.tensor(g.normal(size=(2, 30))), -1)
    kl = float(init_kl_loss(log_p, log_q))
    q, lq, lp = log_q.exp().numpy(), log_q.numpy(), log_p.numpy()
    assert kl > 0
    assert kl == pytest.approx((q * (lq - lp)).sum(1).mean(), rel=1e-12)
    # Entries with q = 0 contribute nothing (and no NaN).
    lq0 = log_q.clone()
    lq0[:, 0] = -torch.inf
    lq0 = lq0 - torch.logsumexp(lq0, -1, keepdim=True)
    assert torch.isfinite(init_kl_loss(log_p, lq0))


def test_kl_gradient_matches_finite_differences():
    g = np.random.default_rng(9)
    z = torch.tensor(g.normal(size=(2, 12)), requires_grad=True)
    log_q = torch.log_softmax(torch.tensor(g.normal(size=(2, 12))), -1)
    init_kl_loss(normalised_log_weights(z), log_q).backward()

    def kl_numpy(z_np):  # the same loss without torch: no autograd anywhere
        lw = -np.logaddexp(0.0, -z_np)
        lw = lw - np.logaddexp.reduce(lw, axis=-1, keepdims=True)
        q = np.exp(log_q.numpy())
        return (q * (log_q.numpy() - lw)).sum(-1).mean()

    z0, h = z.detach().numpy(), 1e-6
    fd = np.zeros_like(z0)
    for idx in np.ndindex(z0.shape):
        e = np.zeros_like(z0)
        e[idx] = h
        fd[idx] = (kl_numpy(z0 + e) - kl_numpy(z0 - e)) / (2 * h)
    np.testing.assert_allclose(z.grad.numpy(), fd, atol=1e-8)
    # With a softmax head the gradient is the textbook (p - q) / B.
    z2 = torch.tensor(g.normal(size=(2, 12)), requires_grad=True)
    init_kl_loss(torch.log_softmax(z2, -1), log_q).backward()
    expected = (torch.softmax(z2, -1) - log_q.exp()).detach().numpy() / 2
    np.testing.assert_allclose(z2.grad.numpy(), expected, atol=1e-12)
