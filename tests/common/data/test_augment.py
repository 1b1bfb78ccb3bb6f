"""Training-pair augmentation: the mapped K agrees with where the image content
went, the photometric change stays in its stated ranges, and the pair stream
applies it repeatably (same images after ``--resume``, fresh ones each epoch)."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import DataConfig, ModelConfig
from common.data import PairsDataset
from common.data.augment import (
    BRIGHTNESS,
    CONTRAST,
    GAMMA,
    augment_image,
    augment_pair,
    pair_augmentation,
)
from common.detection import detect, match_detections
from common.metrics import pair_gt_inlier_mask
from common.models.registry import build_backbone
from common.types import Pair
from learner.step import PairStream
from tests.conftest import SHARED

K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])


def dot_image(x: int, y: int) -> np.ndarray:
    """A black 480 x 640 image with a white 5 x 5 square centred on (x, y)."""
    image = np.zeros((480, 640, 3), np.uint8)
    image[y - 2 : y + 3, x - 2 : x + 3] = 255
    return image


def centroid(image: np.ndarray) -> np.ndarray:
    w = image[..., 0].astype(np.float64)
    ys, xs = np.mgrid[: w.shape[0], : w.shape[1]]
    return np.array([(w * xs).sum(), (w * ys).sum()]) / w.sum()


@pytest.mark.parametrize("seed", range(5))
def test_the_mapped_K_follows_the_image_content(seed):
    # A point seen at pixel p under K is seen at K' K^-1 p in the new image: the
    # square's centroid, measured in the shrunk image, must land there.
    for x, y in ((100, 50), (600, 430), (320, 240)):
        out, K_new = augment_image(dot_image(x, y), K, np.random.default_rng(seed), 0.5)
        assert out.shape[0] < 480  # a factor below 1 was drawn
        expected = (K_new @ np.linalg.inv(K) @ [x, y, 1.0])[:2]
        assert np.abs(centroid(out) - expected).max() < 0.05
        assert 0.5 * 480 - 1 <= out.shape[0] <= 480


def test_off_is_the_identity_and_the_pose_is_untouched():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    out, K_out = augment_image(image, K, np.random.default_rng(1))
    assert np.array_equal(out, image) and np.array_equal(K_out, K)
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    pair = Pair(image, image.copy(), K, K, T, name="p")
    out = augment_pair(pair, np.random.default_rng(2), scale=0.6, photometric=1.0)
    assert np.array_equal(out.T_0to1, T) and out.name == "p"
    assert pair_augmentation(DataConfig()) is None
    with pytest.raises(ValueError, match="scale"):
        augment_image(image, K, rng, scale=0.0)
    with pytest.raises(ValueError, match="photometric"):
        augment_image(image, K, rng, photometric=1.5)


def test_photometric_changes_stay_within_the_stated_ranges():
    # A uniform grey image: its mean can only move between the extreme contrast,
    # brightness and gamma corners, and its spread is the noise (at most 5).
    g = 128 / 255
    lo = np.clip(g * (1 - CONTRAST) - BRIGHTNESS / 255, 0, 1) ** np.exp(GAMMA) * 255
    hi = np.clip(g * (1 + CONTRAST) + BRIGHTNESS / 255, 0, 1) ** np.exp(-GAMMA) * 255
    image = np.full((60, 80, 3), 128, np.uint8)
    means = []
    for seed in range(200):
        out, _ = augment_image(image, K, np.random.default_rng(seed), photometric=1.0)
        assert out.dtype == np.uint8 and out.shape == image.shape
        assert lo - 1 <= out.mean() <= hi + 1
        assert out.std() <= 5.5
        means.append(out.mean())
    # It does vary, over much of that range.
    assert max(means) - min(means) > 0.6 * (hi - lo)


def test_the_two_images_get_their_own_factors_and_scale_ignores_photometric():
    image = np.zeros((480, 640, 3), np.uint8)
    pair = Pair(image, image, K, K, np.eye(4))
    shapes = []
    for seed in range(10):
        a = augment_pair(pair, np.random.default_rng(seed), scale=0.5)
        b = augment_pair(pair, np.random.default_rng(seed), 0.5, photometric=1.0)
        assert np.array_equal(a.K0, b.K0) and np.array_equal(a.K1, b.K1)
        shapes.append(a.image0.shape != a.image1.shape)
    assert sum(shapes) >= 8


class Images:
    """Three pairs of random images, as a dataset."""

    def __init__(self) -> None:
        rng = np.random.default_rng(0)
        self.pairs = [
            Pair(*rng.integers(0, 256, (2, 48, 64, 3), dtype=np.uint8), K, K, np.eye(4))
            for _ in range(3)
        ]

    def __len__(self) -> int:
        return 3

    def __getitem__(self, i: int) -> Pair:
        return self.pairs[i]


def test_the_stream_augments_repeatably_and_afresh_each_epoch():
    augment = pair_augmentation(DataConfig(augment_scale=0.5, augment_photometric=1))
    data = Images()
    run = PairStream(data, seed=7, augment=augment)
    first, ids0 = run.next_batch(3)
    second, ids1 = run.next_batch(3)
    resumed = PairStream(data, seed=7, cursor=3, augment=augment)
    again, _ = resumed.next_batch(3)
    for a, b in zip(second, again, strict=True):
        assert np.array_equal(a.image0, b.image0) and np.array_equal(a.K1, b.K1)
    # The same pair in the next epoch is changed differently, and never in place.
    by_id = {i: p for i, p in zip(ids0, first, strict=True)}
    for i, p in zip(ids1, second, strict=True):
        assert not np.array_equal(p.K0, by_id[i].K0)
    assert all(p.image0.shape == (48, 64, 3) for p in data.pairs)


def gt_share(model, pair: Pair) -> float:
    """Share of the test procedure's MNN matches that the ground truth accepts."""
    det0, det1 = detect(model, pair.image0), detect(model, pair.image1)
    m = match_detections(det0, det1)
    kpts0, kpts1 = det0.kpts[m.idx0].numpy(), det1.kpts[m.idx1].numpy()
    return float(pair_gt_inlier_mask(pair, kpts0, kpts1).mean())


def test_a_real_pair_keeps_its_ground_truth_after_augmentation():
    # Fountain pair with its true pose: the matches of pretrained XFeat on the
    # augmented images agree with the mapped K's as often as on the originals,
    # while the unmapped K's (the shrink ignored) lose most of them.
    fountain = SHARED / "data" / "train" / "strecha" / "fountain_p11"
    pair = PairsDataset(fountain, max_image_dim=640)[0]
    model, _ = build_backbone(ModelConfig())
    model.eval()
    before = gt_share(model, pair)
    out = augment_pair(pair, np.random.default_rng(0), scale=0.7, photometric=1.0)
    assert out.image0.shape != pair.image0.shape
    after = gt_share(model, out)
    unmapped = Pair(out.image0, out.image1, pair.K0, pair.K1, pair.T_0to1)
    unmapped = gt_share(model, unmapped)
    # Shrunk images localise key points less finely, so a few matches drop out
    # of the GT's threshold (0.57 -> 0.53 here); ignoring the shrink drops nearly
    # all of them (0.01).
    assert before > 0.4 and after > 0.8 * before
    assert unmapped < 0.2 * after
