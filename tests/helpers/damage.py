"""A damaged DISK that the learner can repair in a minute, and how to measure it.

:class:`TiltedDISK` is the real DISK (shared checkpoint, kornia module), frozen,
with one learnable parameter ``beta``: its key-point distribution is DISK's own
tilted towards the repetitive texture of the synthetic scenes,
``log p(x) = log p_DISK(x) + beta * M(x) + const``, where ``M`` is the texture's
mask (from the renderer's labels, registered per image). The damage is the
initial ``beta``: with ``BETA_DAMAGED`` most key points sit on the tiles, whose
matches are ambiguous (a tile looks like its neighbours), so fewer matches are
right and the pose gets worse. Undoing it means lowering ``beta``; the score of a
key-point set along ``beta`` is its count on the texture minus the expected count,
so the REINFORCE signal reaches every sample.

Why one parameter, and why this damage (measured while designing the test):

- DISK's logits span hundreds of units; its per-cell distribution is saturated, so
  a bias written into the weights of its last convolution reaches only cells near
  a decision boundary (a texture direction added there raised the loss, but 50
  steps did not beat a shuffled-loss control reliably).
- With DISK's detection logits divided by 33 (key points spread over their cells)
  and the whole detection channel trainable (2001 numbers), the loss fell, but
  unreliably: one pair's REINFORCE estimate has a signal-to-noise ratio of about
  0.1 along the repair, Adam normalises every coordinate by its own noise, and
  with seeds 0, 1, 2 the held-out loss fell by 27 %, 14 % and 6 % in 60 steps. A
  single gain on the logits has the same ratio (0.11 per pair and step) and did
  not move reliably either.
- The tilt's ratio is about 0.2 per pair and step: 60 steps of 4 pairs repair it.

DISK's maps do not depend on ``beta``, so they are computed once per image and
cached: a training step costs milliseconds of network.
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import torch
from torch import nn

from common import sampling
from common.config import Config, with_overrides
from common.data.synthetic import render_pair
from common.detection import image_to_tensor
from common.models.base import FeatureNet
from common.models.dense import crop_map
from common.models.disk import DISK
from common.types import Pair, RolloutResult
from learner.learner import Learner
from learner.step import PairStream
from rollout.pool import make_pool


def _key(image: torch.Tensor) -> tuple:
    data = image.detach().cpu().numpy()
    return data.shape, hashlib.sha1(data.tobytes()).hexdigest()


class TiltedDISK(DISK):
    """``disk`` (shared, frozen, not a submodule) with its key-point log-density
    tilted by ``beta`` times the registered texture mask; ``beta`` is the only
    parameter.

    ``forward`` returns the score ``(1, 2, H, W)``: DISK's logits and the mask
    (zeros for an image without one), so that :meth:`keypoint_logits` sees both.
    """

    def __init__(self, disk: DISK, beta: float = 0.0) -> None:
        FeatureNet.__init__(self)  # not DISK.__init__: no second kornia network
        # A tuple keeps DISK out of parameters() and state_dict(): the learner's
        # optimiser sees beta only.
        self._frozen = (disk,)
        self.beta = nn.Parameter(torch.tensor(float(beta)))
        self._masks: dict[tuple, torch.Tensor] = {}
        self._cache: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def add_mask(self, image: np.ndarray, mask: np.ndarray) -> None:
        """Register the texture mask ``(H, W)`` of ``image`` ``(H, W, 3)``."""
        key = _key(image_to_tensor(image, "cpu"))
        self._masks[key] = torch.from_numpy(mask.astype(np.float32))[None, None]

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        key = _key(image)
        if key not in self._cache:
            with torch.no_grad():
                self._cache[key] = self._frozen[0](image)
        heat, desc = self._cache[key]
        mask = self._masks.get(key, torch.zeros_like(heat))
        return torch.cat([heat, mask], dim=1), desc

    def keypoint_logits(
        self, score: torch.Tensor, size: tuple[int, int] | None = None
    ) -> torch.Tensor:
        base = DISK.keypoint_logits(self, score[:, :1], size)  # (B, H, W)
        return base + self.beta * crop_map(score[:, 1], size)

    def detection_scores(
        self, score: torch.Tensor, size: tuple[int, int] | None = None
    ) -> torch.Tensor:
        return DISK.detection_scores(self, score[:, :1], size)


def add_texture_masks(model: TiltedDISK, dataset) -> None:
    """Register the repetitive texture of every pair of a synthetic ``dataset``."""
    for index in range(len(dataset)):
        pair, extras = render_pair(
            dataset.seed(index), dataset.height, dataset.width, return_extras=True
        )
        label = extras["repetitive_label"]
        model.add_mask(pair.image0, extras["labels0"] == label)
        model.add_mask(pair.image1, extras["labels1"] == label)


@dataclasses.dataclass
class Evaluation:
    """Mean task loss over fixed samples, failure rate, and the key-point
    distribution's mean entropy (nats) and mass on the texture, per image."""

    loss: float
    failure_rate: float
    entropy: float
    texture_mass: float
    runs: int


