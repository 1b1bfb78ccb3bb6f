"""``rfp eval-sfm``: structure from motion with our features, the paper's Table 2.

For every ``--features`` method: key points of every image of ``--images`` (the
deterministic test procedure; RootSIFT for the baseline), matches of all image
pairs (MNN for networks, the ratio test for RootSIFT), written to a COLMAP
database; COLMAP (pycolmap) verifies the pairs geometrically and maps
incrementally from exactly those key points and matches. Reported for the
largest model (most registered images): registered images, 3D points,
observations, mean track length and mean reprojection error in pixels of the
image files (see :mod:`common.sfm` for coordinates and camera priors).

Output: the JSON (``--output``), a markdown table beside it (``.md``, also
printed), and per method ``<output stem>_colmap/<label>/`` with ``database.db``
and ``sparse/<k>/`` (every model in COLMAP's binary format; ``model`` in the JSON
names the reported one). A rerun replaces that method's database and models.

results.json::

    {"config": {...}, "image_dir", "images", "camera",
     "methods": {LABEL: {"features", "weights", "path", "model", "models",
                         "registered", "points3D", "observations",
                         "track_length", "reprojection_error",
                         "keypoints", "matches", "pairs", "verified_pairs",
                         "inlier_matches", "time": {"features", "matching",
                                                    "verification", "mapping"}}}}

``keypoints``: mean per image; ``matches``: mean per image pair; ``inlier_matches``:
mean per verified pair. Without any model the counts are 0 and the means null.
"""

from __future__ import annotations

import argparse
import itertools
import re
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from common import flags, sfm
from common.data.errors import BadInputError
from common.data.io import read_image, resize_pair
from common.data.yi import read_calibration
from common.eval_spec import FeatureOptions, parse_methods
from common.evaluation import build_method
from common.homography import extract_features, list_images, match_features
from common.system import resolve_device
from learner.eval.report import feature_flags, write_report


@dataclass(frozen=True)
class SfmEvalConfig(FeatureOptions):
    images: str | None = None
    """Folder of images, or a Yi et al. scene folder (images.txt + calibration.txt)."""
    output: str = "sfm.json"
    """Results path; the table (.md) and <stem>_colmap/ (databases, models) beside."""
    max_image_dim: int | None = None
    """Detect on images downscaled to this longer side (key points mapped back to
    the files' pixels); None: as is."""
    max_images: int | None = None
    """Use at most this many images (the first ones)."""
    camera: str = "auto"
    """Camera prior: exif (COLMAP's reader: EXIF focal or 1.2 max(W, H)), yi (the
    scene's calibration, PINHOLE) or auto (yi for a Yi scene, else exif)."""
    camera_model: str = "SIMPLE_RADIAL"
    """COLMAP camera model of the exif prior."""
    single_camera: bool = False
    """One camera shared by all images (exif prior; images of one size)."""
    seed: int = 0
    """Seed of COLMAP's RANSAC and mapper."""
    num_threads: int = -1
    """COLMAP threads (-1: all cores)."""
    progress: bool = True
    """Show progress bars (features, matching, registration)."""
    verbose: bool = False
    """Keep COLMAP's log on stderr."""


def check_config(cfg: SfmEvalConfig) -> None:
    if cfg.images is None:
        raise ValueError("--images DIR: the folder to reconstruct")
    if cfg.camera not in sfm.CAMERA_PRIORS:
        raise ValueError(f"--camera {cfg.camera!r}: choices {sfm.CAMERA_PRIORS}")
    if cfg.camera_model not in sfm.CAMERA_MODELS:
        raise ValueError(
            f"--camera-model {cfg.camera_model!r}: choices {sfm.CAMERA_MODELS}"
        )
    if cfg.max_images is not None and cfg.max_images < 2:
        raise ValueError(f"--max-images must be at least 2, got {cfg.max_images}")
    parse_methods(cfg.features, cfg.weights)


