"""NG-RANSAC's guidance network (Brachmann & Rother 2019) and its initialisation loss.

The architecture reproduces ``CNNet`` of the public vislearn/ngransac ``network.py``
module for module, with the same parameter names (``p_in``, ``{i}s0..s3``, ``p_out``),
so the public ``.net`` state dicts (172 tensors for 12 blocks) load strictly and
unchanged. Imports torch only.

BatchNorm mode: the public code trains with ``model.train()`` (batch statistics,
batches of 32 pairs) and tests with ``model.eval()`` (running statistics).
:func:`load_ngransac` returns the network in eval mode, as the public test does; the
learner switches to ``train()`` when it trains it. Because every BatchNorm follows an
InstanceNorm over the K correspondences, the batch statistics are mean 0 and
variance ~1 whatever the batch size (also B = 1), and the public running statistics
are 0 and 1.000 to four digits, so both modes give the same weights to about 1%
(channels with almost no spread over K are where they differ).
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from common.atomic import save_atomic

#: Residual blocks of the public networks.
NUM_BLOCKS = 12
#: Input channels per correspondence: x0, y0, x1, y1 (normalised), side information.
IN_CHANNELS = 5
WIDTH = 128


class NGRansacNet(nn.Module):
    """Per-correspondence residual MLP (1x1 convolutions) giving log sampling weights.

    Each correspondence is processed on its own except for the InstanceNorms, which
    normalise every channel over the K correspondences of a pair: that is how a
    correspondence sees the others (the context normalisation of Yi et al. 2018).
    """

    def __init__(self, blocks: int = NUM_BLOCKS) -> None:
        super().__init__()
        self.p_in = nn.Conv2d(IN_CHANNELS, WIDTH, 1, 1, 0)
        self.blocks = blocks
        # Registered under the public names "{i}s0".."{i}s3" so .net files load as-is.
        for i in range(blocks):
            self.add_module(f"{i}s0", nn.Conv2d(WIDTH, WIDTH, 1, 1, 0))
            self.add_module(f"{i}s1", nn.BatchNorm2d(WIDTH))
            self.add_module(f"{i}s2", nn.Conv2d(WIDTH, WIDTH, 1, 1, 0))
            self.add_module(f"{i}s3", nn.BatchNorm2d(WIDTH))
        self.p_out = nn.Conv2d(WIDTH, 1, 1, 1, 0)

    def forward(self, inputs: torch.Tensor) -> torch.Tensor:
        """Normalised log sampling weights ``(B, K)`` (``logsumexp`` over K is 0).

        ``inputs`` is the public layout ``(B, 5, K, 1)`` (see :func:`ngransac_inputs`)
        or ``(B, K, 5)``. K must be at least 2 (InstanceNorm needs a spread).
        """
        if inputs.dim() == 3:
            inputs = inputs.transpose(1, 2).unsqueeze(-1)  # (B, K, 5) -> (B, 5, K, 1)
        if inputs.dim() != 4 or inputs.shape[1] != IN_CHANNELS or inputs.shape[3] != 1:
            raise ValueError(
                f"NGRansacNet input must be (B, 5, K, 1) or (B, K, 5), got "
                f"{tuple(inputs.shape)}"
            )
        if inputs.shape[2] < 2:
            raise ValueError(
                f"NGRansacNet needs K >= 2 correspondences, got {inputs.shape[2]}"
            )
        # The public forward has a ReLU after p_in too (DESIGN.md's summary omits it).
        x = F.relu(self.p_in(inputs))
        for i in range(self.blocks):
            res = x
            x = F.relu(
                getattr(self, f"{i}s1")(F.instance_norm(getattr(self, f"{i}s0")(x)))
            )
            x = F.relu(
                getattr(self, f"{i}s3")(F.instance_norm(getattr(self, f"{i}s2")(x)))
            )
            x = x + res
        log_w = F.logsigmoid(self.p_out(x)).flatten(1)  # (B, 1, K, 1) -> (B, K)
        return log_w - torch.logsumexp(log_w, dim=1, keepdim=True)


def ngransac_inputs(pts0, pts1, ratio) -> torch.Tensor:
    """The network input ``(B, 5, K, 1)`` float32 from normalised correspondences.

    ``pts0``, ``pts1`` are ``(K, 2)`` or ``(B, K, 2)`` normalised camera coordinates
    (``K^-1 [x, y, 1]``), ``ratio`` the side information ``(K,)`` or ``(B, K)`` (for
    the public weights: first-to-second nearest-neighbour distance ratio). Arrays or
    tensors; the result is on the device of ``pts0`` when it is a tensor.
    """
    p0 = torch.as_tensor(pts0, dtype=torch.float32)
    device = p0.device
    p1 = torch.as_tensor(pts1, dtype=torch.float32, device=device)
    r = torch.as_tensor(ratio, dtype=torch.float32, device=device)
    if p0.dim() == 2:
        p0, p1, r = p0[None], p1[None], r[None]
    if p0.dim() != 3 or p0.shape[-1] != 2 or p1.shape != p0.shape:
        raise ValueError(
            f"pts0/pts1 must both be (K, 2) or (B, K, 2), got {tuple(p0.shape)} and "
            f"{tuple(p1.shape)}"
        )
    if r.shape != p0.shape[:2]:
        raise ValueError(f"ratio must be {tuple(p0.shape[:2])}, got {tuple(r.shape)}")
    x = torch.cat([p0, p1, r[..., None]], dim=-1)  # (B, K, 5)
    return x.transpose(1, 2).unsqueeze(-1).contiguous()  # (B, 5, K, 1)


def load_ngransac(path: str | os.PathLike, blocks: int = NUM_BLOCKS) -> NGRansacNet:
    """An :class:`NGRansacNet` with a public-format ``.net`` state dict, in eval mode.

    Strict: a missing, unexpected or mis-shaped tensor is a ``ValueError`` naming the
    file and the key.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: NG-RANSAC weights file not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for corrupt files
        raise ValueError(f"{path}: not a readable torch state dict ({e})") from None
    if not isinstance(state, dict):
        raise ValueError(f"{path}: expected a state dict, got {type(state).__name__}")
    model = NGRansacNet(blocks)
    expected = model.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing key(s) {', '.join(missing[:5])}")
        if unexpected:
            parts.append(f"unexpected key(s) {', '.join(unexpected[:5])}")
        raise ValueError(
            f"{path}: not an NG-RANSAC network with {blocks} blocks: {'; '.join(parts)}"
        )
    for k, v in expected.items():
        if not isinstance(state[k], torch.Tensor) or state[k].shape != v.shape:
            got = getattr(state[k], "shape", type(state[k]).__name__)
            raise ValueError(
                f"{path}: key {k} has shape {tuple(got)}, expected {tuple(v.shape)}"
            )
    model.load_state_dict(state, strict=True)
    return model.eval()


