"""Validation during training: the broadcast carries every network the evaluator
runs, and with NG-RANSAC it validates with the broadcast guidance network."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from common.config import Config, with_overrides
from common.evaluation import (
    NetworkMethod,
    eval_estimator_config,
    evaluate_matches,
    pair_rng,
)
from common.models.ngransac import NGRansacNet, load_ngransac
from common.models.registry import build_backbone
from learner.metrics import flat_metrics
from rollout.evaluator import ValidationWorker, broadcast_state

WEIGHTS = Path(__file__).resolve().parents[2] / ".." / "shared" / "weights"
PUBLIC_NET = WEIGHTS / "ngransac_weights_e2e_E_rs_r0.80_.net"

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _config() -> Config:
    return with_overrides(
        Config(),
        model=dict(backbone="disk", weights=str(WEIGHTS / "disk_depth.pth")),
        data=dict(image_height=96, image_width=128, synthetic_val_pairs=3),
        estimator=dict(name="ngransac"),
        train=dict(device="cpu", workers=0, seed=0),
    )


def test_ngransac_validation_uses_the_broadcast_network():
    """The learner's NG-RANSAC network, broadcast with the features, guides
    validation: errors equal an independent evaluation of the same matches with
    that network, and differ from uniform sampling (also reported, as the
    control); the summary names the version of both networks."""
    cfg = _config()
    worker = ValidationWorker(cfg)
    model, _ = build_backbone(cfg.model)
    ngransac = load_ngransac(PUBLIC_NET).eval()
    summary = worker.evaluate(broadcast_state(model, ngransac), 7)
    assert summary["version"] == 7 and summary["ngransac_version"] == 7

    method = NetworkMethod(model.eval(), "disk")
    est = eval_estimator_config(cfg.estimator)
    guided, uniform = [], []
    with torch.no_grad():
        for i, pair in enumerate(worker.pairs):
            m = method.match(pair)
            rng = pair_rng(cfg.train.seed, i)
            guided.append(evaluate_matches(pair, m, est, rng, ngransac)["error"])
            rng = pair_rng(cfg.train.seed, i)
            uniform.append(evaluate_matches(pair, m, est, rng, None)["error"])
    assert summary["errors"] == pytest.approx(guided, abs=1e-9)
    assert summary["uniform"]["errors"] == pytest.approx(uniform, abs=1e-9)
    assert not np.allclose(guided, uniform)  # the network changed the draws
    flat = flat_metrics(summary)
    assert flat["eval/ngransac_version"] == 7.0
    assert "eval/uniform/auc@10" in flat and "eval/auc@10" in flat


def test_an_older_broadcast_does_not_replace_newer_weights():
    cfg = _config()
    worker = ValidationWorker(cfg)
    model, _ = build_backbone(cfg.model)
    torch.manual_seed(0)
    net = NGRansacNet()
    assert worker.load(broadcast_state(model, net), 3)
    newer = {k: v.clone() for k, v in worker.ngransac.state_dict().items()}
    assert not worker.load(broadcast_state(model, NGRansacNet()), 2)
    for k, v in worker.ngransac.state_dict().items():
        assert torch.equal(v, newer[k]), k
