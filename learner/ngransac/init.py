"""``rfp ngransac-init``: NG-RANSAC's initialisation training for a feature backbone.

Before end-to-end training, NG-RANSAC's network learns to put its sampling weight on
correspondences that agree with the ground truth (DESIGN.md §2): the loss is
``KL(q || p)`` from the target ``q(c) ∝ exp(-sampson(c, E_gt) / (2 thr^2))`` to the
predicted weights ``p``, minimised with Adam (1e-3, the public code's setting).

Correspondences (``correspondences``):

- ``detect`` (default): the deterministic test procedure of ``rfp eval``
  (:func:`common.evaluation.build_method`): threshold, NMS, top-k, mutual nearest
  neighbours with the first-to-second nearest-neighbour ratio as side information;
  for ``rootsift`` OpenCV SIFT with Lowe's ratio 0.8 and its SIFT ratio (what the
  public ``rs_r0.80`` weights expect). They are computed once per pair and cached,
  like the public code's fixed correspondence files, so a step costs only the
  NG-RANSAC network's forward and backward passes.
- ``sample``: the training sampler of ``rfp train`` (key points drawn from the heat
  map, MNN, matches drawn from the softmax over descriptor distances), a fresh draw
  per pair per step: the distribution the network sees in joint training, at the cost
  of a backbone forward per pair per step.

Run directory::

    RUN_DIR/config.yaml          this stage's configuration
    RUN_DIR/metrics.jsonl        one JSON line per logged step (``val/*`` at the
                                 first and last line when validating)
    RUN_DIR/checkpoints/last.pt  network, optimiser, step, RNG states (atomic)
    RUN_DIR/weights/ngransac.net the trained network in the public .net format

Repeatable: the network's initial weights, the pair order and the sampler are
seeded from ``seed``. No ``--resume``: a run directory with a checkpoint is refused.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
import yaml
from tqdm import tqdm

from common import flags
from common.atomic import save_atomic
from common.config import DataConfig, to_dict
from common.data import build_dataset, detect_layout
from common.models.ngransac import NGRansacNet, load_ngransac, save_ngransac
from common.system import resolve_device
from learner.ngransac.config import (
    CORRESPONDENCES,
    FEATURES,
    NGRansacInitConfig,
    check_config,
)
from learner.ngransac.data import InitItem, Source, evaluate, item_metrics, pair_items

CHECKPOINT = "checkpoints/last.pt"
WEIGHTS_FILE = "weights/ngransac.net"


def data_config(cfg: NGRansacInitConfig) -> DataConfig:
    if cfg.data == "synthetic":
        source, path = "synthetic", None
    else:
        source, path = detect_layout(cfg.data), cfg.data
    val_path = cfg.val_data if cfg.val_data not in (None, "synthetic") else None
    return DataConfig(
        source=source,
        path=path,
        vis_threshold=cfg.vis_threshold,
        max_image_dim=cfg.max_image_dim,
        synthetic_pairs=cfg.synthetic_pairs,
        synthetic_val_pairs=cfg.val_pairs,
        image_height=cfg.image_height,
        image_width=cfg.image_width,
        val_path=val_path,
        seed=cfg.data_seed,
    )


def make_run_dir(cfg: NGRansacInitConfig) -> Path:
    if cfg.run_dir:
        return Path(cfg.run_dir)
    return Path("runs") / time.strftime("ngransac-init-%Y%m%d-%H%M%S")


def build_network(cfg: NGRansacInitConfig) -> tuple[NGRansacNet, str]:
    if cfg.init_weights:
        return load_ngransac(cfg.init_weights), f"from {cfg.init_weights}"
    torch.manual_seed(cfg.seed)  # the random initial weights are part of the run
    return NGRansacNet(), f"random initial weights (seed {cfg.seed})"


def main(cfg: NGRansacInitConfig) -> Path:
    """Train; returns the run directory (weights in ``weights/ngransac.net``)."""
    check_config(cfg)
    run_dir = make_run_dir(cfg)
    if (run_dir / CHECKPOINT).exists():
        raise FileExistsError(f"{run_dir} already holds a run; choose another run_dir")
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    device = resolve_device(cfg.device)
    net, how = build_network(cfg)
    net = net.to(device).train()
    print(f"NG-RANSAC network: {how}", file=sys.stderr)

    dcfg = data_config(cfg)
    train_set = build_dataset(dcfg, "train")
    n_train = (
        len(train_set) if cfg.max_pairs is None else min(cfg.max_pairs, len(train_set))
    )
    if n_train == 0:
        raise ValueError(f"data: no training pairs in {cfg.data}")
    source = Source(cfg, device)
    print(f"correspondences: {cfg.correspondences}, {source.message}", file=sys.stderr)
    val_items: list[InitItem] = []
    if cfg.val_pairs > 0 and (cfg.val_data is not None or cfg.data == "synthetic"):
        val_set = build_dataset(dcfg, "val")
        n_val = min(cfg.val_pairs, len(val_set))
        val_source = Source(cfg, device) if cfg.correspondences == "sample" else source
        val_items = pair_items(val_source, val_set, n_val, cfg.progress, "val")
    cached = None
    if cfg.correspondences == "detect":
        cached = pair_items(source, train_set, n_train, cfg.progress, "detect")
        if not cached:
            raise ValueError(
                f"data: no training pair has {cfg.min_correspondences} correspondences"
                f" ({source.skipped} skipped; first: {source.skip_reasons[:1]})"
            )
    n_items = len(cached) if cached is not None else n_train

    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    metrics_path = run_dir / "metrics.jsonl"
    val_before = evaluate(net, val_items) if val_items else {}
    order_rng = np.random.default_rng([cfg.seed, 1])
    order: list[int] = []
    bar = tqdm(
        total=cfg.iterations,
        desc="ngransac-init",
        unit="step",
        disable=not cfg.progress,
    )
    with metrics_path.open("w") as log:
        for step in range(1, cfg.iterations + 1):
            batch, misses = [], 0
            while len(batch) < cfg.batch_size:
                if not order:  # a fresh permutation per epoch
                    order = order_rng.permutation(n_items).tolist()
                i = order.pop()
                item = cached[i] if cached is not None else source.item(train_set, i)
                if item is not None:
                    batch.append(item)
                    misses = 0
                elif (misses := misses + 1) >= 2 * n_items:
                    raise ValueError(
                        f"data: no sampled pair reaches {cfg.min_correspondences} "
                        f"correspondences; last: {source.skip_reasons[-1]}"
                    )
            rows = [item_metrics(net, it) for it in batch]
            loss = torch.stack([r["kl"] for r in rows]).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            line = {
                "step": step,
                **{
                    k: float(torch.stack([r[k].detach() for r in rows]).mean())
                    for k in rows[0]
                },
                "correspondences": float(np.mean([len(it) for it in batch])),
                "skipped_pairs": float(source.skipped),
                "lr": cfg.lr,
            }
            last = step == cfg.iterations
            if step == 1 and val_before:
                line.update({f"val/{k}_before": v for k, v in val_before.items()})
            if last and val_items:
                line.update(
                    {f"val/{k}": v for k, v in evaluate(net, val_items).items()}
                )
            if step % cfg.log_every == 0 or step == 1 or last:
                log.write(json.dumps(line) + "\n")
                log.flush()
            if step % cfg.checkpoint_every == 0 or last:
                save_atomic(
                    {
                        "ngransac": net.state_dict(),
                        "optimizer": opt.state_dict(),
                        "step": step,
                        "config": to_dict(cfg),
                        "torch_rng": torch.get_rng_state(),
                        "generator": source.generator.get_state(),
                        "order_rng": order_rng.bit_generator.state,
                    },
                    run_dir / CHECKPOINT,
                )
            bar.update(1)
            bar.set_postfix(kl=f"{line['kl']:.3f}", gt_mass=f"{line['gt_mass']:.2f}")
    bar.close()
    weights = run_dir / WEIGHTS_FILE
    weights.parent.mkdir(parents=True, exist_ok=True)
    save_ngransac(net.eval(), weights)
    if source.skipped:
        print(f"skipped {source.skipped} pair(s), e.g. {source.skip_reasons[0]}")
    print(f"NG-RANSAC weights: {weights}")
    return run_dir


# ------------------------------------------------------------------------------ cli
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per :class:`NGRansacInitConfig` field (``--batch-size`` for
    ``batch_size``), defaults and help from the dataclass."""
    flags.add_arguments(
        parser,
        NGRansacInitConfig,
        custom={
            "features": {"choices": FEATURES},
            "correspondences": {"choices": CORRESPONDENCES},
        },
    )


def config_from_args(args: argparse.Namespace) -> NGRansacInitConfig:
    cfg = flags.from_namespace(NGRansacInitConfig, args)
    check_config(cfg)
    return cfg


__all__ = [
    "NGRansacInitConfig",
    "add_arguments",
    "check_config",
    "config_from_args",
    "main",
]
