"""``rfp diagnose --what displacement``: norms and cosines of hand-worked moves,
and the real network through the stage, which reads no data."""

from __future__ import annotations

import json
import math

import pytest
import torch

from common.config import ModelConfig
from common.models.registry import build_backbone
from learner.diagnose import DiagnoseConfig, main
from learner.displacement import displacement_table, displacements


def _state(w, b):
    return {
        "w": torch.tensor(w),
        "b": torch.tensor(b),
        "frozen": torch.tensor([7.0]),
        "count": torch.tensor(3),
    }


def test_norms_and_cosines_of_hand_worked_moves():
    ref = _state([1.0, 2.0], [0.5])
    # Moves: A (3, 4 | 0), B (3, 0 | 4), C = 2 A.
    states = {
        "A": _state([4.0, 6.0], [0.5]),
        "B": _state([4.0, 2.0], [4.5]),
        "C": _state([7.0, 10.0], [0.5]),
    }
    r = displacements(ref, states)
    assert list(r) == ["w", "b", "all"]  # frozen and the integer buffer left out
    assert r["w"]["norm"] == pytest.approx({"A": 5.0, "B": 3.0, "C": 10.0})
    assert r["w"]["relative"]["A"] == pytest.approx(5.0 / math.sqrt(5.0))
    assert r["w"]["cosine"] == pytest.approx({"A|B": 9 / 15, "A|C": 1.0, "B|C": 0.6})
    # Only B moved the bias: a cosine with a network that did not move is None.
    assert r["b"]["norm"] == pytest.approx({"A": 0.0, "B": 4.0, "C": 0.0})
    assert r["b"]["cosine"] == {"A|B": None, "A|C": None, "B|C": None}
    # Over all moved tensors: (3, 4, 0) . (3, 0, 4) = 9 over 5 x 5.
    assert r["all"]["size"] == 3
    assert r["all"]["cosine"] == pytest.approx({"A|B": 0.36, "A|C": 1.0, "B|C": 0.36})
    table = displacement_table(r)
    assert "| A vs B | +0.600 | - | +0.360 |" in table


def test_nothing_moved_and_a_missing_tensor():
    ref = _state([1.0, 2.0], [0.5])
    assert displacements(ref, {"A": _state([1.0, 2.0], [0.5])}) == {}
    broken = _state([1.0, 2.0], [0.5])
    del broken["b"]
    with pytest.raises(ValueError, match="A: no tensor 'b'"):
        displacements(ref, {"A": broken})


def test_real_network_through_the_stage(tmp_path):
    model, _ = build_backbone(ModelConfig(backbone="xfeat"))
    state = model.net.state_dict()
    key = next(k for k in state if k.endswith("keypoint_head.3.bias"))
    delta = torch.linspace(-1, 1, state[key].numel()).view_as(state[key])
    paths = []
    for name, s in (("a", 1.0), ("b", 2.0), ("c", -1.0)):
        moved = {k: v.clone() for k, v in state.items()}
        moved[key] = moved[key] + s * delta
        paths.append(f"{name}={tmp_path / name}.pt")
        torch.save(moved, tmp_path / f"{name}.pt")
    cfg = DiagnoseConfig(
        what="displacement",
        overrides=("model.backbone=xfeat",),
        weights=tuple(paths),
        output=str(tmp_path / "out"),
    )
    result = json.loads(main(cfg).read_text())
    (moved_key,) = [k for k in result if k != "all"]
    assert moved_key.endswith("keypoint_head.3.bias")
    r = result[moved_key]
    assert r["norm"]["b"] == pytest.approx(2 * float(delta.norm()), rel=1e-6)
    assert r["cosine"] == pytest.approx({"a|b": 1.0, "a|c": -1.0, "b|c": -1.0})
    assert (tmp_path / "out" / "displacement.md").exists()


def test_displacement_without_weights_says_what_it_needs(tmp_path):
    cfg = DiagnoseConfig(what="displacement", output=str(tmp_path))
    with pytest.raises(ValueError, match="needs --weights"):
        main(cfg)
