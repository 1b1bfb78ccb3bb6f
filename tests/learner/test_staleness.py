"""``train.max_staleness = 1``: samples drawn without a graph one update early, their
log-probabilities rebuilt at backward time (``Learner.rebuild``), the pipelined
loop in ``train_step`` and its exact resume."""

from __future__ import annotations

import dataclasses as dc
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from common.config import Config, load_config, with_overrides
from common.data import build_dataset
from common.detection import detect, image_to_tensor
from common.models.ngransac import load_ngransac
from common.models.registry import build_backbone
from learner import train
from learner.learner import Learner
from rollout.pool import InProcessPool
from tests.conftest import SHARED
from tests.helpers.configs import FAST

PUBLIC_NET = SHARED / "weights" / "ngransac_weights_e2e_E_rs_r0.80_.net"


# Two shared cores: torch's thread pool fighting other processes is 10x slower.
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _config(*extra: str) -> Config:
    return load_config(None, [*FAST, "sampling.keypoint_samples=2", *extra])


def _learner(cfg: Config, ngransac: bool) -> Learner:
    torch.manual_seed(0)  # the same random SuperPoint for every learner
    model, _ = build_backbone(cfg.model)
    net = load_ngransac(PUBLIC_NET) if ngransac else None
    return Learner(cfg, model, "cpu", ngransac=net)


def _grads(learner: Learner) -> dict[str, torch.Tensor]:
    modules = {"model": learner.model, "ngransac": learner.ngransac}
    return {
        f"{m}.{k}": p.grad.clone()
        for m, module in modules.items()
        if module is not None
        for k, p in module.named_parameters()
        if p.grad is not None
    }


@pytest.mark.parametrize("estimator", ["poselib", "ngransac"])
def test_rebuilt_sample_gives_the_graph_gradient_when_weights_are_unchanged(
    estimator,
):
    extra = [f"estimator.name={estimator}", "estimator.hypotheses=8"]
    cfg = _config(*extra)
    pair = build_dataset(cfg.data, "train")[0]
    grads, tasks_by_mode = {}, {}
    for graph in (True, False):
        learner = _learner(cfg, ngransac=estimator == "ngransac")
        samples, tasks = learner.sample([pair], [0], graph=graph)
        assert (samples[0].replay is None) == graph
        results = InProcessPool(cfg.estimator).run(tasks)
        # Distinct losses: random weights fail every run at the same maximal loss,
        # which would leave every advantage (and gradient) zero.
        results = [dc.replace(r, loss=float(i)) for i, r in enumerate(results)]
        learner.zero_grad()
        learner.backward(samples, results)
        grads[graph], tasks_by_mode[graph] = _grads(learner), tasks
    # The same draws: the learners' generators share the seed.
    for a, b in zip(tasks_by_mode[True], tasks_by_mode[False], strict=True):
        assert (a.kpts0 == b.kpts0).all() and (a.kpts1 == b.kpts1).all()
    assert grads[True].keys() == grads[False].keys()
    assert any(k.startswith("ngransac") for k in grads[True]) == (
        estimator == "ngransac"
    )
    for k in grads[True]:
        torch.testing.assert_close(grads[False][k], grads[True][k], msg=k)
        assert grads[True][k].abs().sum() > 0, k


def _test_candidates(model, image: np.ndarray) -> torch.Tensor:
    """Flat indices of the pixels the test procedure can keep (no top-k)."""
    kpts = detect(model, image, max_keypoints=None).kpts.long()  # (K, 2)
    return kpts[:, 1] * image.shape[1] + kpts[:, 0]


def _keypoint_logits(model, image: np.ndarray) -> torch.Tensor:
    """The training distribution's per-pixel log-scores ``(1, H, W)``, computed
    here from the image rather than by the learner."""
    with torch.no_grad():
        score, _ = model(image_to_tensor(image))
        return model.keypoint_logits(score, image.shape[:2])


@pytest.mark.parametrize("candidates", ["image", "test"])
def test_rebuild_uses_the_weights_of_the_update_step(candidates):
    """Rebuilt log-probabilities are the draws' under the new weights; with
    ``sampling.candidates=test`` normalised over the candidates of the weights
    that drew them (the draws' condition), not over today's."""
    cfg = _config(f"sampling.candidates={candidates}")
    pair = build_dataset(cfg.data, "train")[0]
    learner = _learner(cfg, ngransac=False)
    images = (pair.image0, pair.image1)
    drawn_from = [_test_candidates(learner.model, im) for im in images]
    samples, _ = learner.sample([pair], [0], graph=False)
    stale = samples[0].logp_kpts.clone()
    for idx, cands in zip(samples[0].replay.kpt_idx, drawn_from, strict=True):
        assert len(cands) > 20
        inside = torch.isin(idx, cands).all().item()
        assert inside == (candidates == "test")
    with torch.no_grad():
        for p in learner.model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    rebuilt = learner.rebuild(samples[0])
    assert rebuilt.replay is None and rebuilt.logp_kpts.requires_grad
    # By hand under the new weights: the sum of the drawn pixels' log-densities.
    expected = torch.zeros(len(stale))
    for image, idx, cands in zip(
        images, samples[0].replay.kpt_idx, drawn_from, strict=True
    ):
        logits = _keypoint_logits(learner.model, image)
        flat = logits.flatten()
        if candidates == "test":
            # The support of the draws (``cands``), which the new weights moved.
            assert not torch.equal(cands, _test_candidates(learner.model, image))
            flat = torch.full_like(flat, float("-inf")).index_put((cands,), flat[cands])
        log_density = torch.log_softmax(flat, dim=0)
        expected += log_density[idx].sum(dim=1)
    torch.testing.assert_close(rebuilt.logp_kpts.detach(), expected)
    assert not torch.allclose(expected, stale)


