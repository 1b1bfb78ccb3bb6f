"""Key-point and match sampling with their log-probabilities.

This module is the only place where the log-probability of a sampled quantity is
defined: :func:`keypoint_log_prob` for key points drawn from a heat map,
:func:`match_log_prob` for matches drawn from the mutual-nearest-neighbour list.
The samplers here draw from exactly those distributions, and the learner
differentiates exactly those functions (tests compare both with sampling frequencies
and with enumeration). NG-RANSAC's hypothesis-pool log-probability lives beside its
sampler in ``common/guided_ransac.py`` for the same reason.

Everything runs on the tensors' device; nothing is copied to the CPU per draw.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch


def keypoint_log_density(
    logits: torch.Tensor,
    support: torch.Tensor | None = None,
    freeze_spread: bool = False,
    spread: float | None = None,
) -> torch.Tensor:
    """Normalise per-pixel log-scores over the image: ``log P(x) = L(x) - lse(L)``.

    Args:
        logits: ``(B, H, W)`` per-pixel log-scores (``FeatureNet.keypoint_logits``).
        support: optional ``(B, H, W)`` bool, the pixels that can be drawn; the
            density is renormalised over them (``-inf`` elsewhere). An image with
            an empty support keeps all its pixels, so its log-probabilities stay
            finite.
        freeze_spread: the same values, but the gradient with respect to
            ``logits`` loses its component along the image's own standardised
            logits (and the constant): ``L`` enters as ``mu + (L - mu) s' / s``
            with ``s`` the standard deviation over the support and ``s'`` the same
            number held constant, whose Jacobian is the projector
            ``I - 11'/n - zz'/n`` (``z = (L - mu) / s``). Sharpening the whole
            distribution (a larger ``s``) brings the draws closer to the top-k, a
            gain the test procedure's top-k cannot see; frozen, the gradient can
            only change how the candidates rank.
        spread: the log-scores standardised over the support, then scaled to this
            standard deviation: ``spread * (L - mu) / s``. The density is then a
            function of how the pixels rank and how far apart they lie relative
            to the image's own spread, never of that spread, so no update can
            sharpen or flatten it on any image (``freeze_spread`` holds it only
            to first order on the images of the step). None: the scores as
            they are.

    Returns:
        ``(B, H * W)`` log-probabilities of single pixels.
    """
    flat = logits.flatten(1)  # (B, H * W)
    keep = None
    if support is not None:
        keep = support.flatten(1)  # (B, H * W)
        keep = keep | ~keep.any(dim=1, keepdim=True)
    if spread is not None:
        flat = spread * _standardised(flat, keep)
    elif freeze_spread:
        flat = _frozen_spread(flat, keep)
    if keep is not None:
        flat = flat.masked_fill(~keep, float("-inf"))
    return flat - torch.logsumexp(flat, dim=1, keepdim=True)


def _moments(
    flat: torch.Tensor, keep: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and population standard deviation ``(B, 1)`` of ``flat`` over ``keep``."""
    w = torch.ones_like(flat) if keep is None else keep.to(flat.dtype)
    n = w.sum(dim=1, keepdim=True)  # (B, 1)
    # Off-support pixels are masked afterwards; zero them so they cannot make NaNs.
    mu = (flat * w).sum(dim=1, keepdim=True) / n
    var = (((flat - mu) * w) ** 2).sum(dim=1, keepdim=True) / n
    # The clamp keeps a constant map (s = 0) finite; its gradient is then unscaled.
    return mu, var.clamp_min(1e-12).sqrt()


def _frozen_spread(flat: torch.Tensor, keep: torch.Tensor | None) -> torch.Tensor:
    """``flat`` ``(B, P)``, its spread over ``keep`` held out of the gradient."""
    mu, s = _moments(flat, keep)
    return mu.detach() + (flat - mu) * (s.detach() / s)