def image_list(cfg: SfmEvalConfig) -> tuple[Path, list[str], dict[str, np.ndarray]]:
    """``(image_dir, names relative to it, K per name for the yi prior)``."""
    root = Path(cfg.images)
    yi = sfm.is_yi_scene(root)
    camera = ("yi" if yi else "exif") if cfg.camera == "auto" else cfg.camera
    if camera == "yi" and not yi:
        raise BadInputError(root / "calibration.txt", "calibration", "file not found")
    if not yi:
        names = [p.name for p in list_images(root)][: cfg.max_images]
        return root, names, {}
    lists = [
        [ln.strip() for ln in (root / f).read_text().splitlines() if ln.strip()]
        for f in ("images.txt", "calibration.txt")
    ]
    names, cal_files = lists[0][: cfg.max_images], lists[1]
    if len(cal_files) < len(names):
        raise BadInputError(
            root / "calibration.txt",
            "calibration",
            f"{len(cal_files)} lines for {len(lists[0])} images",
        )
    Ks = {}
    if camera == "yi":
        for name, cal_file in zip(names, cal_files, strict=False):
            cal = read_calibration(root / cal_file)
            H, W = read_image(root / name).shape[:2]
            if (W, H) != (cal.W, cal.H):
                raise BadInputError(
                    root / cal_file,
                    "imsize",
                    f"[[{cal.W}, {cal.H}]] but {name} is {W}x{H}",
                )
            Ks[name] = cal.K
    return root, names, Ks


def method_folder(cfg: SfmEvalConfig, label: str) -> Path:
    out = Path(cfg.output)
    safe = re.sub(r"[^A-Za-z0-9_.-]+", "_", label)
    return out.parent / f"{out.stem}_colmap" / safe


def _mean(values) -> float | None:
    return float(np.mean(values)) if len(values) else None


def run(cfg: SfmEvalConfig) -> dict:
    """Features, matches, verification and mapping per method; the results."""
    check_config(cfg)
    sfm.require_pycolmap()
    specs = parse_methods(cfg.features, cfg.weights)
    device = resolve_device(cfg.device)
    methods = [
        build_method(
            s.features, s.weights, s.label, device, cfg.max_keypoints, cfg.nms_radius
        )
        for s in specs
    ]
    image_dir, names, Ks = image_list(cfg)
    n = len(names)
    if n < 2:
        raise BadInputError(image_dir, "images", f"need at least 2 images, got {n}")
    folders = {m.label: method_folder(cfg, m.label) for m in methods}
    ids = {}
    with sfm.colmap_log(cfg.verbose):
        for m in methods:
            folder = folders[m.label]
            for old in (folder / "database.db", folder / "sparse"):
                if old.is_dir():
                    shutil.rmtree(old)
                elif old.exists():
                    old.unlink()
            db = folder / "database.db"
            ids[m.label] = sfm.create_database(
                db, image_dir, names, cfg.camera_model, cfg.single_camera
            )
            if Ks:
                sfm.set_pinhole_priors(
                    db, {ids[m.label][name]: K for name, K in Ks.items()}
                )

    feats = {m.label: [] for m in methods}  # ImageFeatures per image, in order
    colmap_kpts = {m.label: {} for m in methods}  # image id -> (N, 2) file pixels
    secs = {m.label: dict.fromkeys(("features", "matching"), 0.0) for m in methods}
    for name in tqdm(names, unit="image", desc="features", disable=not cfg.progress):
        full = read_image(image_dir / name)
        image, S = resize_pair(full, np.eye(3), cfg.max_image_dim)
        scale = (1.0 / S[0, 0], 1.0 / S[1, 1])  # resized -> file pixels
        for m in methods:
            f = extract_features(m, image)
            secs[m.label]["features"] += f.seconds
            feats[m.label].append(f)
            colmap_kpts[m.label][ids[m.label][name]] = sfm.colmap_keypoints(
                f.kpts, scale
            )

    pairs = list(itertools.combinations(range(n), 2))
    matches = {m.label: {} for m in methods}
    bar = tqdm(
        total=len(pairs) * len(methods),
        unit="pair",
        desc="matching",
        disable=not cfg.progress,
    )
    for m in methods:
        im_ids = ids[m.label]
        t0 = time.perf_counter()
        for i, j in pairs:
            f0, f1 = feats[m.label][i], feats[m.label][j]
            idx0, idx1 = match_features(m, f0, f1)
            key = (im_ids[names[i]], im_ids[names[j]])
            matches[m.label][key] = np.stack([idx0, idx1], axis=1)  # (K, 2)
            bar.update(1)
        secs[m.label]["matching"] = time.perf_counter() - t0
    bar.close()

    out = {
        "config": asdict(cfg),
        "image_dir": str(image_dir),
        "images": n,
        "camera": "yi" if Ks else "exif",
        "methods": {},
    }
    for s, m in zip(specs, methods, strict=True):
        out["methods"][m.label] = {
            "features": s.features,
            "weights": s.weights,
            **_reconstruct(
                cfg,
                folders[m.label],
                image_dir,
                colmap_kpts[m.label],
                matches[m.label],
                secs[m.label],
            ),
        }
    return out


