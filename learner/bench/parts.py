"""The Ray-free measurements of ``rfp bench``: black-box cost per run (section 1) and
the learner's cost per pair (section 3), with their synthetic inputs and statistics.

Timings use ``time.perf_counter`` around the same functions the trainer calls
(``RolloutWorker.run_one``; ``common.sampling`` and the backbone's methods in the
order of ``Learner._sample_pair``), with a CUDA synchronisation before each reading
when the work runs on a GPU, so asynchronous kernels are charged to their stage.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator

import cv2
import numpy as np
import torch

from common import sampling
from common.config import EstimatorConfig, ModelConfig, SamplingConfig
from common.detection import image_to_tensor
from common.geometry import essential_from_pose
from common.models.registry import build_backbone
from common.types import Pair, RolloutTask
from learner.reinforce import reinforce_surrogate
from rollout.worker import RolloutWorker

#: Image of the synthetic correspondence scenes (the size of ``make_scene`` in the
#: estimator tests, whose geometry is reproduced here: benchmarks import no tests).
SCENE_W, SCENE_H = 1024, 768
#: An outlier lies at least this far (pixels) from its true epipolar line.
OUTLIER_MIN_PX = 10.0


def stats_ms(times_s: list[float]) -> dict[str, float]:
    """Median and spread (quartiles, min, max) of timings, in milliseconds."""
    t = np.asarray(times_s, dtype=np.float64) * 1e3
    q25, q50, q75 = np.percentile(t, [25, 50, 75])
    return {
        "median_ms": float(q50),
        "q25_ms": float(q25),
        "q75_ms": float(q75),
        "min_ms": float(t.min()),
        "max_ms": float(t.max()),
    }


def synthetic_correspondences(
    num: int, outlier_frac: float, noise_px: float = 0.5, seed: int = 0
) -> dict:
    """Pixel correspondences of random 3D points seen by two cameras (1024x768).

    Camera 1 is rotated by 12 degrees about (0.3, 1, 0.2) and displaced by
    (1.5, 0.2, 0.5); points lie at depth 2..6. The first ``round(outlier_frac * num)``
    matches are outliers: uniform pixels of image 1 at least 10 px from the true
    epipolar line. Returns kpts0, kpts1 ``(K, 2)``, K0, K1, T_0to1 ``(4, 4)``.
    """
    rng = np.random.default_rng(seed)
    K0 = np.array([[800.0, 0, 512], [0, 800.0, 384], [0, 0, 1]])
    K1 = np.array([[840.0, 0, 522], [0, 832.0, 379], [0, 0, 1]])
    axis = np.array([0.3, 1.0, 0.2])
    R = cv2.Rodrigues(axis / np.linalg.norm(axis) * np.radians(12.0))[0]
    t = np.array([1.5, 0.2, 0.5])
    size = np.array([SCENE_W, SCENE_H], dtype=np.float64)
    kpts0, kpts1 = np.zeros((0, 2)), np.zeros((0, 2))
    while len(kpts0) < num:
        # Rejection sampling in blocks: most points stay in view of camera 1.
        x = rng.uniform(0, 1, (2 * num, 2)) * size  # (2K, 2)
        rays = np.linalg.solve(K0, np.c_[x, np.ones(len(x))].T).T  # (2K, 3)
        X1 = (R @ (rays * rng.uniform(2.0, 6.0, (len(x), 1))).T).T + t
        p1 = (K1 @ X1.T).T
        p1 = p1[:, :2] / p1[:, 2:]
        keep = (X1[:, 2] > 0.5) & np.all((p1 >= 0) & (p1 < size), axis=1)
        kpts0 = np.concatenate([kpts0, x[keep]])[:num]
        kpts1 = np.concatenate([kpts1, p1[keep]])[:num]
    kpts0 = kpts0 + rng.normal(0, noise_px, kpts0.shape)
    kpts1 = kpts1 + rng.normal(0, noise_px, kpts1.shape)
    n_out = int(round(outlier_frac * num))
    F = np.linalg.inv(K1).T @ essential_from_pose(R, t) @ np.linalg.inv(K0)
    lines = (F @ np.c_[kpts0[:n_out], np.ones(n_out)].T).T  # (n_out, 3)
    todo = np.arange(n_out)
    while len(todo):
        p = rng.uniform(0, 1, (len(todo), 2)) * size
        dist = np.abs(np.sum(lines[todo, :2] * p, axis=1) + lines[todo, 2])
        far = dist / np.hypot(lines[todo, 0], lines[todo, 1]) > OUTLIER_MIN_PX
        kpts1[todo[far]] = p[far]
        todo = todo[~far]
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return dict(kpts0=kpts0, kpts1=kpts1, K0=K0, K1=K1, T_0to1=T)


def correspondence_task(
    scene: dict, seed: int, pair_id: int = 0, run_id: int = 0
) -> RolloutTask:
    """A black-box task of a :func:`synthetic_correspondences` scene."""
    return RolloutTask(
        pair_id=pair_id,
        run_id=run_id,
        kpts0=scene["kpts0"],
        kpts1=scene["kpts1"],
        K0=scene["K0"],
        K1=scene["K1"],
        T_0to1=scene["T_0to1"],
        seed=seed,
    )


@contextlib.contextmanager
def one_cv2_thread() -> Iterator[None]:
    """OpenCV on one thread, as inside a rollout actor; restored afterwards."""
    before = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def blackbox_cost(
    estimator: str,
    num: int,
    outlier_frac: float,
    repeats: int,
    hypotheses: int = 16,
) -> dict:
    """Time per black-box run (``RolloutWorker.run_one``) on one OpenCV thread.

    Each repeat is a fresh scene and seed, so the spread covers the estimator's
    variation between correspondence sets of the same size and outlier ratio.
    """
    cfg = EstimatorConfig(name=estimator, hypotheses=hypotheses)
    worker = RolloutWorker(cfg, limit_threads=False)
    times, failed = [], 0
    with one_cv2_thread():
        for r in range(repeats):
            scene = synthetic_correspondences(num, outlier_frac, seed=1000 * num + r)
            result = worker.run_one(correspondence_task(scene, seed=r))
            times.append(result.time_s)
            failed += result.failed
    return {
        "estimator": estimator,
        "correspondences": num,
        "outlier_ratio": outlier_frac,
        "repeats": repeats,
        "failure_rate": failed / repeats,
        **stats_ms(times),
    }


class StageTimer:
    """Wall time per named stage; ``sync`` runs before each clock reading."""

    def __init__(self, sync: Callable[[], None]) -> None:
        self.sync = sync
        self.seconds: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        self.sync()
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.sync()
            self.seconds[name] = self.seconds.get(name, 0.0) + (
                time.perf_counter() - t0
            )


def device_sync(device: torch.device) -> Callable[[], None]:
    if device.type == "cuda":
        return lambda: torch.cuda.synchronize(device)
    return lambda: None


LEARNER_STAGES = ("forward", "keypoints", "mnn", "matches", "backward")


def learner_pair_cost(
    model: torch.nn.Module,
    pair: Pair,
    sc: SamplingConfig,
    device: torch.device,
    generator: torch.Generator,
) -> dict[str, float]:
    """Seconds per stage of one pair, in the order of ``Learner._sample_pair``.

    forward: both images through the backbone; keypoints: heat map, log density,
    ``n_X`` draws of N pixels (``sc.replacement`` as in training), their
    log-probability and descriptor look-up;
    mnn: the ``n_X`` mutual-nearest-neighbour matchings (without NG-RANSAC's ratio,
    which the trainer computes only for NG-RANSAC); matches: ``n_M`` match draws
    per key-point sample, their log-probability and the task arrays copied to the
    CPU; backward: the REINFORCE surrogate of ``n_X * n_M`` (random) losses.
    """
    timer = StageTimer(device_sync(device))
    model.zero_grad(set_to_none=True)
    nX, nM, N = sc.keypoint_samples, sc.match_samples, sc.num_keypoints
    with timer("forward"):
        outs = [model(image_to_tensor(im, device)) for im in (pair.image0, pair.image1)]
    kpts, desc, logp = [], [], []
    with timer("keypoints"):
        for (score, desc_map), im in zip(outs, (pair.image0, pair.image1), strict=True):
            logits = model.keypoint_logits(score, im.shape[:2])  # (1, H, W)
            log_density = sampling.keypoint_log_density(logits)
            idx = sampling.sample_keypoints(
                log_density, nX, N, generator, sc.replacement
            )  # (1, S, N)
            logp.append(sampling.keypoint_log_prob(log_density, idx, sc.replacement)[0])
            k = sampling.index_to_pixel(idx[0], im.shape[1])  # (S, N, 2)
            d = model.describe(desc_map, k.reshape(1, -1, 2))  # (1, S * N, D)
            kpts.append(k)
            desc.append(d.view(nX, idx.shape[-1], -1))
    with timer("mnn"):
        mnns = [
            sampling.mutual_nearest_neighbours(
                desc[0][x], desc[1][x], kpts[1][x], ratio=False
            )
            for x in range(nX)
        ]
    logp_matches = []
    with timer("matches"):
        for x, mnn in enumerate(mnns):
            k = sampling.num_match_draws(len(mnn), sc.match_fraction)
            draws = sampling.sample_matches(mnn.dist, nM, k, generator)  # (nM, k)
            logp_matches.append(sampling.match_log_prob(mnn.dist, draws))
            m0 = kpts[0][x][mnn.idx0].detach().cpu().numpy()  # (K, 2)
            m1 = kpts[1][x][mnn.idx1].detach().cpu().numpy()
            sel = draws.cpu().numpy()
            _ = [(m0[s].astype(np.float64), m1[s].astype(np.float64)) for s in sel]
    losses = torch.rand(nX, nM, generator=torch.Generator().manual_seed(0)) * 25.0
    with timer("backward"):
        surrogate = reinforce_surrogate(
            losses.to(device), logp[0] + logp[1], torch.stack(logp_matches)
        )
        surrogate.backward()
    out = dict(timer.seconds)
    out["num_mnn"] = float(np.mean([len(m) for m in mnns]))
    return out


def learner_cost(
    backbone: str,
    device: torch.device,
    pairs: list[Pair],
    sc: SamplingConfig,
    repeats: int,
    weights: str | None = None,
) -> list[dict]:
    """Median milliseconds per stage of one pair, one row per pair (image size).

    One untimed pair first (the smallest) pays the one-off costs (allocator, kernel
    selection) for all sizes.
    """
    model, message = build_backbone(ModelConfig(backbone=backbone, weights=weights))
    model = model.to(device).train()
    generator = torch.Generator(device=device).manual_seed(0)
    smallest = min(pairs, key=lambda p: p.image0.size)
    learner_pair_cost(model, smallest, sc, device, generator)
    rows = []
    for pair in pairs:
        runs = [
            learner_pair_cost(model, pair, sc, device, generator)
            for _ in range(repeats)
        ]
        H, W = pair.image0.shape[:2]
        row: dict = {
            "backbone": backbone,
            "weights": message.split(":", 1)[-1].strip(),
            "device": device.type,
            "height": H,
            "width": W,
            "repeats": repeats,
            "num_mnn": float(np.mean([r["num_mnn"] for r in runs])),
        }
        totals = [sum(r[s] for s in LEARNER_STAGES) for r in runs]
        for stage in LEARNER_STAGES:
            row[f"{stage}_ms"] = float(np.median([r[stage] for r in runs]) * 1e3)
        row["total_ms"] = float(np.median(totals) * 1e3)
        row["total_spread_ms"] = [float(min(totals) * 1e3), float(max(totals) * 1e3)]
        rows.append(row)
    return rows


def parse_size(text: str) -> tuple[int, int]:
    """``"480x640"`` (height x width) to ``(480, 640)``."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(
            f"image size {text!r}: expected HEIGHTxWIDTH, e.g. 480x640"
        ) from None
    if h < 8 or w < 8:
        raise ValueError(f"image size {text!r}: at least 8x8")
    return h, w
