"""DISK's reward from the ground truth (``sampling.reward=matches``).

With the paper's pose reward one scalar per black-box run weighs ``log P(X)``, a
sum over thousands of key points, and that scalar is mostly RANSAC's luck: on run
R's pairs 86 % of one run's loss variance comes from RANSAC on matches already
drawn and 2 % from which key points were drawn (``rfp diagnose --what reward``).
Here every mutual-nearest-neighbour match is scored by the ground truth instead
(DISK, Tyszkiewicz et al. 2020): loss -1 when it is a ground-truth inlier
(``common.metrics.pair_gt_inlier_mask`` at ``sampling.match_threshold``), else
``false_match_penalty``. Each drawn match weights its own log-probability term by
its loss; each drawn key point weights its own term (``keypoint_log_prob``'s
``per_point``) by the loss of the MNN match it is in, 0 when it is in none.

- The match term is unbiased: draws are i.i.d. given the key points and a draw's
  loss depends on that draw alone.
- The key-point term is DISK's approximation (``keypoint_credit=own``): a key
  point's loss also depends on the other key points (they decide which matches are
  mutual), and that effect is left out; in exchange each point's credit is its own,
  not a shared scalar. ``keypoint_credit=sample`` weights every point of a
  key-point sample by the sample's whole match loss instead: plain REINFORCE on
  ``log P(X)``, unbiased for the gradient of the expected loss.
- ``keypoint_credit=marginal`` weights each draw by what it changes: the sample's
  loss minus the loss of the same sample without that draw, ``L(X) - L(X - x_j)``
  (:func:`marginal_losses`: its own match's loss, less the loss of the matches
  that would become mutual without it). With i.i.d. draws
  (``sampling.replacement=true``) ``L(X - x_j)`` does not depend on ``x_j``, so its
  term has expectation 0 and the estimate stays unbiased, with each point's own
  credit instead of the sample's scalar.
- Baselines leave the entry out (the mean of every other key point of the image's
  samples, of every other draw of the key-point sample), so no entry is weighted
  by its own loss. ``marginal``'s baseline leaves the whole sample out (the mean
  over the image's other samples), the only one independent of the draw.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from common.metrics import GT_INLIER_THRESHOLD_SQ, pair_gt_inlier_mask
from common.sampling import Matches, Nearest, nearest
from common.types import Pair


def match_losses(
    pair: Pair,
    m0: np.ndarray,
    m1: np.ndarray,
    penalty: float,
    threshold: float = math.sqrt(GT_INLIER_THRESHOLD_SQ),
) -> np.ndarray:
    """Losses ``(K,)`` of matches ``m0``/``m1`` ``(K, 2)`` in pixels: -1 for a
    ground-truth inlier (Sampson distance below ``threshold``, normalised
    coordinates), ``penalty`` for any other."""
    inlier = pair_gt_inlier_mask(pair, m0, m1, threshold**2)
    return np.where(inlier, -1.0, penalty)


def point_losses(
    num_points: int, matched: torch.Tensor, losses: torch.Tensor
) -> torch.Tensor:
    """Losses ``(N,)`` of one sample's key points: the loss of the match that
    holds the point (``matched`` ``(K,)`` its indices, ``losses`` ``(K,)``), 0 for
    a point in no match."""
    out = torch.zeros(num_points, dtype=losses.dtype, device=losses.device)
    return out.index_copy(0, matched, losses)


def marginal_losses(
    pair: Pair,
    desc: tuple[torch.Tensor, torch.Tensor],
    kpts: tuple[torch.Tensor, torch.Tensor],
    mnn: Matches,
    losses: torch.Tensor,
    penalty: float,
    threshold: float,
    near: Nearest | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per image, ``(N,)`` and ``(M,)``: ``L(X) - L(X - x_j)`` for each draw of one
    key-point sample, ``L`` the summed loss ``losses`` ``(K,)`` of its MNN list
    ``mnn`` (from :func:`common.sampling.mutual_nearest_neighbours` on ``desc``).
    ``near``: :func:`common.sampling.nearest` of ``desc`` if the caller has it
    (that matching built it a moment before); its ``sim`` is overwritten.

    Without point i of image 0, no other point's nearest neighbour in image 1
    changes, and an image-1 point m whose nearest was i turns to its second
    nearest k: (k, m) becomes mutual when k's nearest is m (k was unmatched, its
    nearest did not have it). So ``L(X) - L(X - i)`` is i's own match's loss
    (0 if none) minus the loss of those new matches; the same for image 1. A copy
    of a drawn pixel is its own second nearest and gives its match back: 0.
    """
    d0, d1 = desc[0].detach(), desc[1].detach()
    N, M = d0.shape[0], d1.shape[0]
    own = [point_losses(n, idx, losses) for n, idx in ((N, mnn.idx0), (M, mnn.idx1))]
    if N == 0 or M == 0:
        return own[0], own[1]  # nothing was matched and nothing would be
    with torch.no_grad():
        # Both orientations contiguous, so every neighbour search below is an
        # argmax along rows (first index among ties, copies of a pixel, as
        # mutual_nearest_neighbours resolves them); an argmax over dim 0 runs
        # strided, at about three times the cost on CPU.
        sim, nn01 = nearest(d0, d1) if near is None else near  # (N, M), (N,)
        sims = (sim, sim.transpose(0, 1).contiguous())  # (N, M), (M, N)
        nearest_of = [nn01, sims[1].argmax(1)]  # (N,) in image 1, (M,) in image 0
        out = []
        for side in (0, 1):
            n_removed, n_other = (N, M) if side == 0 else (M, N)
            if n_removed < 2:
                # Nothing is left to match: L(X - i) is 0.
                out.append(own[side])
                continue
            # Per point m of the other image: its nearest on the removed side,
            # its second nearest (the nearest masked out, in place: nothing
            # reads the matrix after) and the removed side's nearest back.
            s = sims[1 - side]  # (n_other, n_removed)
            other = torch.arange(n_other, device=s.device)
            first, back = nearest_of[1 - side], nearest_of[side]
            s[other, first] = -torch.inf
            second = s.argmax(1)
            new = back[second] == other
            k, m = second[new], torch.nonzero(new)[:, 0]
            pts = (kpts[side][k], kpts[1 - side][m])
            if side == 1:
                pts = pts[::-1]
            gained = torch.as_tensor(
                match_losses(pair, *(p.cpu().numpy() for p in pts), penalty, threshold),
                dtype=losses.dtype,
                device=losses.device,
            )
            # The loss of the matches each removal would form.
            formed = torch.zeros_like(own[side]).index_add(0, first[m], gained)
            out.append(own[side] - formed)
    return out[0], out[1]


