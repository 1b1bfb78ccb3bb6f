"""Homography sequences and the mean matching accuracy (MMA) of D2-Net's HPatches
protocol (Dusmanu et al. 2019), behind ``rfp eval-homography``.

A *sequence* is a reference image and targets 2..6 with the homographies
``H_1_k`` that map reference pixels to target pixels (HPatches: folders with
``1.ppm ... 6.ppm`` and text files ``H_1_2 ... H_1_6``, 3x3 values). Without
HPatches, :func:`generate_sequence` makes one from any image: five random
homographies and photometric changes whose strength grows with the index, as
HPatches' difficulty does, deterministic by seed.

Pixel convention: key points and homographies use integer pixel centres (OpenCV's,
the detectors' and HPatches'); resizing a ``W x H`` image to ``W' x H'`` maps
``x`` to ``sx (x + 0.5) - 0.5`` (the corner convention of :mod:`common.data.io`).

MMA: for a pair, the fraction of its matches whose reprojection error
``|H x0 - x1|`` is at most ``t`` pixels (a pair without matches scores 0, never
dropped), averaged over pairs, for ``t = 1..10``. Its summary number
(:func:`mma_auc`) is the mean of MMA over those ten thresholds: the area under the
MMA step curve on ``(0, 10]`` divided by 10.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from common import rootsift
from common.data.errors import BadInputError
from common.data.io import read_image, resize_pair
from common.detection import match_detections
from common.evaluation import FeatureMethod, NetworkMethod, RootSiftMethod

#: Pixel thresholds of the MMA curve.
THRESHOLDS = tuple(range(1, 11))
#: Images per sequence (reference + 5 targets), as in HPatches.
SEQUENCE_LENGTH = 6
#: HPatches sequences with images above 1600x1200 that D2-Net leaves out.
D2NET_EXCLUDED = (
    "i_contruction",
    "i_crownnight",
    "i_dc",
    "i_pencils",
    "i_whitebuilding",
    "v_artisans",
    "v_astronautis",
    "v_talent",
)
IMAGE_SUFFIXES = (".ppm", ".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")

# Generator ranges at full strength (the last target of a sequence).
MAX_ROTATION_DEG = 25.0
MAX_SCALE = 1.4  # zoom in or out by up to this factor
MAX_SHIFT = 0.08  # of the image size
MAX_PERSPECTIVE = 0.12  # corner displacement, of the shorter side
MAX_GAIN = 1.5
MAX_GAMMA = 1.6
MAX_BIAS = 0.15  # of the intensity range
MAX_TINT = 1.15  # per-channel gain
MAX_NOISE = 0.02  # Gaussian noise sigma, of the intensity range


@dataclass
class Sequence:
    """A reference ``images[0]`` and targets ``images[1:]`` (RGB ``uint8``
    ``(H, W, 3)``) with ``homographies[k - 1]`` ``(3, 3)`` mapping reference
    pixels to ``images[k]`` pixels. ``kind``: ``illumination`` (HPatches ``i_``),
    ``viewpoint`` (``v_``) or ``generated``."""

    name: str
    images: list[np.ndarray]
    homographies: list[np.ndarray]
    kind: str = "generated"
    files: list[str] = field(default_factory=list)


# --- reading and writing HPatches-style folders -----------------------------------


def read_homography(path: str | Path) -> np.ndarray:
    """A 3x3 text homography (whitespace-separated), normalised to ``H[2, 2] = 1``;
    bad values -> BadInputError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise BadInputError(path, "homography", "file not found")
    try:
        values = [float(v) for v in path.read_text().split()]
    except ValueError:
        raise BadInputError(path, "homography", "not numeric") from None
    if len(values) != 9:
        raise BadInputError(path, "homography", f"expected 9 values, got {len(values)}")
    H = np.array(values, dtype=np.float64).reshape(3, 3)
    if not np.all(np.isfinite(H)):
        raise BadInputError(path, "homography", "non-finite value")
    if abs(H[2, 2]) < 1e-12 or abs(np.linalg.det(H)) < 1e-12 * abs(H[2, 2]) ** 3:
        raise BadInputError(path, "homography", "singular matrix")
    return H / H[2, 2]


