"""The deterministic test procedure: NMS, threshold, border, top-k, describe, MNN."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from common.data.io import read_image
from common.detection import (
    candidate_mask,
    detect,
    match_detections,
    nms_mask,
    rank_candidates,
    select_keypoints,
    strongest_mask,
)
from common.models.disk import load_disk
from common.models.superpoint import SuperPoint

SHARED = Path(__file__).resolve().parents[3] / "shared"
IMAGE = SHARED / "data/reichstag/test/images/05461164_9050854768.jpg"
DISK_WEIGHTS = SHARED / "weights/disk_depth.pth"


def _nms_loops(scores: np.ndarray, r: int) -> np.ndarray:
    H, W = scores.shape
    out = np.zeros_like(scores, dtype=bool)
    for y in range(H):
        for x in range(W):
            win = scores[max(0, y - r) : y + r + 1, max(0, x - r) : x + r + 1]
            out[y, x] = scores[y, x] >= win.max()
    return out


@pytest.mark.parametrize("radius", [1, 2, 4])
def test_nms_matches_brute_force(radius):
    rng = np.random.default_rng(radius)
    scores = rng.random((2, 23, 31)).astype(np.float32)
    got = nms_mask(torch.from_numpy(scores), radius).numpy()
    for b in range(2):
        assert (got[b] == _nms_loops(scores[b], radius)).all()


def test_select_keypoints_hand_map():
    s = torch.zeros(30, 40)
    s[10, 10] = 0.9  # kept
    s[11, 12] = 0.5  # within radius 4 of (10, 10): suppressed
    s[10, 25] = 0.7  # kept
    s[15, 2] = 0.8  # x = 2 is inside the 4-pixel border: removed
    s[20, 20] = 0.0001  # below 0.00015: removed
    s[25, 30] = 0.3  # kept
    s[24, 35] = 0.2  # x = 35 < 40 - 4, y = 24 < 30 - 4, 5 px from (30, 25): kept
    kpts, vals = select_keypoints(s, threshold=0.00015)
    assert kpts.tolist() == [[10, 10], [25, 10], [30, 25], [35, 24]]
    assert vals.tolist() == pytest.approx([0.9, 0.7, 0.3, 0.2])
    kpts, _ = select_keypoints(s, threshold=0.00015, max_keypoints=2)
    assert kpts.tolist() == [[10, 10], [25, 10]]
    # x = 36 and y = 26 are in the border (W - 4 = 36, H - 4 = 26).
    s[24, 35], s[24, 36], s[26, 20] = 0.0, 0.2, 0.2
    kpts, _ = select_keypoints(s, threshold=0.00015)
    assert kpts.tolist() == [[10, 10], [25, 10], [30, 25]]


def test_select_keypoints_without_threshold_keeps_local_maxima():
    rng = np.random.default_rng(0)
    # All scores negative (like logits): without a threshold the maxima survive.
    s = torch.from_numpy(rng.random((40, 50)).astype(np.float32)) - 2.0
    kpts, vals = select_keypoints(s, threshold=None, nms_radius=4, border=4)
    expected = _nms_loops(s.numpy(), 4)
    expected[:4], expected[-4:], expected[:, :4], expected[:, -4:] = (False,) * 4
    ys, xs = np.nonzero(expected)
    assert sorted(map(tuple, kpts.int().tolist())) == sorted(zip(xs, ys, strict=True))
    assert (vals[:-1] >= vals[1:]).all()  # strongest first
    assert len(vals) > 10 and (vals < 0).all()


def test_candidate_mask_is_threshold_nms_and_border_by_loops():
    """Training's ``sampling.candidates=test`` support, batched, against loops."""
    rng = np.random.default_rng(3)
    scores = rng.random((2, 21, 27)).astype(np.float32)
    got = candidate_mask(torch.from_numpy(scores), threshold=0.3).numpy()
    for b in range(2):
        expected = _nms_loops(scores[b], 4) & (scores[b] >= 0.3)
        expected[:4], expected[-4:], expected[:, :4], expected[:, -4:] = (False,) * 4
        assert (got[b] == expected).all()
        # The same set as the test procedure's key points before its top-k.
        kpts, _ = select_keypoints(
            torch.from_numpy(scores[b]), threshold=0.3, max_keypoints=None
        )
        ys, xs = np.nonzero(got[b])
        assert sorted(map(tuple, kpts.int().tolist())) == sorted(
            zip(xs, ys, strict=True)
        )


@pytest.fixture(scope="module")
def disk():
    return load_disk(DISK_WEIGHTS).eval()


@pytest.fixture(scope="module")
def crop():
    return read_image(IMAGE)[100:196, 300:428]  # (96, 128, 3)