def _standardised(flat: torch.Tensor, keep: torch.Tensor | None) -> torch.Tensor:
    """``flat`` ``(B, P)`` at mean 0 and standard deviation 1 over ``keep``."""
    mu, s = _moments(flat, keep)
    return (flat - mu) / s


def keypoint_log_prob(
    log_density: torch.Tensor,
    idx: torch.Tensor,
    replacement: bool = True,
    per_point: bool = False,
) -> torch.Tensor:
    """Log-probability of key-point sets drawn from the density.

    With replacement (the paper's): i.i.d. draws, ``log P(X) = sum_i log P(x_i)``;
    a pixel drawn twice counts twice. (The public code counted each distinct pixel
    once, a biased estimator; not reproduced.)

    Without replacement: an ordered Plackett-Luce sample (what Gumbel top-k draws),
    ``log P(X) = sum_j [log P(x_j) - log(1 - sum_{k<j} P(x_k))]``, each remaining
    mass written as the drawn suffix plus the pixels never drawn so no
    ``1 - cumsum`` cancels in float32.

    Args:
        log_density: ``(..., P)`` from :func:`keypoint_log_density`.
        idx: ``(..., S, N)`` flat pixel indices of S samples of N draws each, in
            draw order; ``...`` matches ``log_density``'s batch dimensions.
        per_point: return each draw's term ``(..., S, N)`` (``log P(x_j)``, or
            its Plackett-Luce conditional), whose sum is ``log P(X)``: what a
            per-key-point reward weights (``learner/match_reward.py``).

    Returns:
        ``(..., S)``, or ``(..., S, N)`` with ``per_point``.
    """
    if not replacement:
        # The left-out mass is a logsumexp per sample over every pixel; over the
        # support alone (the -inf pixels add nothing) it costs (S, |support|), not
        # (S, H * W): 100x less for candidates=rank's 3000 of 300k pixels.
        log_density, idx = _on_support(log_density, idx)
    expanded = log_density.unsqueeze(-2).expand(*idx.shape[:-1], log_density.shape[-1])
    drawn = expanded.gather(-1, idx)  # (..., S, N)
    if replacement:
        return drawn if per_point else drawn.sum(-1)
    left_out = expanded.scatter(-1, idx, float("-inf"))  # (..., S, P)
    has_left = torch.isfinite(left_out).any(-1)  # (..., S)
    # logsumexp over nothing but -inf has a NaN gradient: zeros stand in where the
    # sample took the whole support, and the where drops them.
    safe = torch.where(has_left.unsqueeze(-1), left_out, torch.zeros_like(left_out))
    log_left = torch.where(
        has_left,
        torch.logsumexp(safe, -1),
        torch.full_like(has_left, -torch.inf, dtype=drawn.dtype),
    )
    suffix = torch.logcumsumexp(drawn.flip(-1), -1).flip(-1)  # (..., S, N)
    remaining = torch.logaddexp(suffix, log_left.unsqueeze(-1))
    terms = drawn - remaining  # (..., S, N)
    return terms if per_point else terms.sum(-1)


