"""``rfp reconstruct``: a folder of one's own images to a COLMAP model to train on.

The sparse part of the MegaDepth recipe, with COLMAP through pycolmap: SIFT
features, exhaustive matching (every pair; ``--matcher sequential`` matches each
image with the next ``--overlap`` ones, for video), COLMAP's geometric
verification and incremental mapping. The output folder is what ``--data
colmap:DATA`` / ``data.source=colmap`` read (:mod:`common.data.colmap`)::

    DATA/images/          the input images (copied, or linked with --link)
    DATA/sparse/0/        the largest model, COLMAP binary (cameras, images, points3D)
    DATA/sparse/1/ ...    any smaller models
    DATA/database.db      COLMAP's features and matches
    DATA/reconstruction.json   what was registered, the settings, the time

Cameras: one per image (or one for all with ``--single-camera``) of
``--camera-model`` (COLMAP's default SIMPLE_RADIAL; OPENCV for strong distortion),
with the EXIF focal length when present, else ``1.2 max(W, H)``, refined by bundle
adjustment. Distortion is then removed by the reader, image by image.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from common import flags, sfm
from common.data.errors import BadInputError
from common.homography import list_images

MATCHERS = ("exhaustive", "sequential")


@dataclass(frozen=True)
class ReconstructConfig:
    images: str | None = None
    """Folder of images (jpg, png, ...; sub-folders are not searched)."""
    output: str | None = None
    """Output folder DATA (images/, sparse/0/, database.db, reconstruction.json)."""
    matcher: str = "exhaustive"
    """exhaustive (all pairs) or sequential (each image with the next --overlap)."""
    overlap: int = 10
    """Sequential matcher: images matched after each one (name order)."""
    camera_model: str = "SIMPLE_RADIAL"
    """COLMAP camera model: SIMPLE_RADIAL, SIMPLE_PINHOLE, PINHOLE, RADIAL, OPENCV."""
    single_camera: bool = False
    """One camera shared by all images (same device and zoom, same size)."""
    max_image_dim: int = 3200
    """SIFT runs on images downscaled to this longer side (COLMAP's default)."""
    max_features: int = 8192
    """SIFT features per image (COLMAP's default)."""
    link: bool = False
    """Symlink DATA/images/* to the input files instead of copying them."""
    overwrite: bool = False
    """Replace an existing, non-empty output folder."""
    seed: int = 0
    """Seed of COLMAP's RANSAC and mapper."""
    num_threads: int = -1
    """COLMAP threads (-1: all cores)."""
    progress: bool = True
    """Show a progress bar over registered images."""
    verbose: bool = False
    """Keep COLMAP's log on stderr."""


def check_config(cfg: ReconstructConfig) -> None:
    if cfg.images is None:
        raise ValueError("--images DIR: the folder of images to reconstruct")
    if cfg.output is None:
        raise ValueError("--output DATA: the folder to write the model to")
    if cfg.matcher not in MATCHERS:
        raise ValueError(f"--matcher {cfg.matcher!r}: choices {', '.join(MATCHERS)}")
    if cfg.camera_model not in sfm.CAMERA_MODELS:
        raise ValueError(
            f"--camera-model {cfg.camera_model!r}: choices "
            f"{', '.join(sfm.CAMERA_MODELS)}"
        )
    for name in ("overlap", "max_image_dim", "max_features"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be positive")


def prepare_output(cfg: ReconstructConfig, files: list[Path]) -> Path:
    """An empty ``DATA`` with ``DATA/images`` holding (or linking) the images."""
    out = Path(cfg.output)
    if out.exists() and any(out.iterdir()):
        if not cfg.overwrite:
            raise FileExistsError(f"{out}: not empty (--overwrite replaces it)")
        shutil.rmtree(out)
    image_dir = out / "images"
    image_dir.mkdir(parents=True, exist_ok=True)
    for f in files:
        if cfg.link:
            os.symlink(f.resolve(), image_dir / f.name)
        else:
            shutil.copy2(f, image_dir / f.name)
    return out


def match(cfg: ReconstructConfig, database: Path) -> None:
    """SIFT matching with COLMAP's geometric verification."""
    pycolmap = sfm.require_pycolmap()
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = cfg.num_threads
    options.use_gpu = False
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = cfg.seed
    if cfg.matcher == "exhaustive":
        pycolmap.match_exhaustive(
            database,
            matching_options=options,
            verification_options=verification,
            device=pycolmap.Device.cpu,
        )
    else:
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = cfg.overlap
        pycolmap.match_sequential(
            database,
            matching_options=options,
            pairing_options=pairing,
            verification_options=verification,
            device=pycolmap.Device.cpu,
        )


def extract(cfg: ReconstructConfig, database: Path, image_dir: Path, names) -> None:
    pycolmap = sfm.require_pycolmap()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = cfg.camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = cfg.max_image_dim
    extraction.num_threads = cfg.num_threads
    extraction.use_gpu = False
    extraction.sift.max_num_features = cfg.max_features
    mode = pycolmap.CameraMode.SINGLE if cfg.single_camera else pycolmap.CameraMode.AUTO
    pycolmap.extract_features(
        database,
        image_dir,
        image_names=list(names),
        camera_mode=mode,
        reader_options=reader,
        extraction_options=extraction,
        device=pycolmap.Device.cpu,
    )


def largest_first(sparse: Path, models: dict) -> int | None:
    """Renames model folders so that ``sparse/0`` is the largest; its old index."""
    best = sfm.best_model(models)
    if best is not None and best != 0:
        swap = sparse / "_swap"
        (sparse / "0").rename(swap)
        (sparse / str(best)).rename(sparse / "0")
        swap.rename(sparse / str(best))
    return best


def run(cfg: ReconstructConfig) -> dict:
    """Features, matching, mapping; the summary written to reconstruction.json."""
    from tqdm import tqdm

    check_config(cfg)
    files = list_images(cfg.images)
    if len(files) < 2:
        raise BadInputError(cfg.images, "images", f"need 2 images, got {len(files)}")
    out = prepare_output(cfg, files)
    image_dir, database = out / "images", out / "database.db"
    names = [f.name for f in files]
    secs = {}
    with sfm.colmap_log(cfg.verbose):
        start = time.perf_counter()
        extract(cfg, database, image_dir, names)
        secs["features"] = time.perf_counter() - start
        start = time.perf_counter()
        match(cfg, database)
        secs["matching"] = time.perf_counter() - start
        start = time.perf_counter()
        bar = tqdm(
            total=len(names), unit="image", desc="registered", disable=not cfg.progress
        )
        models = sfm.reconstruct(
            database,
            image_dir,
            out / "sparse",
            cfg.seed,
            cfg.num_threads,
            on_image=bar.update,
        )
        bar.close()
        secs["mapping"] = time.perf_counter() - start
        best = largest_first(out / "sparse", models)
        stats = sfm.database_stats(database)
    summary = {
        "config": asdict(cfg),
        "images": len(names),
        "models": len(models),
        "model": str(out / "sparse" / "0") if best is not None else None,
        "time": secs,
        "verified_pairs": stats["verified_pairs"],
        "matched_pairs": stats["matched_pairs"],
    }
    if best is None:
        summary.update(sfm.EMPTY_STATS, unregistered=names)
    else:
        rec = models[best]
        registered = {rec.images[i].name for i in rec.reg_image_ids()}
        summary.update(sfm.reconstruction_stats(rec))
        summary["unregistered"] = [n for n in names if n not in registered]
    (out / "reconstruction.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def main(cfg: ReconstructConfig) -> Path:
    """Run ``rfp reconstruct``; returns the output folder (``--data colmap:DATA``)."""
    summary = run(cfg)
    out = Path(cfg.output)
    if summary["model"] is None:
        raise ValueError(
            f"COLMAP built no model from the {summary['images']} images of "
            f"{cfg.images} ({summary['verified_pairs']} verified pairs); see "
            f"{out / 'reconstruction.json'}"
        )
    left = summary["unregistered"]
    print(
        f"registered {summary['registered']} of {summary['images']} images, "
        f"{summary['points3D']} points, reprojection error "
        f"{summary['reprojection_error']:.2f} px"
        + (f"; not registered: {', '.join(left)}" if left else "")
    )
    print(f"train on it with --data colmap:{out} (or data.source=colmap)")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``rfp reconstruct`` flags: one per config field."""
    flags.add_arguments(
        parser,
        ReconstructConfig,
        custom={
            "images": {"required": True, "metavar": "DIR"},
            "output": {"required": True, "metavar": "DATA"},
            "matcher": {"choices": MATCHERS},
            "camera_model": {"choices": sfm.CAMERA_MODELS},
        },
    )


def config_from_args(args: argparse.Namespace) -> ReconstructConfig:
    """The validated config of parsed ``rfp reconstruct`` arguments."""
    cfg = flags.from_namespace(ReconstructConfig, args)
    check_config(cfg)
    return cfg