def save_ngransac(model: NGRansacNet, path: str | os.PathLike) -> None:
    """Write the state dict in the public ``.net`` format, atomically.

    The public files are torch's legacy (non-zip) pickle of a plain state dict; the
    same format keeps exported weights loadable by the public code's older torch.
    """
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    save_atomic(state, path, legacy=True)


def sampson_error_sq_torch(
    pts0: torch.Tensor, pts1: torch.Tensor, E: torch.Tensor
) -> torch.Tensor:
    """Squared Sampson distances ``(B, K)`` (or ``(K,)``) of normalised points to E.

    ``pts0``, ``pts1`` ``(B, K, 2)`` or ``(K, 2)``; ``E`` ``(B, 3, 3)`` or ``(3, 3)``
    with ``x1^T E x0 = 0``.
    """
    x0 = F.pad(pts0, (0, 1), value=1.0)  # (..., K, 3)
    x1 = F.pad(pts1, (0, 1), value=1.0)  # (..., K, 3)
    Ex0 = x0 @ E.transpose(-1, -2)  # (..., K, 3): rows are E x0
    Etx1 = x1 @ E  # (..., K, 3): rows are E^T x1
    num = (x1 * Ex0).sum(-1) ** 2
    den = Ex0[..., 0] ** 2 + Ex0[..., 1] ** 2 + Etx1[..., 0] ** 2 + Etx1[..., 1] ** 2
    return num / den.clamp_min(1e-300 if den.dtype == torch.float64 else 1e-30)


def init_target_log_weights(
    pts0: torch.Tensor, pts1: torch.Tensor, E_gt: torch.Tensor, thr: float = 1e-3
) -> torch.Tensor:
    """Log of the initialisation target ``q(c) ∝ exp(-sampson(c, E_gt) / (2 thr^2))``.

    Shapes as :func:`sampson_error_sq_torch`; normalised over K (``logsumexp`` 0).
    Computed in log space: the public C++ (``gtdist``) normalises in linear space,
    which gives 0/0 when every correspondence is far from ``E_gt``.
    """
    logits = -sampson_error_sq_torch(pts0, pts1, E_gt) / (2.0 * thr * thr)
    return logits - torch.logsumexp(logits, dim=-1, keepdim=True)


def init_kl_loss(log_w_pred: torch.Tensor, log_q: torch.Tensor) -> torch.Tensor:
    """``KL(q || p)`` summed over K, averaged over B (``(B, K)`` or ``(K,)`` inputs).

    The public initialisation's ``KLDivLoss(reduction='sum')(log p, q) / B``; terms
    with ``q = 0`` contribute 0.
    """
    q = log_q.exp()
    terms = torch.where(q > 0, q * (log_q - log_w_pred), torch.zeros_like(q))
    kl = terms.sum(-1)
    return kl.mean() if kl.dim() else kl


__all__ = [
    "NUM_BLOCKS",
    "NGRansacNet",
    "init_kl_loss",
    "init_target_log_weights",
    "load_ngransac",
    "ngransac_inputs",
    "sampson_error_sq_torch",
    "save_ngransac",
]
