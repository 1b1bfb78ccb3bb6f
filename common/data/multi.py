"""Several data folders as one dataset: ``data.path`` (and ``data.val_path``) may
list folders separated by commas, each ``[FORMAT:]PATH`` with FORMAT yi, pairs,
colmap or nerf (detected from the files when omitted), e.g.
``pairs:train/strecha/fountain_p11,colmap:train/room``.

Validation on whole held-out scenes is then one list for training and another
for ``val_path``. A bad pair of one folder costs that pair only, as in the
folder's own reader.
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Sequence

from common.types import Pair

LAYOUTS = ("yi", "pairs", "colmap", "nerf")


def split_entries(text: str) -> list[tuple[str | None, str]]:
    """``"a,pairs:b"`` -> ``[(None, "a"), ("pairs", "b")]``; empty entries fail."""
    out = []
    for entry in text.split(","):
        entry = entry.strip()
        if not entry:
            raise ValueError(f"{text!r}: an empty entry in the list of data folders")
        head, sep, tail = entry.partition(":")
        if sep and head in LAYOUTS:
            out.append((head, tail))
        else:
            out.append((None, entry))
    return out


class ConcatDataset:
    """The pairs of ``datasets`` one after the other (``scene`` of each pair is its
    folder's); ``dataset[i]`` raises what the folder's reader raises."""

    def __init__(self, datasets: Sequence) -> None:
        if not datasets:
            raise ValueError("no data folders given")
        self.datasets = list(datasets)
        self.starts = [0]
        for d in self.datasets:
            self.starts.append(self.starts[-1] + len(d))
        self.scene = "+".join(str(getattr(d, "scene", "")) for d in self.datasets)

    def __len__(self) -> int:
        return self.starts[-1]

    def __getitem__(self, index: int) -> Pair:
        if not 0 <= index < len(self):
            raise IndexError(f"pair {index} of {len(self)}")
        d = bisect.bisect_right(self.starts, index) - 1
        return self.datasets[d][index - self.starts[d]]


def open_many(text: str, open_one: Callable[[str, str | None], object]):
    """The dataset of a comma-separated list (one folder: its own dataset);
    ``open_one(path, layout_or_None)`` opens one folder."""
    entries = split_entries(text)
    if len(entries) == 1:
        layout, path = entries[0]
        return open_one(path, layout)
    return ConcatDataset([open_one(path, layout) for layout, path in entries])


def spread_indices(n: int, count: int | None) -> list[int]:
    """``count`` indices evenly spread over ``range(n)`` (all for None or
    ``count >= n``), in order, without repeats."""
    if count is None or count >= n:
        return list(range(n))
    if count <= 0:
        raise ValueError(f"need a positive number of pairs, got {count}")
    return [int(i * n // count) for i in range(count)]
