"""Descriptor lookup conventions: SuperPoint's cell centres at 8j + 3.5, DISK's
pixel x at index x; hand-made maps with known values, random maps against a loop
bilinear sample, and DISK against kornia's reference read-out."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from common.models.dense import bilinear_lookup, crop_map
from common.models.disk import DISK
from common.models.superpoint import SuperPoint


def linear_map(h: int, w: int) -> torch.Tensor:
    """(1, 3, h, w): entry (i, j) holds (j, i, 1), a linear function of the index."""
    i, j = torch.meshgrid(
        torch.arange(h, dtype=torch.float64),
        torch.arange(w, dtype=torch.float64),
        indexing="ij",
    )
    return torch.stack([j, i, torch.ones_like(i)])[None]


def test_superpoint_cell_centres_and_midpoints():
    h, w = 4, 6
    dense = linear_map(h, w)
    centres = [(i, j) for i in range(h) for j in range(w)]
    kpts = torch.tensor([[[8 * j + 3.5, 8 * i + 3.5] for i, j in centres]])
    out = bilinear_lookup(dense, kpts, stride=8, offset=3.5)[0]
    expected = torch.tensor([[j, i, 1.0] for i, j in centres], dtype=torch.float64)
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-12)
    # Halfway between the centres of (1, 2) and (1, 3), and of (1, 2) and (2, 2).
    mid = torch.tensor([[[8 * 2 + 7.5, 8 * 1 + 3.5], [8 * 2 + 3.5, 8 * 1 + 7.5]]])
    out = bilinear_lookup(dense, mid, stride=8, offset=3.5)[0]
    torch.testing.assert_close(
        out, torch.tensor([[2.5, 1.0, 1.0], [2.0, 1.5, 1.0]], dtype=torch.float64)
    )
    # Between the image edge and the first centre: the edge cell.
    edge = bilinear_lookup(dense, torch.tensor([[[0.0, 0.0]]]), stride=8, offset=3.5)
    torch.testing.assert_close(edge[0, 0], torch.tensor([0.0, 0.0, 1.0]).double())


def test_superpoint_describe_normalises_cells_then_result():
    g = torch.Generator().manual_seed(0)
    desc = torch.randn(1, 256, 3, 4, generator=g, dtype=torch.float64)
    model = SuperPoint()
    kpts = torch.tensor([[[8 * 2 + 3.5, 8 * 1 + 3.5], [8 * 1 + 7.5, 8 * 2 + 3.5]]])
    out = model.describe(desc, kpts)[0]
    assert out.shape == (2, 256)
    torch.testing.assert_close(out[0], F.normalize(desc[0, :, 1, 2], dim=0))
    # Magic Leap's order: unit cells, interpolate, normalise again.
    a = F.normalize(desc[0, :, 2, 1], dim=0)
    b = F.normalize(desc[0, :, 2, 2], dim=0)
    torch.testing.assert_close(out[1], F.normalize(a + b, dim=0))
    torch.testing.assert_close(out.norm(dim=-1), torch.ones(2).double())


def test_disk_pixel_is_index():
    h, w = 5, 7
    dense = linear_map(h, w)
    kpts = torch.tensor([[[0.0, 0.0], [6.0, 4.0], [3.0, 2.0], [3.5, 2.0], [2.0, 1.25]]])
    out = bilinear_lookup(dense, kpts, stride=1.0, offset=0.0)[0]
    expected = torch.tensor(
        [[0, 0, 1], [6, 4, 1], [3, 2, 1], [3.5, 2, 1], [2, 1.25, 1]],
        dtype=torch.float64,
    )
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-12)
    g = torch.Generator().manual_seed(1)
    desc = torch.randn(1, 128, h, w, generator=g, dtype=torch.float64)
    got = DISK().describe(desc, torch.tensor([[[3.0, 2.0], [3.5, 2.0]]]))[0]
    torch.testing.assert_close(got[0], F.normalize(desc[0, :, 2, 3], dim=0))
    mid = (desc[0, :, 2, 3] + desc[0, :, 2, 4]) / 2
    torch.testing.assert_close(got[1], F.normalize(mid, dim=0))


def test_one_wide_map_and_bad_shapes():
    dense = torch.arange(3, dtype=torch.float64).view(1, 1, 3, 1)  # one column
    out = bilinear_lookup(dense, torch.tensor([[[5.0, 11.5]]]), stride=8, offset=3.5)
    assert float(out[0, 0, 0]) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="kpts"):
        bilinear_lookup(dense, torch.zeros(1, 2), stride=1, offset=0)
    with pytest.raises(ValueError, match="batch"):
        bilinear_lookup(dense, torch.zeros(2, 1, 2), stride=1, offset=0)
    assert crop_map(torch.zeros(1, 16, 24), (10, 20)).shape == (1, 10, 20)


def test_cell_log_softmax_against_loops():
    import math

    from common.models.dense import cell_log_softmax

    g = torch.Generator().manual_seed(0)
    logits = torch.randn(1, 5, 7, generator=g) * 3
    out = cell_log_softmax(logits, 4)
    for y in range(5):
        for x in range(7):
            y0, x0 = (y // 4) * 4, (x // 4) * 4
            tile = logits[0, y0 : y0 + 4, x0 : x0 + 4]  # partial tiles at the edges
            expected = logits[0, y, x] - math.log(tile.exp().sum())
            assert abs(out[0, y, x].item() - expected.item()) < 1e-5


def _hand_bilinear(dense, x, y, stride, offset):
    """One bilinear sample of ``dense`` ``(D, h, w)`` by loops: entry ``j`` centred
    at pixel ``stride * j + offset``, coordinates clamped to the outer centres."""
    h, w = dense.shape[1:]
    u = min(max((x - offset) / stride, 0.0), w - 1.0)
    v = min(max((y - offset) / stride, 0.0), h - 1.0)
    j0, i0 = int(u), int(v)
    j1, i1 = min(j0 + 1, w - 1), min(i0 + 1, h - 1)
    a, b = u - j0, v - i0
    return (
        (1 - a) * (1 - b) * dense[:, i0, j0]
        + a * (1 - b) * dense[:, i0, j1]
        + (1 - a) * b * dense[:, i1, j0]
        + a * b * dense[:, i1, j1]
    )


@pytest.mark.parametrize("backbone", ["superpoint", "disk"])
def test_describe_matches_a_hand_bilinear_sample(backbone):
    """Random (non-linear) maps, random fractional key points over the whole
    image, edges included: each backbone's describe against loops."""
    g = torch.Generator().manual_seed(2)
    H, W = 40, 56
    if backbone == "superpoint":
        model, stride, offset, shape = SuperPoint(), 8.0, 3.5, (1, 256, 5, 7)
    else:
        model, stride, offset, shape = DISK(), 1.0, 0.0, (1, 128, H, W)
    desc = torch.randn(*shape, generator=g, dtype=torch.float64)
    kpts = torch.rand(1, 60, 2, generator=g, dtype=torch.float64) * (W - 1)
    kpts[..., 1] *= (H - 1) / (W - 1)
    kpts[0, :4] = torch.tensor([[0.0, 0.0], [W - 1.0, H - 1.0], [2.0, 38.5], [55, 1]])
    got = model.describe(desc, kpts)[0]
    # SuperPoint (Magic Leap's order): unit cells, interpolate, normalise again.
    dense = F.normalize(desc[0], dim=0) if backbone == "superpoint" else desc[0]
    for n, (x, y) in enumerate(kpts[0].tolist()):
        ref = F.normalize(_hand_bilinear(dense, x, y, stride, offset), dim=0)
        torch.testing.assert_close(got[n], ref, rtol=0, atol=1e-12)


