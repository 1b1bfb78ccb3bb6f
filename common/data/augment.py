"""Training-pair augmentation that keeps the ground truth exact.

Each image of a pair is changed on its own, from a generator the caller seeds
(the pair stream seeds it by run seed and stream position, so a run and its
``--resume`` see the same images):

- **scale** (``data.augment_scale = a < 1``): the image is shrunk by a factor
  drawn uniformly from ``[a, 1]`` and K is mapped with it
  (:func:`common.data.io.resize_pair`; pose unchanged). The two images of a pair
  get different factors, so the scale change between them varies too. A
  shrunk image has fewer NMS maxima: with ``sampling.candidates=rank`` and
  ``replacement=false`` an image whose support falls below
  ``sampling.num_keypoints`` gives all of it (issue 15's run with 0.7 on 640 px
  images drew 1,900 distinct points a sample instead of 2,000).
- **photometric** (``data.augment_photometric = p > 0``): contrast gain in
  ``1 +- 0.3 p``, brightness offset in ``+- 25 p`` grey levels, gamma
  ``exp(+- 0.3 p)`` and Gaussian noise with a standard deviation up to ``5 p``
  grey levels. Geometry is untouched.

Why: a reward fitted on a few hundred training pairs can learn what makes those
particular images' key points good (issue 15's own-scene run gained on its
training pairs and not on other images of the same scenes); seeing each pair
at other scales and exposures asks for a change that holds across them.
"""

from __future__ import annotations

from dataclasses import replace
from functools import partial

import numpy as np

from common.config import DataConfig
from common.data.io import resize_pair
from common.types import Pair

CONTRAST = 0.3
BRIGHTNESS = 25.0
GAMMA = 0.3
NOISE = 5.0


def augment_image(
    image: np.ndarray,
    K: np.ndarray,
    rng: np.random.Generator,
    scale: float = 1.0,
    photometric: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """One image ``(H, W, 3)`` uint8 and its ``(3, 3)`` K, augmented.

    ``scale`` is the smallest shrink factor (1: no scaling), ``photometric`` the
    strength in ``[0, 1]`` (0: none). The draws are made whether or not a part is
    on, so turning one part on does not change the other's draws.
    """
    if not 0.0 < scale <= 1.0:
        raise ValueError(f"augment scale must be in (0, 1], got {scale}")
    if not 0.0 <= photometric <= 1.0:
        raise ValueError(f"augment photometric must be in [0, 1], got {photometric}")
    factor = rng.uniform(scale, 1.0)
    u = rng.uniform(-1.0, 1.0, size=3)  # contrast, brightness, gamma
    noise_std = rng.uniform(0.0, 1.0) * NOISE * photometric
    if scale < 1.0:
        H, W = image.shape[:2]
        image, K = resize_pair(image, K, max(1, round(factor * max(H, W))))
    if photometric > 0.0:
        x = image.astype(np.float32) / 255.0
        x = np.clip(x * (1.0 + CONTRAST * photometric * u[0]), 0.0, 1.0)
        x = np.clip(x + BRIGHTNESS * photometric * u[1] / 255.0, 0.0, 1.0)
        x = x ** np.exp(GAMMA * photometric * u[2])
        x = x * 255.0
        if noise_std > 0.0:
            x = x + rng.normal(0.0, noise_std, size=x.shape).astype(np.float32)
        image = np.clip(np.rint(x), 0, 255).astype(np.uint8)
    return image, np.asarray(K, dtype=np.float64)


def augment_pair(
    pair: Pair, rng: np.random.Generator, scale: float = 1.0, photometric: float = 0.0
) -> Pair:
    """Both images of ``pair`` augmented independently (:func:`augment_image`);
    ``T_0to1`` is unchanged, since neither change moves a camera."""
    # One child generator per image: image 1's draws do not depend on how many
    # numbers image 0's noise took.
    rng0, rng1 = rng.spawn(2)
    image0, K0 = augment_image(pair.image0, pair.K0, rng0, scale, photometric)
    image1, K1 = augment_image(pair.image1, pair.K1, rng1, scale, photometric)
    return replace(pair, image0=image0, image1=image1, K0=K0, K1=K1)


def pair_augmentation(cfg: DataConfig):
    """The training stream's ``augment(pair, rng)`` for ``cfg.augment_*``, or None
    when both are off."""
    if cfg.augment_scale >= 1.0 and cfg.augment_photometric <= 0.0:
        return None
    return partial(
        augment_pair, scale=cfg.augment_scale, photometric=cfg.augment_photometric
    )
