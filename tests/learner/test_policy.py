"""The per-image policy: what it draws from, and that a replayed draw is the draw."""

from __future__ import annotations

import pytest
import torch

from common.config import Config, with_overrides
from common.data import build_dataset
from common.detection import image_to_tensor
from common.models.registry import build_backbone
from learner.policy import KeypointPolicy

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _policy(**sampling) -> tuple[KeypointPolicy, Config]:
    cfg = with_overrides(
        Config(),
        model=dict(backbone="superpoint"),
        data=dict(image_height=64, image_width=96, synthetic_pairs=1),
        sampling=dict(num_keypoints=40, **sampling),
    )
    model, _ = build_backbone(cfg.model)
    generator = torch.Generator().manual_seed(0)
    return KeypointPolicy(model.eval(), cfg.sampling, generator), cfg


def test_draws_with_replacement_carry_the_density_at_their_pixel_and_its_descriptor():
    """With replacement each draw's term is log p(x) itself, and the descriptor is
    the network's at the drawn pixel (row-major index to (x, y))."""
    policy, cfg = _policy(replacement=True, candidates="image")
    image = build_dataset(cfg.data, "train")[0].image0
    H, W = image.shape[:2]
    with torch.no_grad():
        idx, kpts, desc, terms, support = policy.draw(image, 3)
        log_density, desc_map, _ = policy.forward(image)
    assert support is None
    assert idx.shape == (3, 40) and desc.shape[:2] == (3, 40)
    torch.testing.assert_close(terms, log_density[0][idx])
    torch.testing.assert_close(kpts[..., 0], (idx % W).float())
    torch.testing.assert_close(kpts[..., 1], (idx // W).float())
    with torch.no_grad():
        _, dmap = policy.model(image_to_tensor(image, "cpu"))
        expected = policy.model.describe(dmap, kpts[1][None])[0]
    torch.testing.assert_close(desc[1], expected)
    assert torch.isclose(log_density.exp().sum(), torch.tensor(1.0), atol=1e-4)
    assert policy.forward_seconds > 0


def test_rank_support_holds_the_draws_and_a_redraw_keeps_it_when_weights_move():
    """``candidates=rank``: draws lie in the strongest ``num_candidates`` maxima.
    A redraw under the same weights gives the same terms; under moved weights it
    is normalised over the draw's support, not today's."""
    policy, cfg = _policy(candidates="rank", num_candidates=60, replacement=False)
    image = build_dataset(cfg.data, "train")[0].image1
    with torch.no_grad():
        idx, _, desc, terms, support = policy.draw(image, 2)
        assert int(support.sum()) == 60
        assert bool(support.reshape(-1)[idx].all())
        again, desc_again = policy.redraw(image, idx, support)
        torch.testing.assert_close(again, terms)
        torch.testing.assert_close(desc_again, desc)
        for p in policy.model.parameters():
            p.add_(0.05 * torch.randn_like(p))
        moved, _ = policy.redraw(image, idx, support)
        log_density, _, _ = policy.forward(image, support)
    assert not torch.allclose(moved, terms)
    # Normalised over the old support: its 60 pixels carry all of the mass.
    inside = log_density[0][support.reshape(-1)]
    assert torch.isclose(inside.exp().sum(), torch.tensor(1.0), atol=1e-4)
    assert bool(torch.isfinite(moved).all())