def test_disk_matches_kornias_reference_descriptors():
    """Our DISK.describe (bilinear, grid_sample) against kornia's own read-out of
    DISK descriptors at its detected key points (integer indexing of the dense
    map, ``DISKFeatures``), on the same weights and a real image: the pixel
    convention of describe is DISK's."""
    from pathlib import Path

    import kornia.feature as KF
    import numpy as np

    from common.data.io import read_image
    from common.models.disk import load_disk

    shared = Path(__file__).resolve().parents[4] / "shared"
    weights = shared / "weights/disk_depth.pth"
    image = read_image(shared / "data/reichstag/test/images/05461164_9050854768.jpg")
    crop = np.ascontiguousarray(image[100:196, 300:428])  # (96, 128, 3)
    x = torch.from_numpy(crop).permute(2, 0, 1)[None].float() / 255.0
    ref = KF.DISK(desc_dim=128)
    state = torch.load(weights, map_location="cpu", weights_only=True)
    ref.load_state_dict(state["extractor"])
    ours = load_disk(weights)
    with torch.no_grad():
        f = ref.eval()(x, n=200, window_size=5)[0]
        _, dense = ours.eval()(x)
        got = ours.describe(dense, f.keypoints[None])[0]
    assert len(f.keypoints) > 50
    expected = F.normalize(f.descriptors, dim=-1)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=0)