def test_detect_disk_is_the_procedure_on_its_scores(disk, crop):
    det = detect(disk, crop, max_keypoints=50)
    with torch.no_grad():
        score, desc = disk(torch.from_numpy(crop).permute(2, 0, 1)[None] / 255.0)
        scores = disk.detection_scores(score)[0].numpy()
    # Independent selection: loops for NMS, then threshold, border, sort.
    keep = _nms_loops(scores, 4) & (scores >= disk.test_threshold)
    keep[:4], keep[-4:], keep[:, :4], keep[:, -4:] = (False,) * 4
    ys, xs = np.nonzero(keep)
    order = np.argsort(-scores[ys, xs], kind="stable")[:50]
    assert len(det) == min(50, len(ys)) > 10
    assert det.kpts.numpy().tolist() == np.stack([xs, ys], 1)[order].tolist()
    assert det.scores.numpy() == pytest.approx(scores[ys, xs][order])
    assert det.desc.shape == (len(det), 128)
    assert torch.allclose(det.desc.norm(dim=1), torch.ones(len(det)), atol=1e-5)
    # DISK's descriptor at an integer pixel is the dense map's column there.
    x, y = det.kpts[0].long().tolist()
    ref = torch.nn.functional.normalize(desc[0, :, y, x], dim=0)
    assert torch.allclose(det.desc[0], ref, atol=1e-5)


def test_mnn_of_an_image_with_itself_is_the_identity(disk, crop):
    det = detect(disk, crop, max_keypoints=200)
    m = match_detections(det, det)
    assert len(m) == len(det)
    assert (m.idx0 == m.idx1).all()


def test_superpoint_threshold_is_applied():
    """The paper's threshold 0.00015 decides which local maxima survive. Random
    weights give every pixel about 1/65, far above it; a strong dustbin (its
    logit raised by 8.7 and made 50x more sensitive to the image) pulls the
    scores to 1.1e-4 .. 1.6e-4, across it. The result must then equal an
    independent selection (loops) at exactly that threshold, which removes some
    local maxima and keeps others."""
    torch.manual_seed(0)
    model = SuperPoint().eval()
    with torch.no_grad():
        model.convPb.weight[64].mul_(50.0)
        model.convPb.bias[64] = 8.7
    image = (np.random.default_rng(0).random((64, 80, 3)) * 255).astype(np.uint8)
    assert model.test_threshold == 0.00015
    det = detect(model, image, max_keypoints=2000)
    with torch.no_grad():
        score, _ = model(torch.from_numpy(image).permute(2, 0, 1)[None] / 255.0)
        scores = model.detection_scores(score)[0, :64, :80].numpy()
    maxima = _nms_loops(scores, 4)
    maxima[:4], maxima[-4:], maxima[:, :4], maxima[:, -4:] = (False,) * 4
    above = maxima & (scores >= 0.00015)
    assert above.sum() > 5 and (maxima & ~above).sum() > 5  # the threshold bites
    ys, xs = np.nonzero(above)
    order = np.argsort(-scores[ys, xs], kind="stable")
    assert det.kpts.numpy().tolist() == np.stack([xs, ys], 1)[order].tolist()
    assert det.scores.numpy() == pytest.approx(scores[ys, xs][order])
    assert det.desc.shape == (len(det), 256)
    none = detect(model, image, threshold=1.0)  # no softmax score reaches 1
    assert len(none) == 0 and none.desc.shape[0] == 0


def test_strongest_mask_is_the_top_k_of_the_kept_pixels_by_order_alone():
    """Against a sort of each image's kept scores; unchanged under a shift and a
    positive scale; all kept pixels where fewer than k are kept."""
    g = torch.Generator().manual_seed(2)
    scores = torch.rand(2, 6, 9, generator=g)
    keep = torch.rand(2, 6, 9, generator=g) < 0.5
    keep[1] = False
    keep[1, 0, :3] = True  # 3 kept pixels, k = 10
    mask = strongest_mask(scores, keep, 10)
    kept = scores[0][keep[0]]
    tenth = kept.sort(descending=True).values[9]
    assert torch.equal(mask[0], keep[0] & (scores[0] >= tenth))
    assert int(mask[0].sum()) == 10
    assert torch.equal(mask[1], keep[1])
    moved = strongest_mask(3.0 * scores - 7.0, keep, 10)
    assert torch.equal(moved, mask)


def test_rank_candidates_are_the_strongest_isolated_peaks_inside_the_border():
    """Hand-placed peaks on a flat map: a peak within the border and one beside a
    higher neighbour (inside the NMS radius) are never candidates; of the rest
    the k highest are, whatever the threshold of the test procedure."""
    scores = torch.full((1, 40, 40), 0.01)
    peaks = {(10, 10): 0.9, (30, 10): 0.7, (10, 30): 0.5, (30, 30): 0.3}
    for (x, y), v in peaks.items():
        scores[0, y, x] = v
    scores[0, 2, 20] = 1.0  # inside the 4-pixel border
    scores[0, 12, 12] = 0.8  # suppressed by (10, 10)
    mask = rank_candidates(scores, 3)
    assert sorted(map(tuple, torch.nonzero(mask[0]).flip(1).tolist())) == [
        (10, 10),
        (10, 30),
        (30, 10),
    ]
    assert int(rank_candidates(scores, 4).sum()) == 4