def sample_loo(values: torch.Tensor) -> torch.Tensor:
    """``values`` ``(n_X, N)`` minus the mean over the other samples' entries."""
    n = values.shape[0]
    if n < 2:
        return torch.zeros_like(values)
    means = values.mean(-1)  # (n_X,)
    return values - ((means.sum() - means) / (n - 1))[:, None]


def sample_advantages(totals: torch.Tensor, sizes: tuple[int, int]) -> list:
    """``keypoint_credit=sample``: per image, ``(n_X, N)`` advantages in which every
    point of sample ``x`` carries ``totals[x]`` (``(n_X,)``, the sample's summed
    match loss) minus the mean of the other samples' totals."""
    adv = loo_advantages(totals)  # (n_X,)
    return [adv[:, None].expand(-1, n).clone() for n in sizes]


def loo_advantages(losses: torch.Tensor) -> torch.Tensor:
    """``losses`` minus the mean of all the other entries, same shape."""
    n = losses.numel()
    if n < 2:
        return torch.zeros_like(losses)
    return losses - (losses.sum() - losses) / (n - 1)


def shuffled(adv: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """``adv`` with its entries permuted: the shuffled-loss control of this reward
    (the same values, no information on which point or draw earned which)."""
    order = torch.as_tensor(rng.permutation(adv.numel()), device=adv.device)
    return adv.flatten()[order].view_as(adv)


def list_losses(
    pair: Pair,
    m0: np.ndarray,
    m1: np.ndarray,
    penalty: float,
    threshold: float,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """:func:`match_losses` of one key-point sample's MNN list, ``(K,)`` float32."""
    return torch.as_tensor(
        match_losses(pair, m0, m1, penalty, threshold),
        dtype=torch.float32,
        device=device,
    )


def advantages(
    samples: list[tuple[Matches, torch.Tensor, torch.Tensor, tuple | None]],
    sizes: tuple[int, int],
    control: np.random.Generator | None = None,
    credit: str = "own",
) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """The advantages of each image's key-point draws ``(n_X, N)`` and of each
    key-point sample's match draws ``(n_M, k)``.

    Args:
        samples: per key-point sample, its MNN list, the list's losses ``(K,)``
            (:func:`list_losses`), the draws ``(n_M, k)`` into the list and, for
            ``marginal``, its :func:`marginal_losses` (None otherwise). The
            marginal comes computed: it needs the sample's ``(N, M)`` similarity,
            which is freed before the next sample is drawn rather than held for
            all of them.
        sizes: the key points drawn per sample in image 0 and image 1.
        control: a generator for the shuffled-loss control, which permutes each
            image's and each sample's advantages; None: the reward itself.
        credit: ``own`` (each point its match's loss), ``sample`` (each point
            its sample's summed loss) or ``marginal`` (what the point changes),
            ``sampling.keypoint_credit``.
    """
    points: tuple[list, list] = ([], [])
    match_adv, totals = [], []
    for mnn, losses, draws, marginal in samples:
        if credit == "sample":
            totals.append(losses.sum())
        elif credit == "marginal":
            if marginal is None:
                raise ValueError("credit 'marginal': a sample's marginal is missing")
            for side in (0, 1):
                points[side].append(marginal[side])
        else:
            for side, matched in enumerate((mnn.idx0, mnn.idx1)):
                points[side].append(point_losses(sizes[side], matched, losses))
        match_adv.append(loo_advantages(losses[draws]))
    if credit == "sample":
        kpt_adv = sample_advantages(torch.stack(totals), sizes)
    elif credit == "marginal":
        kpt_adv = [sample_loo(torch.stack(p)) for p in points]  # (n_X, N) each
    else:
        kpt_adv = [loo_advantages(torch.stack(p)) for p in points]  # (n_X, N) each
    if control is not None:
        kpt_adv = [shuffled(a, control) for a in kpt_adv]
        match_adv = [shuffled(a, control) for a in match_adv]
    return kpt_adv, match_adv


def reward_surrogate(
    kpt_terms: list[torch.Tensor],
    kpt_adv: list[torch.Tensor],
    match_terms: list[torch.Tensor],
    match_adv: list[torch.Tensor],
) -> torch.Tensor:
    """One pair's surrogate: per key-point sample, the sum over both images' draws
    of advantage x log-probability term, plus the mean over its match samples of
    the same sum over their draws; then the mean over key-point samples (as the
    pose reward's surrogate is a mean over runs).

    Args:
        kpt_terms, kpt_adv: per image, ``(n_X, N)``.
        match_terms, match_adv: per key-point sample, ``(n_M, k)``.
    """
    kpts = sum((a * t).sum(-1) for a, t in zip(kpt_adv, kpt_terms, strict=True))
    matches = torch.stack(
        [(a * t).sum(-1).mean() for a, t in zip(match_adv, match_terms, strict=True)]
    )  # (n_X,)
    return (kpts + matches).mean()
