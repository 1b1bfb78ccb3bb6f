"""``rfp ngransac-init``: a short run lowers the KL divergence to the ground-truth
target on held-out pairs, and the weights it writes load with ``load_ngransac`` and
put more sampling weight on ground-truth inliers than the fresh network did.

The checks do not read the stage's printed loss: held-out pairs are rendered here,
matched with RootSIFT directly (``common.rootsift``), and the target, the inliers and
the KL are computed in numpy from ``common.geometry.sampson_error_sq``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from common.data import SyntheticDataset
from common.geometry import essential_from_pose, normalize_points, sampson_error_sq
from common.models.ngransac import NGRansacNet, load_ngransac, ngransac_inputs
from common.rootsift import ratio_match, sift_features
from learner.cli import main as cli_main
from learner.ngransac import init as ngransac_init
from learner.ngransac.config import NGRansacInitConfig
from tests.conftest import DISK_WEIGHTS

THR = 1e-3
H, W = 120, 160


# Two shared cores: torch's thread pool fighting other processes is 10x slower.
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def small(run_dir: Path, **kw) -> NGRansacInitConfig:
    base = dict(
        features="rootsift",
        synthetic_pairs=12,
        val_pairs=4,
        image_height=H,
        image_width=W,
        iterations=40,
        batch_size=2,
        run_dir=str(run_dir),
        progress=False,
        checkpoint_every=1000,
    )
    base.update(kw)
    return NGRansacInitConfig(**base)


def held_out_matches(n: int = 6):
    """RootSIFT matches of synthetic pairs whose seeds no training split uses."""
    out = []
    for pair in SyntheticDataset(n, first_seed=987_000, height=H, width=W):
        f0, f1 = sift_features(pair.image0), sift_features(pair.image1)
        m = ratio_match(f0.desc, f1.desc)
        p0 = normalize_points(f0.kpts[m.idx0], pair.K0)
        p1 = normalize_points(f1.kpts[m.idx1], pair.K1)
        T = pair.T_0to1
        err = sampson_error_sq(p0, p1, essential_from_pose(T[:3, :3], T[:3, 3]))
        out.append((p0, p1, m.ratio, err))
    return out


def weights_of(net: NGRansacNet, p0, p1, ratio) -> np.ndarray:
    with torch.no_grad():
        return net.eval()(ngransac_inputs(p0, p1, ratio))[0].double().exp().numpy()


def kl_to_target(w: np.ndarray, err: np.ndarray) -> float:
    logits = -err / (2 * THR * THR)
    q = np.exp(logits - logits.max())
    q /= q.sum()
    keep = q > 0
    return float((q[keep] * (np.log(q[keep]) - np.log(w[keep]))).sum())


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("init") / "run"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.random.fork_rng():
            return ngransac_init.main(small(run_dir))
    finally:
        torch.set_num_threads(threads)


@pytest.mark.slow
def test_short_run_lowers_kl_and_guides_towards_inliers(trained):
    net = load_ngransac(trained / "weights" / "ngransac.net")  # strict load
    torch.manual_seed(0)  # the stage's initial weights for seed 0
    fresh = NGRansacNet()
    kl_before, kl_after, mass_before, mass_after, uniform = [], [], [], [], []
    for p0, p1, ratio, err in held_out_matches():
        gt = err < THR * THR
        w0, w1 = weights_of(fresh, p0, p1, ratio), weights_of(net, p0, p1, ratio)
        assert w1.sum() == pytest.approx(1.0, abs=1e-5)
        kl_before.append(kl_to_target(w0, err))
        kl_after.append(kl_to_target(w1, err))
        mass_before.append(w0[gt].sum())
        mass_after.append(w1[gt].sum())
        uniform.append(gt.mean())
    # Measurably lower: by a quarter at least (0.90 -> 0.56 when written).
    assert np.mean(kl_after) < 0.75 * np.mean(kl_before)
    # More weight on GT inliers than the fresh net and than uniform sampling,
    # on average and on most pairs.
    assert np.mean(mass_after) > np.mean(mass_before) + 0.03
    assert np.mean(mass_after) > np.mean(uniform) + 0.03
    assert np.mean(np.array(mass_after) > np.array(mass_before)) >= 0.5


def test_run_directory_and_metrics(trained):
    lines = [
        json.loads(s) for s in (trained / "metrics.jsonl").read_text().splitlines()
    ]
    assert [ln["step"] for ln in lines] == list(range(1, 41))
    first, last = lines[0], lines[-1]
    # The stage's own held-out numbers agree in direction with the test's.
    assert last["val/kl"] < first["val/kl_before"]
    assert last["val/gt_mass"] > first["val/gt_mass_before"]
    # Training KL of the last steps below that of the first ones.
    kl = np.array([ln["kl"] for ln in lines])
    assert kl[-10:].mean() < 0.75 * kl[:10].mean()
    state = torch.load(trained / "checkpoints" / "last.pt", weights_only=False)
    assert state["step"] == 40
    assert state["config"]["features"] == "rootsift"
    saved = load_ngransac(trained / "weights" / "ngransac.net").state_dict()
    assert all(torch.equal(saved[k], v) for k, v in state["ngransac"].items())
    assert (trained / "config.yaml").read_text().count("rootsift") == 1


def test_seeded_runs_repeat_and_refuse_overwrite(tmp_path):
    a = ngransac_init.main(
        small(tmp_path / "a", iterations=3, val_pairs=0, synthetic_pairs=3)
    )
    b = ngransac_init.main(
        small(tmp_path / "b", iterations=3, val_pairs=0, synthetic_pairs=3)
    )
    wa = load_ngransac(a / "weights" / "ngransac.net").state_dict()
    wb = load_ngransac(b / "weights" / "ngransac.net").state_dict()
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    with pytest.raises(FileExistsError, match="already holds a run"):
        ngransac_init.main(
            small(tmp_path / "a", iterations=3, val_pairs=0, synthetic_pairs=3)
        )


def test_cli_runs_disk_with_the_training_sampler(tmp_path):
    """Learned features through ``rfp ngransac-init``: the sampler mode, starting
    from the public weights (one tiny pair, two steps)."""
    public = DISK_WEIGHTS.parent / "ngransac_weights_e2e_E_rs_r0.80_.net"
    out = cli_main(
        [
            "ngransac-init",
            "--features=disk",
            f"--weights={DISK_WEIGHTS}",
            "--correspondences=sample",
            "--num-keypoints=200",
            "--synthetic-pairs=1",
            "--image-height=96",
            "--image-width=128",
            "--val-pairs=0",
            "--iterations=2",
            "--batch-size=1",
            f"--init-weights={public}",
            f"--run-dir={tmp_path / 'disk'}",
            "--no-progress",
        ]
    )
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 2
    # Drawn matches: half of the MNN list of 200 sampled key points, at most 100.
    assert 8 <= json.loads(lines[0])["correspondences"] <= 100
    trained = load_ngransac(out / "weights" / "ngransac.net").state_dict()
    start = load_ngransac(public).state_dict()
    assert any(not torch.equal(trained[k], start[k]) for k in start)


@pytest.mark.parametrize(
    "args, match",
    [
        (["--features=sift"], "invalid choice"),
        (["--features=rootsift", "--correspondences=sample"], "learned backbone"),
        (["--features=rootsift", "--iterations=0"], "iterations"),
    ],
)
def test_bad_arguments_are_named(tmp_path, capsys, args, match):
    with pytest.raises(SystemExit):
        cli_main(["ngransac-init", *args, f"--run-dir={tmp_path}"])
    assert match in capsys.readouterr().err