def _image_file(folder: Path, index: int) -> Path | None:
    for suffix in IMAGE_SUFFIXES:
        path = folder / f"{index}{suffix}"
        if path.is_file():
            return path
    return None


def is_sequence_folder(folder: str | Path) -> bool:
    """Whether a folder holds a reference image ``1.ppm`` (or .png, .jpg...) and
    ``H_1_2``."""
    folder = Path(folder)
    return _image_file(folder, 1) is not None and (folder / "H_1_2").is_file()


def sequence_kind(name: str) -> str:
    if name.startswith("i_"):
        return "illumination"
    if name.startswith("v_"):
        return "viewpoint"
    return "other"


def list_sequences(root: str | Path, exclude: tuple[str, ...] = ()) -> list[Path]:
    """Sequence folders of an HPatches root (sorted; ``root`` itself if it is one),
    without the names in ``exclude``. Sub-folders without ``1.ppm``/``H_1_2`` are
    not sequences and are ignored; none at all is an error."""
    root = Path(root)
    if not root.is_dir():
        raise BadInputError(root, "hpatches", "folder not found")
    if is_sequence_folder(root):
        return [root]
    found = sorted(p for p in root.iterdir() if p.is_dir() and is_sequence_folder(p))
    if not found:
        raise BadInputError(root, "hpatches", "no sequence folder (1.ppm + H_1_2)")
    return [p for p in found if p.name not in exclude]


def _resize(image: np.ndarray, max_image_dim: int | None):
    # With K = I, resize_pair returns the pixel map A itself.
    return resize_pair(image, np.eye(3), max_image_dim)


def read_sequence(folder: str | Path, max_image_dim: int | None = None) -> Sequence:
    """One HPatches-style sequence: images ``1..n`` and ``H_1_2..H_1_n`` (n up to
    6, at least 2). With ``max_image_dim`` every image is downscaled and each
    homography adapted (``A_k H A_1^-1``), so errors are in the resized pixels."""
    folder = Path(folder)
    ref_file = _image_file(folder, 1)
    if ref_file is None:
        raise BadInputError(folder / "1.ppm", "image", "file not found")
    ref, A0 = _resize(read_image(ref_file), max_image_dim)
    images, homographies, files = [ref], [], [str(ref_file)]
    for k in range(2, SEQUENCE_LENGTH + 1):
        h_file, im_file = folder / f"H_1_{k}", _image_file(folder, k)
        if not h_file.is_file() and im_file is None:
            break
        if im_file is None:
            raise BadInputError(folder / f"{k}.ppm", "image", "file not found")
        H = read_homography(h_file)
        image, A = _resize(read_image(im_file), max_image_dim)
        H = A @ H @ np.linalg.inv(A0)
        images.append(image)
        homographies.append(H / H[2, 2])
        files.append(str(im_file))
    if not homographies:
        raise BadInputError(folder / "H_1_2", "homography", "file not found")
    return Sequence(
        folder.name, images, homographies, sequence_kind(folder.name), files
    )


