"""Pictures: colours at known pixels, shapes, PNG round trip."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from common.data.io import read_image
from common.detection import image_to_tensor
from common.models.disk import load_disk
from common.viz import (
    BLUE,
    GREEN,
    RED,
    draw_matches,
    fixed_match_probabilities,
    heatmap_difference,
    keypoint_change,
    keypoint_distribution,
    match_probability_change,
    plot_cumulative_errors,
    save_png,
)

SHARED = Path(__file__).resolve().parents[3] / "shared"
CAPTION = 24  # height of the caption bar above every picture


def _grey(h, w):
    return np.full((h, w, 3), 128, np.uint8)


def test_draw_matches_colours_inliers_green_and_outliers_red():
    im0, im1 = _grey(50, 60), _grey(40, 70)
    kpts0 = np.array([[10.0, 10.0], [10.0, 30.0]])
    kpts1 = np.array([[20.0, 10.0], [20.0, 30.0]])
    pic = draw_matches(im0, im1, kpts0, kpts1, np.array([True, False]))
    assert pic.dtype == np.uint8 and pic.shape == (CAPTION + 50, 60 + 10 + 70, 3)
    # Horizontal lines from x = 10 to x = 20 + 70: pixel x = 40 lies on both.
    # Anti-aliased lines: the colour dominates, blended a little with the grey.
    g, r = pic[CAPTION + 10, 40].astype(int), pic[CAPTION + 30, 40].astype(int)
    assert np.abs(g - GREEN).max() < 20 and np.abs(r - RED).max() < 20
    assert tuple(pic[CAPTION + 20, 40]) == (128, 128, 128)  # between the lines


def test_keypoint_change_marks_discarded_blue_and_kept_red():
    before = np.array([[10.0, 10.0], [30.0, 30.0]])
    after = np.array([[11.0, 10.0]])  # (10, 10) moved by 1 px: kept, not discarded
    pic = keypoint_change(_grey(40, 40), before, after)
    assert tuple(pic[CAPTION + 30, 30]) == BLUE
    assert tuple(pic[CAPTION + 10, 11]) == RED


def test_heatmap_difference_signs():
    before, after = np.zeros((30, 40)), np.zeros((30, 40))
    before[5, 5], after[20, 25] = 0.5, 1.0
    pic = heatmap_difference(_grey(30, 40), before, after)
    fell, rose = pic[CAPTION + 5, 5].astype(int), pic[CAPTION + 20, 25].astype(int)
    assert fell[2] > fell[0] + 50  # blue
    assert rose[0] > rose[2] + 50  # red
    assert tuple(pic[CAPTION + 15, 35]) == tuple(pic[CAPTION + 0, 20])  # unchanged
    with pytest.raises(ValueError, match="do not match"):
        heatmap_difference(_grey(10, 10), before, after)


def test_match_probability_change_colours():
    kpts0 = np.array([[5.0, 5.0], [5.0, 25.0]])
    kpts1 = kpts0.copy()
    pic = match_probability_change(
        _grey(30, 30), _grey(30, 30), kpts0, kpts1, [0.5, 0.5], [0.8, 0.2]
    )
    up, down = pic[CAPTION + 5, 20].astype(int), pic[CAPTION + 25, 20].astype(int)
    assert up[0] > up[2] + 50 and down[2] > down[0] + 50


@pytest.mark.slow
def test_fixed_match_probabilities_is_softmax_of_descriptor_distances():
    model = load_disk(SHARED / "weights/disk_depth.pth").eval()
    image = read_image(SHARED / "data/tum_fr3_office/images/1341847981.726650.png")
    im0, im1 = image[:64, :96], image[4:68, 2:98]
    k = np.array([[10.0, 10.0], [40.0, 20.0], [70.0, 50.0]])
    p = fixed_match_probabilities(model, im0, im1, k, k - [2.0, 4.0])
    with torch.no_grad():
        _, d0 = model(image_to_tensor(im0))
        _, d1 = model(image_to_tensor(im1))
    a = torch.nn.functional.normalize(d0[0, :, [10, 20, 50], [10, 40, 70]], dim=0)
    b = torch.nn.functional.normalize(d1[0, :, [6, 16, 46], [8, 38, 68]], dim=0)
    dist = (a - b).norm(dim=0).double()
    assert p == pytest.approx(torch.softmax(-dist, 0).numpy(), abs=1e-6)
    heat = keypoint_distribution(model, im0)
    assert heat.shape == (64, 96) and heat.sum() == pytest.approx(1.0)


@pytest.mark.slow
def test_plot_and_png_round_trip(tmp_path):
    one = plot_cumulative_errors({"a": [1.0, 2.0, 180.0], "b": [5.0]}, title="x")
    two = plot_cumulative_errors(
        {}, panels={"outdoor": {"a": [1.0]}, "all": {"a": [2.0]}}
    )
    assert one.dtype == np.uint8 and one.ndim == 3 and one.shape[2] == 3
    assert two.shape[1] > one.shape[1]
    assert (one < 250).any()  # something was drawn
    path = save_png(tmp_path / "sub" / "plot.png", one)
    back = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    assert (back == one).all()
