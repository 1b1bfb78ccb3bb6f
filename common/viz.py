"""Pictures of the paper's kind as RGB ``uint8`` arrays (for PNG files and wandb).

- :func:`draw_matches`: matches on the image pair, ground-truth inliers green,
  outliers red.
- :func:`keypoint_change`, :func:`heatmap_difference`: how two checkpoints' key
  points differ (points of the first that the second discards blue, points of the
  second, kept or moved, red).
- :func:`match_probability_change`: the change of the matching probabilities
  ``softmax(-d)`` between two checkpoints on one fixed match set.
- :func:`plot_cumulative_errors`: cumulative pose-error curves of several methods.

Matplotlib is used through its Agg canvas directly, so importing this module never
changes the process's backend.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np
import torch

from common.detection import detect_from_outputs, image_to_tensor, match_detections
from common.metrics import cumulative_curve
from common.models.base import FeatureNet

GREEN = (40, 200, 40)
RED = (230, 30, 30)
BLUE = (40, 90, 240)


def side_by_side(image0: np.ndarray, image1: np.ndarray, gap: int = 10) -> np.ndarray:
    """Both RGB images next to each other on white, tops aligned:
    ``(H, W0 + gap + W1, 3)``."""
    image0, image1 = _rgb(image0), _rgb(image1)
    H = max(image0.shape[0], image1.shape[0])
    W0, W1 = image0.shape[1], image1.shape[1]
    out = np.full((H, W0 + gap + W1, 3), 255, dtype=np.uint8)
    out[: image0.shape[0], :W0] = image0
    out[: image1.shape[0], W0 + gap :] = image1
    return out


def _rgb(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    if image.dtype != np.uint8:
        image = np.clip(image, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(image)


def _pt(p: np.ndarray, dx: float = 0.0) -> tuple[int, int]:
    return int(round(float(p[0]) + dx)), int(round(float(p[1])))


def draw_matches(
    image0: np.ndarray,
    image1: np.ndarray,
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    inliers: np.ndarray,
    max_lines: int | None = 500,
    thickness: int = 1,
    title: str | None = None,
) -> np.ndarray:
    """Matched pixel key points ``(K, 2)`` as lines across the pair: ``inliers``
    ``(K,)`` (w.r.t. the ground-truth essential matrix) green, the rest red.

    At most ``max_lines`` lines, an even subsample (outliers drawn first, so the
    inliers stay visible on top).
    """
    canvas = side_by_side(image0, image1)
    dx = _rgb(image0).shape[1] + 10
    kpts0, kpts1 = np.asarray(kpts0).reshape(-1, 2), np.asarray(kpts1).reshape(-1, 2)
    inliers = np.asarray(inliers, dtype=bool).reshape(-1)
    idx = np.arange(len(kpts0))
    if max_lines is not None and len(idx) > max_lines:
        idx = idx[np.linspace(0, len(idx) - 1, max_lines).round().astype(int)]
    for i in sorted(idx, key=lambda i: bool(inliers[i])):
        color = GREEN if inliers[i] else RED
        cv2.line(
            canvas, _pt(kpts0[i]), _pt(kpts1[i], dx), color, thickness, cv2.LINE_AA
        )
        cv2.circle(canvas, _pt(kpts0[i]), 2, color, -1, cv2.LINE_AA)
        cv2.circle(canvas, _pt(kpts1[i], dx), 2, color, -1, cv2.LINE_AA)
    if title is None:
        title = f"{int(inliers.sum())}/{len(inliers)} ground-truth inliers"
    return _caption(canvas, title)


def _caption(image: np.ndarray, text: str) -> np.ndarray:
    bar = np.full((24, image.shape[1], 3), 255, dtype=np.uint8)
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.5
    width = cv2.getTextSize(text, font, scale, 1)[0][0]
    # Shrink long captions to the picture's width instead of cutting them off.
    scale *= min(1.0, (image.shape[1] - 10) / max(width, 1))
    cv2.putText(bar, text, (5, 17), font, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, image], axis=0)


def _grey_background(image: np.ndarray, strength: float = 0.6) -> np.ndarray:
    grey = cv2.cvtColor(_rgb(image), cv2.COLOR_RGB2GRAY).astype(np.float32)
    # Washed out so that the coloured marks stand out.
    grey = 255.0 - strength * (255.0 - grey)
    return np.repeat(grey[..., None], 3, axis=2)


def keypoint_change(
    image: np.ndarray,
    kpts_before: np.ndarray,
    kpts_after: np.ndarray,
    radius: float = 2.0,
) -> np.ndarray:
    """Key points of two checkpoints on one image: points of ``kpts_before``
    ``(N, 2)`` with no point of ``kpts_after`` ``(M, 2)`` within ``radius`` pixels
    are blue (discarded); all points of ``kpts_after`` are red (kept or moved)."""
    before = np.asarray(kpts_before, dtype=np.float64).reshape(-1, 2)
    after = np.asarray(kpts_after, dtype=np.float64).reshape(-1, 2)
    if len(before) and len(after):
        d2 = ((before[:, None] - after[None]) ** 2).sum(-1)  # (N, M)
        discarded = d2.min(axis=1) > radius**2
    else:
        discarded = np.ones(len(before), dtype=bool)
    canvas = _grey_background(image).astype(np.uint8)
    for p in before[discarded]:
        cv2.circle(canvas, _pt(p), 2, BLUE, -1, cv2.LINE_AA)
    for p in after:
        cv2.circle(canvas, _pt(p), 2, RED, -1, cv2.LINE_AA)
    return _caption(
        canvas, f"blue: {int(discarded.sum())} discarded, red: {len(after)} kept/moved"
    )


def heatmap_difference(
    image: np.ndarray, heat_before: np.ndarray, heat_after: np.ndarray
) -> np.ndarray:
    """The signed difference of two key-point heat maps ``(H, W)`` (e.g.
    :func:`keypoint_distribution`) over the image:
    blue where the score fell (points discarded), red where it rose (points kept
    or moved there); intensity relative to the largest absolute change."""
    diff = np.asarray(heat_after, np.float64) - np.asarray(heat_before, np.float64)
    if diff.shape != np.asarray(image).shape[:2]:
        raise ValueError(
            f"heat maps {diff.shape} do not match the image {np.asarray(image).shape}"
        )
    scale = np.abs(diff).max()
    d = diff / scale if scale > 0 else diff
    # Dilate so single-pixel peaks are visible at screen size.
    pos = cv2.dilate(np.clip(d, 0, 1).astype(np.float32), np.ones((3, 3)))
    neg = cv2.dilate(np.clip(-d, 0, 1).astype(np.float32), np.ones((3, 3)))
    # A gamma below 1 lifts small changes, which would otherwise be invisible next
    # to the strongest peak.
    pos, neg = pos[..., None] ** 0.5, neg[..., None] ** 0.5
    base = _grey_background(image)
    out = base * (1 - pos - neg).clip(0, 1) + pos * np.array(RED) + neg * np.array(BLUE)
    return _caption(
        np.clip(out, 0, 255).astype(np.uint8), "heat map: blue fell, red rose"
    )


def _diverging(values: np.ndarray) -> np.ndarray:
    """Colours ``(K, 3)`` for values in [-1, 1]: blue, through grey, to red."""
    v = np.clip(values, -1, 1)[:, None]
    grey = np.array([160.0, 160.0, 160.0])
    up = grey + v.clip(0, 1) * (np.array(RED) - grey)
    down = grey + (-v).clip(0, 1) * (np.array(BLUE) - grey)
    return np.where(v >= 0, up, down)


def match_probability_change(
    image0: np.ndarray,
    image1: np.ndarray,
    kpts0: np.ndarray,
    kpts1: np.ndarray,
    prob_before: np.ndarray,
    prob_after: np.ndarray,
    max_lines: int | None = 500,
) -> np.ndarray:
    """A fixed match set ``(K, 2)``/``(K, 2)`` coloured by the change of its
    matching probabilities ``(K,)`` between two checkpoints: red rose, blue fell
    (on the log scale, relative to the largest change); thicker is larger."""
    pb = np.asarray(prob_before, np.float64).reshape(-1)
    pa = np.asarray(prob_after, np.float64).reshape(-1)
    change = np.log(np.maximum(pa, 1e-300)) - np.log(np.maximum(pb, 1e-300))
    scale = np.abs(change).max() if len(change) else 0.0
    v = change / scale if scale > 0 else np.zeros_like(change)
    colours = _diverging(v)
    canvas = side_by_side(image0, image1)
    dx = _rgb(image0).shape[1] + 10
    idx = np.argsort(np.abs(v))  # largest changes drawn last, on top
    if max_lines is not None and len(idx) > max_lines:
        idx = idx[-max_lines:]
    for i in idx:
        colour = tuple(int(c) for c in colours[i])
        width = 1 + int(round(2 * abs(v[i])))
        cv2.line(canvas, _pt(kpts0[i]), _pt(kpts1[i], dx), colour, width, cv2.LINE_AA)
    rose = int((change > 0).sum())
    return _caption(
        canvas,
        f"match probability: {rose} rose (red), {len(change) - rose} fell (blue); "
        f"max |log ratio| {scale:.3g}",
    )


@torch.no_grad()
def keypoint_distribution(model: FeatureNet, image: np.ndarray) -> np.ndarray:
    """The training distribution over key points ``P(x)`` ``(H, W)`` (float64,
    sums to 1): what REINFORCE changes, and peaked for both backbones, whereas
    DISK's raw logits differ everywhere between two checkpoints."""
    device = next(model.parameters()).device
    H, W = np.asarray(image).shape[:2]
    score, _ = model(image_to_tensor(image, device))
    logits = model.keypoint_logits(score)[0, :H, :W].double()
    return torch.softmax(logits.flatten(), 0).view(H, W).cpu().numpy()