def test_draws_without_replacement_are_distinct_and_rebuilt_as_plackett_luce():
    """``sampling.replacement=false``: every sample holds N distinct test
    candidates, and its rebuilt log-probability is the ordered draw's
    ``sum_j log p_j - log(1 - sum_{k<j} p_k)``, summed here in float64 by a loop."""
    cfg = _config(
        "sampling.candidates=test",
        "sampling.replacement=false",
        "sampling.num_keypoints=40",
    )
    N = cfg.sampling.num_keypoints
    pair = build_dataset(cfg.data, "train")[0]
    learner = _learner(cfg, ngransac=False)
    images = (pair.image0, pair.image1)
    drawn_from = [_test_candidates(learner.model, im) for im in images]
    samples, _ = learner.sample([pair], [0], graph=False)
    assert samples[0].num_distinct == [float(N)] * cfg.sampling.keypoint_samples
    expected = torch.zeros(cfg.sampling.keypoint_samples, dtype=torch.float64)
    for image, idx, cands in zip(
        images, samples[0].replay.kpt_idx, drawn_from, strict=True
    ):
        assert len(cands) > N and torch.isin(idx, cands).all()
        logits = _keypoint_logits(learner.model, image)
        p = torch.softmax(logits.flatten()[cands].double(), 0)
        p = torch.zeros(logits.numel(), dtype=torch.float64).index_put((cands,), p)
        for s, row in enumerate(idx.tolist()):
            assert len(set(row)) == N
            taken = 0.0
            for i in row:
                expected[s] += math.log(p[i]) - math.log(1.0 - taken)
                taken += float(p[i])
    rebuilt = learner.rebuild(samples[0])
    torch.testing.assert_close(
        rebuilt.logp_kpts.detach().double(), expected, rtol=1e-4, atol=1e-2
    )
    torch.testing.assert_close(rebuilt.logp_kpts.detach(), samples[0].logp_kpts)


def _lines(run_dir: Path) -> list[dict]:
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [x for x in map(json.loads, lines) if "train/loss_mean" in x]


def _run(tmp_path: Path, name: str, *extra: str) -> Path:
    return train.main(
        _config("train.max_staleness=1", f"run_dir={tmp_path / name}", *extra)
    )


def test_pipelined_steps_use_samples_one_update_old(tmp_path):
    run = _run(tmp_path, "run", "train.iterations=4", "train.checkpoint_every=4")
    lines = _lines(run)
    # Step 1 samples synchronously and prefetches step 2, ... ; step 4 ends the run.
    assert [x["rollout/staleness_max"] for x in lines] == [0, 1, 1, 1]
    # 2 key-point samples x 3 match samples, B = 1: no run lost in the pipeline.
    assert all(x["rollout/runs"] == 6 for x in lines)


def test_pipelined_run_resumes_exactly(tmp_path):
    straight = _run(tmp_path, "straight", "train.iterations=4")
    split = _run(tmp_path, "split", "train.iterations=2")
    cfg = load_config(split / "config.yaml", ["train.iterations=4"])
    train.main(cfg, resume=True)
    weights = [
        torch.load(r / "weights" / "superpoint.pth", weights_only=True)
        for r in (straight, split)
    ]
    for k in weights[0]:
        assert torch.equal(weights[0][k], weights[1][k]), k
    a, b = _lines(straight), _lines(split)
    assert [x["train/loss_mean"] for x in a] == [x["train/loss_mean"] for x in b]
    # checkpoint_every=2: steps 1 and 3 prefetch, 2 and 4 (checkpoints) do not.
    assert [x["rollout/staleness_max"] for x in a] == [0, 1, 0, 1]


def test_staleness_above_one_is_refused(tmp_path):
    cfg = with_overrides(
        _config(f"run_dir={tmp_path / 'x'}"), train=dict(max_staleness=2)
    )
    with pytest.raises(ValueError, match="train.max_staleness"):
        train.main(cfg)