def _reconstruct(cfg, folder, image_dir, keypoints, pair_matches, secs) -> dict:
    """Write one method's features, verify, map; its results entry."""
    db = folder / "database.db"
    with sfm.colmap_log(cfg.verbose):
        sfm.write_features(db, keypoints, pair_matches)
        t0 = time.perf_counter()
        sfm.verify(db, cfg.seed, cfg.num_threads)
        t1 = time.perf_counter()
        counts = sfm.database_stats(db)
        bar = tqdm(
            total=len(keypoints),
            unit="image",
            desc=f"mapping {folder.name}",
            disable=not cfg.progress,
        )
        models = sfm.reconstruct(
            db,
            image_dir,
            folder / "sparse",
            cfg.seed,
            cfg.num_threads,
            on_image=bar.update,
        )
        bar.close()
        t2 = time.perf_counter()
    best = sfm.best_model(models)
    stats = (
        sfm.reconstruction_stats(models[best]) if best is not None else sfm.EMPTY_STATS
    )
    n_pairs = len(pair_matches)
    verified = counts["verified_pairs"]
    return {
        "path": str(folder),
        "model": str(folder / "sparse" / str(best)) if best is not None else None,
        "models": len(models),
        **stats,
        "keypoints": _mean([len(k) for k in keypoints.values()]),
        "matches": counts["matches"] / n_pairs if n_pairs else None,
        "pairs": n_pairs,
        "verified_pairs": verified,
        "inlier_matches": counts["inlier_matches"] / verified if verified else None,
        "time": {**secs, "verification": t1 - t0, "mapping": t2 - t1},
    }


def _fmt(value, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def markdown_table(results: dict) -> str:
    """The paper's Table 2 columns plus feature and verification counts."""
    rows = [
        "| Method | Images | Registered | 3D points | Observations | Track length "
        "| Reproj. error [px] | KPs | Matches/pair | Verified pairs |",
        "|" + "---|" * 10,
    ]
    for label, m in results["methods"].items():
        rows.append(
            f"| {label} | {results['images']} | {m['registered']} | {m['points3D']} "
            f"| {m['observations']} | {_fmt(m['track_length'], '.3f')} "
            f"| {_fmt(m['reprojection_error'], '.3f')} | {_fmt(m['keypoints'], '.0f')} "
            f"| {_fmt(m['matches'], '.0f')} | {m['verified_pairs']}/{m['pairs']} |"
        )
    return "\n".join(rows) + "\n"


def main(cfg: SfmEvalConfig) -> Path:
    """Run ``rfp eval-sfm``; returns the JSON path (.md and models beside)."""
    results = run(cfg)
    path = Path(cfg.output)
    write_report(path, results, markdown_table(results))
    print(f"wrote {path}, {path.with_suffix('.md')}, models under")
    for m in results["methods"].values():
        print(f"  {m['model'] or m['path'] + ' (no model)'}")
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``rfp eval-sfm`` flags: one per config field."""
    flags.add_arguments(
        parser,
        SfmEvalConfig,
        repeat=("features",),
        custom={
            "images": {"required": True, "metavar": "DIR"},
            "camera": {"choices": sfm.CAMERA_PRIORS},
            "camera_model": {"choices": sfm.CAMERA_MODELS},
            **feature_flags(" Repeat to compare methods side by side."),
        },
    )


def config_from_args(args: argparse.Namespace) -> SfmEvalConfig:
    """The validated config of parsed ``rfp eval-sfm`` arguments."""
    cfg = flags.from_namespace(SfmEvalConfig, args)
    check_config(cfg)
    return cfg