@torch.no_grad()
def fixed_match_probabilities(
    model: FeatureNet,
    image0: np.ndarray,
    image1: np.ndarray,
    kpts0: np.ndarray,
    kpts1: np.ndarray,
) -> np.ndarray:
    """``softmax(-d)`` ``(K,)`` over a fixed match list under ``model``'s
    descriptors: ``kpts0[k]`` ``(K, 2)`` is matched to ``kpts1[k]``; ``d`` is the L2
    distance of their descriptors (the training-time match distribution)."""
    device = next(model.parameters()).device
    out = []
    for image, kpts in ((image0, kpts0), (image1, kpts1)):
        _, desc = model(image_to_tensor(image, device))
        k = torch.as_tensor(np.asarray(kpts), dtype=torch.float32, device=device)
        out.append(model.describe(desc, k[None])[0])  # (K, D)
    d = (out[0] - out[1]).norm(dim=-1)  # (K,)
    return torch.softmax(-d, dim=0).double().cpu().numpy()


def plot_cumulative_errors(
    curves: Mapping[str, Sequence[float]],
    title: str = "",
    max_deg: float = 30.0,
    panels: Mapping[str, Mapping[str, Sequence[float]]] | None = None,
) -> np.ndarray:
    """Cumulative pose-error curves ``P(error <= x)`` as an RGB image.

    ``curves`` maps a method label to its per-pair errors (one panel); ``panels``
    maps panel titles to such mappings (several panels side by side, e.g. outdoor,
    indoor, all) and overrides ``curves``.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    panels = dict(panels) if panels is not None else {title: curves}
    fig = Figure(figsize=(4.5 * len(panels), 3.8), dpi=100)
    FigureCanvasAgg(fig)
    for i, (name, group) in enumerate(panels.items()):
        ax = fig.add_subplot(1, len(panels), i + 1)
        for label, errors in group.items():
            x, y = cumulative_curve(errors, max_deg)
            ax.plot(x, y, label=f"{label} (n={len(errors)})")
        for t in (5, 10, 20):
            ax.axvline(t, color="0.85", lw=0.8, zorder=0)
        ax.set_xlim(0, max_deg)
        ax.set_ylim(0, 1)
        ax.set_xlabel("pose error max(e_R, e_t) [deg]")
        ax.set_ylabel("fraction of pairs")
        ax.set_title(name)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.canvas.draw()
    rgba = np.asarray(fig.canvas.buffer_rgba())
    return np.ascontiguousarray(rgba[..., :3])


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an RGB ``uint8`` image as PNG (parent folders created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), cv2.cvtColor(_rgb(image), cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: could not write the PNG")
    return path


def match_caption(pair, record: dict, prefix: str = "") -> str:
    """The caption of :func:`matches_picture`: ``prefix`` (a method's label, a step),
    the pair, its pose error and how many of its matches are ground-truth inliers."""
    head = f"{prefix} {pair.name}" if prefix else pair.name
    return (
        f"{head}: error {record['error']:.2f} deg, "
        f"{record['gt_inliers']}/{record['matches']} ground-truth inliers"
    )


def matches_picture(pair, record: dict, title: str | None = None) -> np.ndarray:
    """The matches of an :func:`common.evaluation.evaluate_pair` record on its pair,
    ground-truth inliers green, outliers red; ``title`` by default
    :func:`match_caption`'s."""
    vis = record["vis"]
    if title is None:
        title = match_caption(pair, record)
    return draw_matches(
        pair.image0,
        pair.image1,
        vis["kpts0"],
        vis["kpts1"],
        vis["gt_inliers"],
        title=title,
    )


def checkpoint_pictures(before, after, pair) -> dict[str, np.ndarray]:
    """How checkpoint ``after`` differs from ``before`` on one pair (both
    :class:`common.evaluation.NetworkMethod`): ``keypoint_change`` and
    ``heatmap_difference`` (image 0 and image 1 side by side), and
    ``match_probability_change`` on the MNN matches of ``before`` (the fixed set).

    One forward pass per checkpoint and image serves all three pictures.
    """
    images = (pair.image0, pair.image1)
    dets, dists, descs = {}, {}, {}
    with torch.no_grad():
        for key, method in (("before", before), ("after", after)):
            model = method.model
            device = next(model.parameters()).device
            for i, image in enumerate(images):
                H, W = image.shape[:2]
                score, desc = model(image_to_tensor(image, device))
                dets[key, i] = detect_from_outputs(
                    model, score, desc, (H, W), method.max_keypoints,
                    method.nms_radius, method.border,
                )  # fmt: skip
                logits = model.keypoint_logits(score)[0, :H, :W].double()
                dists[key, i] = torch.softmax(logits.flatten(), 0).view(H, W).cpu()
                descs[key, i] = desc
        change = [
            keypoint_change(
                image,
                dets["before", i].kpts.cpu().numpy(),
                dets["after", i].kpts.cpu().numpy(),
            )  # fmt: skip
            for i, image in enumerate(images)
        ]
        diff = [
            heatmap_difference(
                image, dists["before", i].numpy(), dists["after", i].numpy()
            )
            for i, image in enumerate(images)
        ]
        m = match_detections(dets["before", 0], dets["before", 1])
        fixed = [dets["before", 0].kpts[m.idx0], dets["before", 1].kpts[m.idx1]]
        prob = []
        for key, method in (("before", before), ("after", after)):
            d = [
                method.model.describe(descs[key, i], fixed[i][None])[0] for i in (0, 1)
            ]
            dist = (d[0] - d[1]).norm(dim=-1)  # (K,)
            prob.append(torch.softmax(-dist, dim=0).double().cpu().numpy())
    k0, k1 = (f.cpu().numpy() for f in fixed)
    return {
        "keypoint_change": side_by_side(*change),
        "heatmap_difference": side_by_side(*diff),
        "match_probability_change": match_probability_change(
            pair.image0, pair.image1, k0, k1, prob[0], prob[1]
        ),
    }