def write_sequence(seq: Sequence, folder: str | Path) -> Path:
    """Write a sequence in the HPatches layout (``k.ppm``, ``H_1_k``); returns the
    folder. Homographies are written with 17 significant digits (exact round trip)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for k, image in enumerate(seq.images, start=1):
        path = folder / f"{k}.ppm"
        if not cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR)):
            raise OSError(f"{path}: could not write the image")
    for k, H in enumerate(seq.homographies, start=2):
        rows = [" ".join(f"{v:.17g}" for v in row) for row in H]
        (folder / f"H_1_{k}").write_text("\n".join(rows) + "\n")
    return folder


# --- generation ---------------------------------------------------------------------


def _is_convex(quad: np.ndarray) -> bool:
    """Corners ``(4, 2)`` in order: all turns in the same direction."""
    edges = np.roll(quad, -1, axis=0) - quad  # (4, 2)
    nxt = np.roll(edges, -1, axis=0)
    cross = edges[:, 0] * nxt[:, 1] - edges[:, 1] * nxt[:, 0]
    return bool(np.all(cross > 0) or np.all(cross < 0))


def random_homography(
    rng: np.random.Generator, width: int, height: int, strength: float = 1.0
) -> np.ndarray:
    """A random homography ``(3, 3)`` of a ``width x height`` image: rotation about
    the centre, zoom, shift and perspective (independent corner displacements),
    each up to ``strength`` times the module's maximum. Always orientation
    preserving with a convex image of the frame."""
    c = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    src = np.array(
        [[0, 0], [width - 1, 0], [width - 1, height - 1], [0, height - 1]], float
    )
    for _ in range(100):
        angle = np.deg2rad(rng.uniform(-1, 1) * MAX_ROTATION_DEG * strength)
        scale = np.exp(rng.uniform(-1, 1) * np.log(MAX_SCALE) * strength)
        shift = rng.uniform(-1, 1, 2) * MAX_SHIFT * strength * np.array([width, height])
        corner_shift = MAX_PERSPECTIVE * strength * min(width, height)
        jitter = rng.uniform(-1, 1, (4, 2)) * corner_shift
        cos, sin = np.cos(angle), np.sin(angle)
        R = np.array([[cos, -sin], [sin, cos]])
        dst = c + scale * (src - c) @ R.T + shift + jitter  # (4, 2)
        if _is_convex(dst):
            H = cv2.getPerspectiveTransform(
                src.astype(np.float32), dst.astype(np.float32)
            )
            return H / H[2, 2]
    raise RuntimeError("random_homography: no convex warp in 100 draws")


def photometric_change(
    image: np.ndarray, rng: np.random.Generator, strength: float = 1.0
) -> np.ndarray:
    """Gain, gamma, bias and a colour tint on an RGB ``uint8`` image, up to
    ``strength`` times the maxima (noise is added after warping, see
    :func:`generate_sequence`)."""
    s = strength
    gain = np.exp(rng.uniform(-1, 1) * np.log(MAX_GAIN) * s)
    gamma = np.exp(rng.uniform(-1, 1) * np.log(MAX_GAMMA) * s)
    bias = rng.uniform(-1, 1) * MAX_BIAS * s
    tint = np.exp(rng.uniform(-1, 1, 3) * np.log(MAX_TINT) * s)
    x = image.astype(np.float32) / 255.0
    x = (x**gamma) * (gain * tint.astype(np.float32)) + bias
    return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def generate_sequence(
    image: np.ndarray,
    seed: int | list[int],
    name: str = "generated",
    length: int = SEQUENCE_LENGTH,
) -> Sequence:
    """A sequence from one RGB image: target ``k`` (2..length) is the image under
    :func:`photometric_change` and :func:`random_homography` of strength
    ``(k - 1) / (length - 1)``, warped into a frame of the same size (outside the
    reference: black), plus Gaussian noise. Deterministic by ``seed``."""
    rng = np.random.default_rng(seed)
    Hh, Ww = image.shape[:2]
    images, homographies = [np.ascontiguousarray(image)], []
    for k in range(2, length + 1):
        s = (k - 1) / (length - 1)
        H = random_homography(rng, Ww, Hh, s)
        changed = photometric_change(image, rng, s)
        warped = cv2.warpPerspective(
            changed, H, (Ww, Hh), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0)
        )
        sigma = rng.uniform(0, 1) * MAX_NOISE * s * 255.0
        noise = rng.normal(0.0, 1.0, warped.shape) * sigma
        images.append(np.clip(warped + noise + 0.5, 0, 255).astype(np.uint8))
        homographies.append(H)
    return Sequence(name, images, homographies, "generated")


def list_images(folder: str | Path) -> list[Path]:
    """Image files of a folder (sorted by name); none -> BadInputError."""
    folder = Path(folder)
    if not folder.is_dir():
        raise BadInputError(folder, "images", "folder not found")
    files = sorted(
        p
        for p in folder.iterdir()
        if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
    )
    if not files:
        raise BadInputError(folder, "images", "no image files")
    return files


# --- matching accuracy ------------------------------------------------------------


def project(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Points ``(N, 2)`` under a homography; a point sent to infinity -> inf."""
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    x = np.concatenate([pts, np.ones((len(pts), 1))], axis=1) @ H.T  # (N, 3)
    w = x[:, 2:]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.where(np.abs(w) > 1e-12, x[:, :2] / w, np.inf)
    return out


