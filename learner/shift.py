"""Where did fine-tuning move key points? A fine-tuned network against its
reference (the pretrained one), on the same images (issue 15: the heat-map change
picture of the paper's Fig. 5, as numbers that can be set beside a control's).

Per image, on a common support (the reference's ``num_candidates`` strongest NMS
maxima, the pixels training draws from with ``sampling.candidates=rank``):

- ``mass_rank``: the change of the training distribution's mass (the configured
  density: spread, freeze) in each fifth of the candidates by the reference's
  score, strongest first;
- ``mass_texture``: the same by fifths of the local grey-level standard deviation
  (:func:`learner.credit.local_std`), smoothest first;
- ``share_texture``: the change of the test procedure's selection (threshold, NMS,
  top-k) in each texture fifth, its edges those of the reference's candidates;
- ``keypoints``: the change of the test procedure's key-point count.

Means over images with two standard errors. Why beside a control: the noise of
SGD steps moves mass off the strongest candidates whatever the reward says (a
perturbation of a peaked softmax's logits lowers its peaks on average), so only
the difference from a shuffled-loss control is the reward's.
"""

from __future__ import annotations

import numpy as np
import torch

from common import detection, sampling
from common.config import SamplingConfig
from common.models.base import FeatureNet
from learner.credit import fifths, local_std

MEASURES = ("mass_rank", "mass_texture", "share_texture")


@torch.no_grad()
def _outputs(
    model: FeatureNet, image: np.ndarray, max_keypoints: int | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One forward pass: the training log-scores and the test scores ``(1, H, W)``
    and the test procedure's key points ``(N, 2)``."""
    device = next(model.parameters()).device
    score, desc = model(detection.image_to_tensor(image, device))
    size = image.shape[:2]
    kpts = detection.detect_from_outputs(model, score, desc, size, max_keypoints).kpts
    return model.keypoint_logits(score, size), model.detection_scores(score, size), kpts


@torch.no_grad()
def image_shift(
    reference: FeatureNet,
    models: dict[str, FeatureNet],
    image: np.ndarray,
    sc: SamplingConfig,
    max_keypoints: int | None = detection.MAX_KEYPOINTS,
) -> dict[str, dict[str, np.ndarray]]:
    """Per model: the measures of the module docstring on one RGB image
    ``(H, W, 3)``, ``(5,)`` each, and ``keypoints`` ``(1,)``."""
    for m in (reference, *models.values()):
        m.eval()
    logits0, det0, kpts0 = _outputs(reference, image, max_keypoints)
    support = detection.rank_candidates(det0, sc.num_candidates)  # (1, H, W)
    flat = torch.nonzero(support.flatten())[:, 0]  # (N,)
    texture = local_std(image)  # (H, W)
    tex = texture.reshape(-1)[flat.numpy()]
    edges = np.quantile(tex, [0.2, 0.4, 0.6, 0.8])
    groups = {
        "mass_rank": fifths(-det0.flatten()[flat].double().numpy()),
        "mass_texture": fifths(tex),
    }

    def mass(logits: torch.Tensor) -> np.ndarray:
        ld = sampling.keypoint_log_density(logits, support, sc.freeze_spread, sc.spread)
        return ld.exp()[0][flat].double().numpy()  # (N,)

    def selection(kpts: torch.Tensor) -> tuple[np.ndarray, int]:
        xy = kpts.long().cpu().numpy()
        t = texture[xy[:, 1], xy[:, 0]]
        counts = np.bincount(np.digitize(t, edges), minlength=5)
        return counts / max(len(xy), 1), len(xy)

    P0 = mass(logits0)
    share0, count0 = selection(kpts0)
    out = {}
    for name, model in models.items():
        logits, _, kpts = _outputs(model, image, max_keypoints)
        d = mass(logits) - P0
        share, count = selection(kpts)
        out[name] = {k: np.bincount(g, d, 5) for k, g in groups.items()}
        out[name]["share_texture"] = share - share0
        out[name]["keypoints"] = np.array([count - count0], np.float64)
    return out


def measure_shift(
    reference: FeatureNet,
    models: dict[str, FeatureNet],
    images: list[np.ndarray],
    sc: SamplingConfig,
    on_image=None,
) -> dict[str, dict[str, dict[str, list[float]]]]:
    """Per model and measure: ``mean`` and ``se2`` (two standard errors) over
    ``images``, in the units of the module docstring."""
    rows: dict[str, dict[str, list[np.ndarray]]] = {}
    for n, image in enumerate(images):
        for name, r in image_shift(reference, models, image, sc).items():
            for k, v in r.items():
                rows.setdefault(name, {}).setdefault(k, []).append(v)
        if on_image is not None:
            on_image(n)
    out = {}
    for name, measures in rows.items():
        out[name] = {}
        for k, vs in measures.items():
            v = np.stack(vs)  # (images, G)
            se = v.std(0, ddof=1) / np.sqrt(len(v)) if len(v) > 1 else 0 * v[0]
            out[name][k] = {"mean": v.mean(0).tolist(), "se2": (2 * se).tolist()}
    return out


def shift_table(result: dict) -> str:
    """Markdown, one block per measure: percentage points per fifth."""
    lines = []
    for k in MEASURES:
        labels = (
            ("strongest", "2", "3", "4", "weakest")
            if k == "mass_rank"
            else ("smoothest", "2", "3", "4", "most textured")
        )
        lines += [
            f"**{k}** (change against the reference, percentage points, "
            "+- 2 standard errors over images)",
            "",
            "| network | " + " | ".join(labels) + " |",
            "|---" * 6 + "|",
        ]
        for name, r in result.items():
            cells = [
                f"{100 * m:+.2f} +- {100 * s:.2f}"
                for m, s in zip(r[k]["mean"], r[k]["se2"], strict=True)
            ]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    lines += ["| network | test key points (change) |", "|---|---|"]
    for name, r in result.items():
        m, s = r["keypoints"]["mean"][0], r["keypoints"]["se2"][0]
        lines.append(f"| {name} | {m:+.1f} +- {s:.1f} |")
    return "\n".join(lines)
