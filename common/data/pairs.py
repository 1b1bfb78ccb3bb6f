"""Reader of the pairs-with-ground-truth layout (ScanNet / YFCC / MegaDepth test files).

``pairs_with_gt.txt`` holds one pair per line, 38 whitespace-separated fields::

    name0 name1 rot0 rot1 K0(9, row-major) K1(9) T_0to1(16, row-major 4x4)

``T_0to1`` maps camera-0 to camera-1 coordinates. Image names are relative to the
folder's ``images/`` subfolder when it exists, else to the folder itself. Blank lines
and lines starting with ``#`` are ignored.

EXIF rotations: only ``0`` is supported; a non-zero ``rot0``/``rot1`` is rejected
with a BadInputError rather than silently mis-rotating the intrinsics and the pose
(none of the bundled sets uses it).

Lines are parsed in ``__getitem__``, so one malformed line spoils one pair only; the
error names the file, the line and the field.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from common.data.errors import BadInputError
from common.data.io import (
    read_image,
    resize_images,
    validate_calibration,
    validate_pose,
)
from common.types import Pair

PAIRS_FILE = "pairs_with_gt.txt"
NUM_FIELDS = 38
# (field name, first column, number of columns) after the two image names.
_NUMERIC_FIELDS = (("rot0", 2, 1), ("rot1", 3, 1), ("K0", 4, 9), ("K1", 13, 9))
_POSE_FIELD = ("T_0to1", 22, 16)


def _floats(tokens: list[str], field: str, file: Path, line: int) -> np.ndarray:
    try:
        return np.array([float(tok) for tok in tokens], dtype=np.float64)
    except ValueError:
        bad = next(tok for tok in tokens if not _is_float(tok))
        raise BadInputError(file, field, f"not a number: {bad!r}", line=line) from None


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


class PairsDataset:
    """Pairs listed in a pairs-with-gt text file."""

    def __init__(
        self,
        root: str | Path,
        pairs_file: str | Path = PAIRS_FILE,
        max_image_dim: int | None = None,
        scene: str | None = None,
    ) -> None:
        self.root = Path(root)
        self.file = self.root / pairs_file
        if not self.file.is_file():
            raise BadInputError(self.file, "file", "file not found")
        self.max_image_dim = max_image_dim
        self.scene = scene if scene is not None else self.root.resolve().name
        images = self.root / "images"
        self.image_dir = images if images.is_dir() else self.root
        # (line number, fields) of every pair line; parsing waits for __getitem__.
        self.lines: list[tuple[int, list[str]]] = []
        for number, text in enumerate(self.file.read_text().splitlines(), start=1):
            text = text.strip()
            if text and not text.startswith("#"):
                self.lines.append((number, text.split()))

    def __len__(self) -> int:
        return len(self.lines)

    def pair_name(self, index: int) -> str:
        tokens = self.lines[index][1]
        names = [Path(tok).stem for tok in tokens[:2]]
        return "-".join(names)

    def pair_images(self, index: int) -> tuple[str, str]:
        """The two image names of line ``index`` as written (no file is read)."""
        tokens = self.lines[index][1]
        if len(tokens) < 2:
            line = self.lines[index][0]
            raise BadInputError(
                self.file, "image names", "fewer than 2 fields", line=line
            )
        return tokens[0], tokens[1]

    def parse(self, index: int) -> tuple[str, str, np.ndarray, np.ndarray, np.ndarray]:
        """``(name0, name1, K0, K1, T_0to1)`` of one line, validated."""
        line, tokens = self.lines[index]
        if len(tokens) != NUM_FIELDS:
            raise BadInputError(
                self.file,
                "fields",
                f"expected {NUM_FIELDS} fields, got {len(tokens)}",
                line=line,
            )
        values = {}
        for field, start, count in _NUMERIC_FIELDS:
            values[field] = _floats(
                tokens[start : start + count], field, self.file, line
            )
        for field in ("rot0", "rot1"):
            if values[field][0] != 0:
                raise BadInputError(
                    self.file,
                    field,
                    f"EXIF rotation {tokens[2 if field == 'rot0' else 3]} is not "
                    "supported (only 0)",
                    line=line,
                )
        K = {}
        for field in ("K0", "K1"):
            try:
                K[field] = validate_calibration(values[field], self.file, field)
            except BadInputError as e:
                raise BadInputError(e.file, e.field, e.reason, line=line) from None
        field, start, count = _POSE_FIELD
        T = _floats(tokens[start : start + count], field, self.file, line)
        try:
            T_0to1 = validate_pose(T, self.file, field)
        except BadInputError as e:
            raise BadInputError(e.file, e.field, e.reason, line=line) from None
        return tokens[0], tokens[1], K["K0"], K["K1"], T_0to1

    def __getitem__(self, index: int) -> Pair:
        name0, name1, K0, K1, T_0to1 = self.parse(index)
        pair = Pair(
            image0=read_image(self.image_dir / name0),
            image1=read_image(self.image_dir / name1),
            K0=K0,
            K1=K1,
            T_0to1=T_0to1,
            name=self.pair_name(index),
            scene=self.scene,
        )
        return resize_images(pair, self.max_image_dim)