def _distribution(model: TiltedDISK, image: np.ndarray) -> tuple[float, float]:
    """Entropy (nats) and texture mass of the key-point distribution of ``image``."""
    with torch.no_grad():
        score, _ = model(image_to_tensor(image, "cpu"))
        log_p = sampling.keypoint_log_density(
            model.keypoint_logits(score, image.shape[:2])
        )
    p = log_p.exp()
    return float(-(p * log_p).sum()), float((p * score[:, 1].flatten(1)).sum())


def fixed_runs(
    model: FeatureNet, config: Config, pairs: list[Pair], seed: int
) -> list[RolloutResult]:
    """Sample every pair with a fresh generator seeded with ``seed`` (the learner's
    own sampler and task seeds, no gradient) and run the black box: the same random
    numbers for every model evaluated."""
    cfg = with_overrides(config, train=dict(seed=seed, train_features=False))
    blackbox = make_pool(cfg)
    results: list[RolloutResult] = []
    try:
        sampler = Learner(cfg, model, "cpu")
        for index, pair in enumerate(pairs):
            with torch.no_grad():
                _, tasks = sampler.sample([pair], [index])
            results.extend(blackbox.run(tasks))
    finally:
        blackbox.close()
    return results


def evaluate(
    model: TiltedDISK, config: Config, pairs: list[Pair], seed: int
) -> Evaluation:
    """:func:`fixed_runs` of every pair, and the key-point distribution of every
    image."""
    results = fixed_runs(model, config, pairs, seed)
    stats = [_distribution(model, im) for p in pairs for im in (p.image0, p.image1)]
    entropy, mass = np.mean(stats, axis=0)
    return Evaluation(
        loss=float(np.mean([r.loss for r in results])),
        failure_rate=float(np.mean([r.failed for r in results])),
        entropy=float(entropy),
        texture_mass=float(mass),
        runs=len(results),
    )


def train(
    model: TiltedDISK,
    config: Config,
    dataset,
    steps: int,
    permute_losses: bool = False,
    learning_rates: dict[str, float] | None = None,
) -> list[float]:
    """``steps`` REINFORCE steps in-process, as ``learner/train.py`` makes them
    (its pair stream, the learner, the configured black box). Returns the mean
    loss of each step's runs.

    ``permute_losses`` is the control: each step's losses are shuffled among its
    runs before the update, so the step has the same kind of draws, the same
    optimiser and the same loss values, but no information about which sample
    earned which.

    ``learning_rates`` gives parameters (by name) their own Adam learning rate;
    the others keep ``train.lr_features``.
    """
    learner = Learner(config, model, "cpu")
    if learning_rates:
        groups: dict[float, list[nn.Parameter]] = {}
        for name, p in model.named_parameters():
            rate = learning_rates.get(name, config.train.lr_features)
            groups.setdefault(rate, []).append(p)
        learner.opt_features = torch.optim.Adam(
            [{"params": ps, "lr": rate} for rate, ps in groups.items()]
        )
    stream = PairStream(dataset, config.train.seed)
    blackbox = make_pool(config)
    rng = np.random.default_rng(config.train.seed)
    history = []
    try:
        for _ in range(steps):
            pairs, ids = stream.next_batch(config.train.batch_size)
            samples, tasks = learner.sample(pairs, ids)
            results = blackbox.run(tasks)
            history.append(float(np.mean([r.loss for r in results])))
            if permute_losses:
                order = rng.permutation(len(results))
                results = [
                    dataclasses.replace(r, loss=results[j].loss)
                    for r, j in zip(results, order, strict=True)
                ]
            learner.update(samples, results)
    finally:
        blackbox.close()
    return history