def match_errors(H: np.ndarray, kpts0: np.ndarray, kpts1: np.ndarray) -> np.ndarray:
    """Reprojection errors ``(K,)`` in target pixels of matched reference points
    ``kpts0`` ``(K, 2)`` and target points ``kpts1`` ``(K, 2)``."""
    d = project(H, kpts0) - np.asarray(kpts1, dtype=np.float64).reshape(-1, 2)
    e = np.linalg.norm(d, axis=1)
    return np.where(np.isnan(e), np.inf, e)


def matching_accuracy(
    errors: np.ndarray, thresholds: tuple[float, ...] = THRESHOLDS
) -> np.ndarray:
    """Fraction ``(T,)`` of a pair's matches with error ``<= t`` per threshold; a
    pair without matches scores 0 at every threshold."""
    errors = np.asarray(errors, dtype=np.float64).reshape(-1)
    if errors.size == 0:
        return np.zeros(len(thresholds))
    return np.array([np.mean(errors <= t) for t in thresholds])


def mean_matching_accuracy(accuracies) -> np.ndarray:
    """MMA ``(T,)``: the mean over pairs of :func:`matching_accuracy` ``(P, T)``."""
    acc = np.asarray(accuracies, dtype=np.float64)
    if acc.ndim != 2 or acc.shape[0] == 0:
        raise ValueError(f"accuracies: expected (P, T) with P > 0, got {acc.shape}")
    return acc.mean(axis=0)


def mma_auc(mma) -> float:
    """The mean of an MMA curve over its thresholds (1..10 px: its area over
    ``(0, 10]`` divided by 10)."""
    return float(np.mean(np.asarray(mma, dtype=np.float64)))


# --- per-image features of an evaluation method -----------------------------------


@dataclass
class ImageFeatures:
    """Pixel key points ``kpts`` ``(N, 2)`` float64 of one image and what the
    method needs to match them (``Detections`` or ``SiftFeatures``)."""

    kpts: np.ndarray
    native: object
    seconds: float = 0.0

    def __len__(self) -> int:
        return int(len(self.kpts))


def extract_features(method: FeatureMethod, image: np.ndarray) -> ImageFeatures:
    """Detect and describe one image the way ``method.match`` does for a pair, so
    each image of a sequence or folder is processed once."""
    t0 = time.perf_counter()
    if isinstance(method, RootSiftMethod):
        f = rootsift.sift_features(image, method.max_features)
        return ImageFeatures(f.kpts, f, time.perf_counter() - t0)
    if isinstance(method, NetworkMethod):
        with torch.no_grad():
            d = method.detect(image)
        kpts = d.kpts.cpu().numpy().astype(np.float64)
        return ImageFeatures(kpts, d, time.perf_counter() - t0)
    raise TypeError(f"extract_features: unsupported method {type(method).__name__}")


def match_features(
    method: FeatureMethod, f0: ImageFeatures, f1: ImageFeatures
) -> tuple[np.ndarray, np.ndarray]:
    """Match indices ``idx0``, ``idx1`` ``(K,)`` int64: MNN for networks, Lowe's
    ratio test for RootSIFT (the baseline's definition, as in ``rfp eval``)."""
    if isinstance(method, RootSiftMethod):
        m = rootsift.ratio_match(f0.native.desc, f1.native.desc, method.ratio)
        return m.idx0.astype(np.int64), m.idx1.astype(np.int64)
    with torch.no_grad():
        m = match_detections(f0.native, f1.native)
    return m.idx0.cpu().numpy().astype(np.int64), m.idx1.cpu().numpy().astype(np.int64)