def sample_keypoints(
    log_density: torch.Tensor,
    num_samples: int,
    num_keypoints: int,
    generator: torch.Generator | None = None,
    replacement: bool = True,
) -> torch.Tensor:
    """Draw ``num_samples`` sets of ``num_keypoints`` pixels from the density.

    With replacement: i.i.d. draws. Without: Gumbel top-k, an ordered
    Plackett-Luce sample of distinct pixels; an image whose support holds fewer
    pixels gives all of them, so N is the smaller of ``num_keypoints`` and the
    smallest support in the batch.

    Args:
        log_density: ``(B, P)`` from :func:`keypoint_log_density`.

    Returns:
        ``(B, S, N)`` flat pixel indices (``y * W + x``), in draw order.
    """
    B, P = log_density.shape
    # Sampling needs no gradient; the detached log-density is the exact
    # distribution whose log-probability keypoint_log_prob differentiates.
    ld = log_density.detach()
    if replacement:
        idx = torch.multinomial(
            ld.exp(), num_samples * num_keypoints, replacement=True, generator=generator
        )  # (B, S * N)
        return idx.view(B, num_samples, num_keypoints)
    N = min(num_keypoints, int(torch.isfinite(ld).sum(-1).min()))
    # A -inf pixel never wins the top-k: Gumbel keys over the support's columns
    # alone draw the same distribution at a fraction of the cost. (With the whole
    # image as support the random stream is the one a full-width draw uses.)
    cols = _support_columns(ld)
    if cols is not None:
        ld = ld[:, cols]  # (B, n)
    u = torch.rand(B, num_samples, ld.shape[1], generator=generator, device=ld.device)
    # -log(-log u) is a standard Gumbel; the clamp keeps u = 0 finite.
    gumbel = -torch.log(-torch.log(u.clamp(min=1e-20)))
    keys = ld.unsqueeze(1) + gumbel  # (B, S, n)
    idx = keys.topk(N, dim=-1, sorted=True).indices  # (B, S, N)
    return idx if cols is None else cols[idx]


def _support_columns(log_density: torch.Tensor) -> torch.Tensor | None:
    """Flat pixels ``(n,)`` finite in some row of ``log_density`` ``(..., P)``;
    None when that is every pixel."""
    finite = torch.isfinite(log_density.detach()).reshape(-1, log_density.shape[-1])
    cols = torch.nonzero(finite.any(0))[:, 0]
    return None if cols.numel() == log_density.shape[-1] else cols


