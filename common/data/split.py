"""Hold out images, not pairs, of one scene: ``data.split_images`` (and
``rfp eval --split-images``).

A user fine-tuning on their own scene wants to know whether the network improved
on images of that scene it never saw. Holding out pairs is not enough: every image
of a held-out pair may sit in some training pair. So each folder's images (the
names its pairs use, sorted) are dealt into two sides: every ``every``-th image,
from the first, is a training image, the others are held out. Training reads the
pairs of two training images, validation and evaluation the pairs of two held-out
images; pairs across the sides are read by neither.
"""

from __future__ import annotations

import warnings

from common.data.errors import BadInputError
from common.types import Pair

#: The sides of a split.
SIDES = ("train", "val")


def split_names(names, every: int) -> dict[str, str]:
    """Each name of ``names`` -> ``"train"`` or ``"val"``: sorted, the 1st,
    ``(every + 1)``-th, ... are ``train``."""
    if every < 2:
        raise ValueError(f"split_images: at least 2 (1 holds nothing out), got {every}")
    ordered = sorted(set(names))
    return {n: "train" if k % every == 0 else "val" for k, n in enumerate(ordered)}


class ImageSplit:
    """The pairs of ``dataset`` whose two images lie on ``side`` of the split
    (``scene`` and the pair items are the folder's own).

    ``dataset`` needs ``pair_images(index) -> (name0, name1)``, which the yi, pairs,
    colmap and nerf readers have. A pairs-file line too short to name two images is
    dropped here and reported in ``bad_lines`` (its BadInputError), as the reader
    would drop it when read."""

    def __init__(self, dataset, every: int, side: str) -> None:
        if side not in SIDES:
            raise ValueError(f"unknown side {side!r}; choices: {', '.join(SIDES)}")
        if not hasattr(dataset, "pair_images"):
            raise ValueError(
                f"split_images: the {type(dataset).__name__} data has no image names"
            )
        self.dataset = dataset
        self.every = every
        self.side = side
        self.scene = getattr(dataset, "scene", "")
        # Frames the reader dropped (nerf) are still reported by the evaluator.
        self.bad_frames = getattr(dataset, "bad_frames", {})
        self.missing_frames = getattr(dataset, "missing_frames", [])
        names: list[tuple[int, tuple[str, str]]] = []
        self.bad_lines: list[BadInputError] = []
        for index in range(len(dataset)):
            try:
                names.append((index, dataset.pair_images(index)))
            except BadInputError as e:
                self.bad_lines.append(e)
        if self.bad_lines:
            warnings.warn(
                f"split_images: {len(self.bad_lines)} pair(s) without two image "
                f"names left out: {self.bad_lines[0]}",
                stacklevel=2,
            )
        sides = split_names((n for _, pair in names for n in pair), every)
        self.indices = [
            index
            for index, (name0, name1) in names
            if sides[name0] == side and sides[name1] == side
        ]

    def __len__(self) -> int:
        return len(self.indices)

    def pair_name(self, index: int) -> str:
        return self.dataset.pair_name(self.indices[index])

    def pair_images(self, index: int) -> tuple[str, str]:
        return self.dataset.pair_images(self.indices[index])

    def __getitem__(self, index: int) -> Pair:
        if not 0 <= index < len(self):
            raise IndexError(f"pair {index} of {len(self)}")
        return self.dataset[self.indices[index]]
