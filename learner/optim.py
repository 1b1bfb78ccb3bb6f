"""The optimisers and the trainable part of the feature network (``train.optimizer``,
``train.momentum``, ``train.train_groups``) and the gradient norm the step logs."""

from __future__ import annotations

from collections.abc import Iterable

import torch

from common.config import TrainConfig
from learner.snr import group_name, unwrapped_name, within_group

OPTIMIZERS = ("adam", "sgd")


def make_optimizer(
    params: Iterable[torch.nn.Parameter], tc: TrainConfig, lr: float
) -> torch.optim.Optimizer:
    """Adam (the paper's) or SGD with ``tc.momentum``; unknown names fail."""
    params = list(params)
    if tc.optimizer == "adam":
        return torch.optim.Adam(params, lr=lr)
    if tc.optimizer == "sgd":
        return torch.optim.SGD(params, lr=lr, momentum=tc.momentum)
    raise ValueError(
        f"train.optimizer: unknown optimizer {tc.optimizer!r}; "
        f"choices: {', '.join(OPTIMIZERS)}"
    )


def trainable_parameters(
    model: torch.nn.Module, groups: tuple[str, ...]
) -> list[torch.nn.Parameter]:
    """The parameters of ``groups`` (all for an empty tuple); the others get
    ``requires_grad = False``. A group is a top-level module (``heatmap_head``) or
    a module or parameter below one, named by its dotted path without the wrapper
    (``heatmap_head.2``: the reliability head's last convolution;
    ``heatmap_head.2.weight``: its weights). A group the model does not have is an
    error that lists the top-level ones."""
    named = [(unwrapped_name(n), p) for n, p in model.named_parameters()]
    unknown = [g for g in groups if not any(within_group(n, g) for n, _ in named)]
    if unknown:
        tops = sorted({group_name(n) for n, _ in named})
        raise ValueError(
            f"train.train_groups: the model has no group {unknown[0]!r}; "
            f"groups: {', '.join(tops)} (or a module below one by its dotted "
            f"path, e.g. {named[-1][0].rsplit('.', 1)[0]})"
        )
    out = []
    for short, p in named:
        train = not groups or any(within_group(short, g) for g in groups)
        p.requires_grad_(train)
        if train:
            out.append(p)
    return out


def grad_norm(module: torch.nn.Module) -> float:
    """The L2 norm of ``module``'s accumulated gradient, all parameters together."""
    norms = [p.grad.detach().norm() for p in module.parameters() if p.grad is not None]
    return float(torch.linalg.vector_norm(torch.stack(norms))) if norms else 0.0
