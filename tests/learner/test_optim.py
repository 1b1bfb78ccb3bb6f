"""``train.optimizer``, ``train.momentum`` and ``train.train_groups`` reach the
learner's optimiser."""

from __future__ import annotations

import pytest
import torch

from common.config import load_config
from common.models.xfeat import XFeat
from learner.learner import Learner
from learner.optim import make_optimizer, trainable_parameters


def test_sgd_step_is_minus_lr_times_the_gradient():
    config = load_config(None, ["train.optimizer=sgd", "train.lr_features=0.5"])
    p = torch.nn.Parameter(torch.tensor([1.0, -2.0]))
    opt = make_optimizer([p], config.train, config.train.lr_features)
    p.grad = torch.tensor([0.2, 4.0])
    opt.step()
    assert torch.allclose(p.detach(), torch.tensor([0.9, -4.0]))


def test_unknown_optimizer_lists_the_choices():
    config = load_config(None, ["train.optimizer=rmsprop"])
    with pytest.raises(ValueError, match="adam, sgd"):
        make_optimizer([torch.nn.Parameter(torch.zeros(1))], config.train, 0.1)


def test_train_groups_freeze_the_rest():
    config = load_config(
        None,
        [
            "train.train_groups=heatmap_head,keypoint_head",
            "train.optimizer=sgd",
            "train.momentum=0.9",
        ],
    )
    model = XFeat()
    learner = Learner(config, model, "cpu")
    trained = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trained and all(
        n.startswith(("net.heatmap_head.", "net.keypoint_head.")) for n in trained
    )
    opt = learner.opt_features
    assert isinstance(opt, torch.optim.SGD)
    assert opt.param_groups[0]["momentum"] == 0.9
    in_opt = {id(p) for g in opt.param_groups for p in g["params"]}
    assert in_opt == {id(p) for n, p in model.named_parameters() if n in trained}


def test_a_dotted_group_trains_that_module_or_parameter_only():
    model = XFeat()
    head = model.net.heatmap_head
    params = trainable_parameters(model, ("heatmap_head.2",))
    assert [id(p) for p in params] == [id(head[2].weight), id(head[2].bias)]
    params = trainable_parameters(model, ("heatmap_head.2.weight",))
    assert [id(p) for p in params] == [id(head[2].weight)]
    assert sum(p.requires_grad for p in model.parameters()) == 1


def test_a_dotted_group_is_a_module_not_a_prefix_of_a_name():
    class Net(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.head = torch.nn.Sequential(*[torch.nn.Linear(1, 1) for _ in range(21)])

    model = Net()
    trainable_parameters(model, ("head.2",))
    trained = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trained == {"head.2.weight", "head.2.bias"}  # not head.20.*


def test_unknown_group_lists_the_groups():
    with pytest.raises(ValueError, match="block_fusion"):
        trainable_parameters(XFeat(), ("head",))
    with pytest.raises(ValueError, match="'heatmap_head.9'"):
        trainable_parameters(XFeat(), ("heatmap_head.9",))


def test_snr_is_logged_per_trained_group():
    config = load_config(None, ["train.train_groups=heatmap_head,keypoint_head"])
    model = XFeat()
    learner = Learner(config, model, "cpu")
    metrics = {}
    for _ in range(3):
        for p in model.parameters():
            if p.requires_grad:
                p.grad = torch.randn_like(p)
        metrics = learner.optimizer_step()
    snr = {k for k in metrics if k.startswith("learner/snr/")}
    assert snr == {"learner/snr/heatmap_head", "learner/snr/keypoint_head"}