def _on_support(
    log_density: torch.Tensor, idx: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``log_density`` ``(..., P)`` restricted to its support's columns
    ``(..., n)``, and the draws ``idx`` re-indexed into them (a draw off the
    support, probability 0, keeps a -inf column)."""
    cols = _support_columns(log_density)
    if cols is None:
        return log_density, idx
    P = log_density.shape[-1]
    position = torch.full((P,), cols.numel(), dtype=torch.long, device=idx.device)
    position[cols] = torch.arange(cols.numel(), device=idx.device)
    off = log_density.new_full((*log_density.shape[:-1], 1), float("-inf"))
    # The extra column stands for every pixel off the support, at -inf.
    return torch.cat([log_density[..., cols], off], -1), position[idx]


def num_distinct(idx: torch.Tensor) -> torch.Tensor:
    """Distinct pixels of each set of draws ``(..., N)``, as ``(...,)``."""
    if idx.shape[-1] == 0:
        return idx.new_zeros(idx.shape[:-1])
    return (idx.sort(-1).values.diff(dim=-1) != 0).sum(-1) + 1


def index_to_pixel(idx: torch.Tensor, width: int) -> torch.Tensor:
    """Flat pixel indices ``(...,)`` to pixel coordinates ``(..., 2)`` ``(x, y)``."""
    return torch.stack([idx % width, idx // width], dim=-1).to(torch.float32)


@dataclass
class Matches:
    """Mutual nearest neighbours between two descriptor sets.

    ``idx0``/``idx1`` ``(K,)`` index the key points of image 0/1; ``dist`` ``(K,)``
    is the L2 descriptor distance (differentiable); ``ratio`` ``(K,)`` is the ratio
    of the distances to the first and second nearest neighbour in image 1 (NG-RANSAC's
    side information; detached), None where it was not asked for.
    """

    idx0: torch.Tensor
    idx1: torch.Tensor
    dist: torch.Tensor
    ratio: torch.Tensor | None

    def __len__(self) -> int:
        return int(self.idx0.shape[0])


def descriptor_distances(desc0: torch.Tensor, desc1: torch.Tensor) -> torch.Tensor:
    """L2 distances ``(N, M)`` of L2-normalised descriptors ``(N, D)``, ``(M, D)``."""
    return _distance(desc0 @ desc1.transpose(-1, -2))


def match_distances(desc0: torch.Tensor, desc1: torch.Tensor) -> torch.Tensor:
    """L2 distances ``(K,)`` of paired L2-normalised descriptors ``(K, D)``: the
    entries of :func:`descriptor_distances` for the pairs alone."""
    return _distance((desc0 * desc1).sum(-1))


def _distance(sim: torch.Tensor) -> torch.Tensor:
    """L2 distance of unit vectors from their dot product."""
    # sqrt has an infinite derivative at 0 (identical descriptors, e.g. a pixel drawn
    # twice): the clamp keeps the match term's gradient finite.
    return torch.sqrt(torch.clamp(2.0 - 2.0 * sim, min=1e-12))


#: Key points of image 1 within this Chebyshev distance (pixels) of a match's
#: nearest neighbour are not candidates for its second neighbour: the test
#: procedure's NMS radius (``common.detection.NMS_RADIUS``).
RATIO_EXCLUSION_RADIUS = 4


class Nearest(NamedTuple):
    """What :func:`mutual_nearest_neighbours` starts from, for a caller that
    needs it again (the marginal credit): the dot products ``desc0 @ desc1.T``
    ``(N, M)``, detached, and each row's argmax ``nn01`` ``(N,)``, the first
    index among ties."""

    sim: torch.Tensor
    nn01: torch.Tensor


def nearest(desc0: torch.Tensor, desc1: torch.Tensor) -> Nearest:
    """:class:`Nearest` of descriptors ``(N, D)``, ``(M, D)`` with ``N, M > 0``."""
    with torch.no_grad():
        sim = desc0 @ desc1.transpose(-1, -2)  # (N, M)
        return Nearest(sim, sim.argmax(dim=1))


def mutual_nearest_neighbours(
    desc0: torch.Tensor,
    desc1: torch.Tensor,
    kpts1: torch.Tensor | None = None,
    exclude_radius: int = RATIO_EXCLUSION_RADIUS,
    ratio: bool = True,
    near: Nearest | None = None,
) -> Matches:
    """Mutual nearest neighbours in L2 of L2-normalised descriptors ``(N, D)``,
    ``(M, D)``: the largest dot products, which order the pairs as the distances
    do (read directly, they save an ``(N, M)`` square root).

    Ties (duplicate key points have identical descriptors) resolve to the first
    index, so a pixel drawn several times is matched at most once.

    ``ratio`` is NG-RANSAC's side information, the first to the second neighbour
    distance. Given the pixel key points of image 1, ``kpts1`` ``(M, 2)``, the
    second neighbour is the nearest key point more than ``exclude_radius`` pixels
    (Chebyshev) from the first: training draws key points with replacement, so
    the nearest candidate would often be a copy of the same pixel (ratio exactly
    1) or a neighbouring pixel (ratio near 1), inputs that the test procedure's
    NMS never produces, and a network that reads ratio 1 as "ambiguous" would
    down-weight the most confident key points. With no candidate left the ratio
    is 1, as for ``M = 1``. Without ``kpts1`` every other key point is a candidate
    (right for NMS-ed key points only). ``ratio=False`` leaves it out (None):
    without NG-RANSAC nothing reads it, and the window test costs as much as the
    matching.

    Only the K matches' distances carry a graph (:func:`match_distances`): the
    selection is a step function of the descriptors, and a graph through the whole
    ``(N, M)`` matrix would cost a backward pass of its size for K entries.

    ``near``: :func:`nearest` of the same descriptors when the caller has it (it
    is read, not changed); computed here otherwise.
    """
    N, M = desc0.shape[0], desc1.shape[0]
    if N == 0 or M == 0:
        empty = torch.zeros(0, dtype=torch.long, device=desc0.device)
        zeros = desc0.new_zeros(0)
        return Matches(empty, empty, zeros, zeros if ratio else None)
    sim, nn01 = nearest(desc0, desc1) if near is None else near
    with torch.no_grad():
        # Image 1's side through its column maxima, as values: an argmax over
        # dim 0 runs strided, at three times the cost on CPU. Row i is the
        # nearest neighbour of j = nn01[i] when it attains j's maximum, and of
        # several such rows (copies of one pixel) the first is.
        best = sim.gather(1, nn01[:, None])[:, 0]  # (N,)
        idx0 = torch.nonzero(best == sim.amax(dim=0)[nn01])[:, 0]
        j = nn01[idx0]
        first_row = torch.full((M,), N, dtype=torch.long, device=sim.device)
        first_row = first_row.scatter_reduce(0, j, idx0, "amin")  # (M,)
        keep = first_row[j] == idx0
        idx0, idx1 = idx0[keep], j[keep]
    dist01 = match_distances(desc0[idx0], desc1[idx1])
    if not ratio:
        return Matches(idx0, idx1, dist01, None)
    with torch.no_grad():
        rows = _distance(sim[idx0])  # (K, M)
        if kpts1 is not None:
            k1 = kpts1.to(rows.device)
            near = (k1[idx1][:, None, :] - k1[None]).abs().amax(-1)  # (K, M)
            second = rows.masked_fill(near <= exclude_radius, float("inf")).amin(1)
        elif M >= 2:
            second = rows.topk(2, dim=1, largest=False).values[:, 1]  # (K,)
        else:
            second = torch.full_like(rows[:, 0], float("inf"))
        first = rows.gather(1, idx1[:, None])[:, 0]
        ratios = torch.where(
            torch.isfinite(second),
            first / second.clamp(min=1e-12),
            torch.ones_like(first),
        )
    return Matches(idx0, idx1, dist01, ratios)


def match_log_density(dist: torch.Tensor) -> torch.Tensor:
    """``log P(m) = log_softmax(-d_m)`` over the MNN list (temperature 1), ``(K,)``."""
    return torch.log_softmax(-dist, dim=-1)


def match_log_prob(
    dist: torch.Tensor, draws: torch.Tensor, per_draw: bool = False
) -> torch.Tensor:
    """Log-probability of match sets drawn i.i.d. with replacement from the MNN list.

    ``log P(M | X) = sum_m counts_m * log P(m)``, written as a sum over draws.

    Args:
        dist: ``(..., K)`` MNN descriptor distances.
        draws: ``(..., S, k)`` indices into the MNN list.
        per_draw: return each draw's term ``(..., S, k)`` instead of their sum.

    Returns:
        ``(..., S)``, or ``(..., S, k)`` with ``per_draw``.
    """
    log_density = match_log_density(dist)
    expanded = log_density.unsqueeze(-2).expand(*draws.shape[:-1], dist.shape[-1])
    terms = expanded.gather(-1, draws)  # (..., S, k)
    return terms if per_draw else terms.sum(-1)


def num_match_draws(num_mnn: int, fraction: float) -> int:
    """Matches drawn per sample: ``floor(fraction * |MNN|)``."""
    return int(fraction * num_mnn)


def sample_matches(
    dist: torch.Tensor,
    num_samples: int,
    num_draws: int,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Draw ``num_samples`` match sets of ``num_draws`` from ``softmax(-dist)``.

    Args:
        dist: ``(..., K)`` MNN descriptor distances.

    Returns:
        ``(..., S, k)`` indices into the MNN list (``k = 0`` when nothing is drawn).
    """
    batch = dist.shape[:-1]
    K = dist.shape[-1]
    if num_draws == 0 or K == 0:
        return torch.zeros(*batch, num_samples, 0, dtype=torch.long, device=dist.device)
    probs = match_log_density(dist.detach()).exp().reshape(-1, K)  # (prod(...), K)
    draws = torch.multinomial(
        probs, num_samples * num_draws, replacement=True, generator=generator
    )
    return draws.view(*batch, num_samples, num_draws)