def run_arm(
    overrides: list[str],
    eval_sampling: dict,
    beta_damaged: float,
    steps: int,
    eval_seed: int,
    control: bool,
) -> dict:
    """One arm of the learning experiment, self-contained so that the two arms can
    run in two processes: build the data and the model, measure the undamaged
    (control arm) or the damaged model (training arm: each process measures one
    of them, the same fixed samples either way), train ``steps`` steps
    (``control``: with shuffled losses), measure again. Plain values only."""
    from common.config import load_config
    from common.data import build_dataset
    from common.models.disk import load_disk

    torch.set_num_threads(1)
    config = load_config(None, overrides)
    if control and config.sampling.reward == "matches":
        # The ground-truth reward is the learner's own; its control permutes
        # that reward's advantages (train.shuffle_losses), not the pose losses.
        config = with_overrides(config, train=dict(shuffle_losses=True))
    eval_config = with_overrides(config, sampling=eval_sampling)
    datasets = {s: build_dataset(config.data, s) for s in ("train", "val")}
    splits = {s: [d[i] for i in range(len(d))] for s, d in datasets.items()}
    disk = load_disk(config.model.weights)
    disk_state = {k: v.clone() for k, v in disk.state_dict().items()}
    model = TiltedDISK(disk)
    for dataset in datasets.values():
        add_texture_masks(model, dataset)
    out: dict = {"eval": {}, "beta": {}}

    def measure(name: str) -> None:
        out["beta"][name] = float(model.beta.detach())
        for split, pairs in splits.items():
            ev = evaluate(model, eval_config, pairs, eval_seed)
            out["eval"][name, split] = dataclasses.asdict(ev)

    if not control:
        image = image_to_tensor(splits["val"][0].image0, "cpu")
        with torch.no_grad():
            (score, desc), (heat, desc_ref) = model(image), disk(image)
        out["is_disk"] = torch.equal(score[:, :1], heat) and torch.equal(desc, desc_ref)
        out["mask_pixels"] = int(score[:, 1].sum())
    else:
        measure("undamaged")
    with torch.no_grad():
        model.beta.fill_(beta_damaged)
    if not control:
        measure("damaged")
    name = "control" if control else "trained"
    out["history"] = train(model, config, datasets["train"], steps, control)
    measure(name)
    out["parameters"] = [n for n, _ in model.named_parameters()]
    out["disk_unchanged"] = all(
        torch.equal(v, disk_state[k]) for k, v in disk.state_dict().items()
    )
    return out


def run_both_arms(run_arm, *args, parameter: str) -> dict:
    """``run_arm(*args, control=...)`` for the trained arm and the shuffled-loss
    control in two processes; the trained arm's results with the control's
    measurements and ``parameter`` values merged in, and the control's own under
    ``"control"``."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    # spawn: a fresh interpreter, not a fork of a process that holds Ray's threads.
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(2, mp_context=context) as pool:
        trained = pool.submit(run_arm, *args, control=False)
        control = pool.submit(run_arm, *args, control=True)
        out, ctrl = trained.result(), control.result()
    out["eval"].update(ctrl["eval"])
    out[parameter].update(ctrl[parameter])
    out["control"] = ctrl
    return out
