"""``rfp reconstruct`` against ground truth: relative poses of a pairs-layout
scene's pairs, reconstructed from its images alone, against the stored ones.

``python -m tests.helpers.reconstruct_check [SCENE ...]`` is the bigger
measurement kept out of the suite: the Strecha training scenes at their stored
resolution (1024 px, SIFT at full size, one camera, 2 threads). Measured on
2 busy cores (rotation / translation-direction error, median and max, degrees):

| scene | images registered | pairs | eR median / max | et median / max | wall |
|---|---|---|---|---|---|
| fountain_p11 | 11 / 11 | 29 | 0.15 / 0.25 | 0.29 / 0.45 | 40 s |
| entry_p10 | 10 / 10 | 26 | 0.15 / 0.27 | 0.31 / 0.57 | 33 s |
| herzjesu_p25 | 25 / 25 | 69 | 0.14 / 0.28 | 0.26 / 0.61 | 192 s |
| castle_p30 | 30 / 30 | 81 | 0.18 / 1.37 | 0.62 / 10.4 | 396 s |
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common.data import ColmapDataset, PairsDataset
from common.geometry import rotation_angle_deg

STRECHA = Path(__file__).resolve().parents[3] / "shared" / "data" / "train" / "strecha"


def direction_error_deg(t: np.ndarray, t_gt: np.ndarray) -> float:
    c = t @ t_gt / (np.linalg.norm(t) * np.linalg.norm(t_gt))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def pose_errors(model: ColmapDataset, gt: PairsDataset) -> tuple[list, list]:
    """Rotation and translation-direction errors in degrees of every pair of
    ``gt``; a pair with an unregistered image scores 180 (never skipped)."""
    eR, et = [], []
    for k in range(len(gt)):
        name0, name1, _, _, T_gt = gt.parse(k)
        try:
            T = model.relative_pose(name0, name1)
        except KeyError:
            eR.append(180.0)
            et.append(180.0)
            continue
        eR.append(rotation_angle_deg(T[:3, :3] @ T_gt[:3, :3].T))
        et.append(direction_error_deg(T[:3, 3], T_gt[:3, 3]))
    return eR, et


def measure(scene: str, work: Path) -> dict:
    from learner.reconstruct import ReconstructConfig, run

    root = STRECHA / scene
    start = time.perf_counter()
    summary = run(
        ReconstructConfig(
            images=str(root / "images"),
            output=str(work / scene),
            single_camera=True,
            num_threads=2,
            progress=False,
        )
    )
    eR, et = pose_errors(ColmapDataset(work / scene), PairsDataset(root))
    return {
        "registered": f"{summary['registered']} / {summary['images']}",
        "pairs": len(eR),
        "eR": f"{np.median(eR):.2f} / {np.max(eR):.2f}",
        "et": f"{np.median(et):.2f} / {np.max(et):.2f}",
        "wall_s": round(time.perf_counter() - start),
    }


if __name__ == "__main__":
    scenes = sys.argv[1:] or ["fountain_p11", "entry_p10", "herzjesu_p25", "castle_p30"]
    with tempfile.TemporaryDirectory() as work:
        for scene in scenes:
            print(scene, measure(scene, Path(work)), flush=True)
