"""Small COLMAP models written by hand (struct for binary, plain text), for the
reader's tests: the bytes follow COLMAP's reconstruction_io.cc, not our parser."""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np

MODEL_IDS = {"SIMPLE_RADIAL": 2, "OPENCV": 4, "PINHOLE": 1}


def tiny_scene(seed: int = 0):
    """Two cameras and three images looking at a cloud of 60 points: cameras
    ``{id: (model, W, H, params)}``, images ``{id: (qvec, tvec, camera_id, name,
    [(x, y, point3D_id)])}``. Image 1 sees points 0-39, image 2 points 20-59,
    image 3 points 10-29: overlaps (shared over the smaller view) 0.5 for 1-2,
    1.0 for 1-3 and 0.5 for 2-3. Optical axes at 0, 12 and 30 degrees."""
    rng = np.random.default_rng(seed)
    cameras = {
        1: ("OPENCV", 64, 48, [50.0, 51.0, 32.5, 24.5, 0.01, -0.002, 1e-3, -1e-3]),
        7: ("SIMPLE_RADIAL", 64, 48, [49.0, 32.0, 24.0, 0.02]),
    }
    seen = {1: range(0, 40), 2: range(20, 60), 3: range(10, 30)}
    angles = {1: 0.0, 2: 12.0, 3: 30.0}  # rotation about y, degrees
    images = {}
    for iid, ids in seen.items():
        a = np.radians(angles[iid]) / 2
        qvec = [np.cos(a), 0.0, np.sin(a), 0.0]
        tvec = [0.3 * iid, -0.1, 2.0 + 0.1 * iid]
        points = [(*rng.uniform(0, 60, 2), -1) for _ in range(5)]  # unmatched
        points += [(*rng.uniform(0, 60, 2), pid) for pid in ids]
        cid = 1 if iid < 3 else 7
        images[iid] = (qvec, tvec, cid, f"im{iid}.png", points)
    return cameras, images


def write_text(folder: Path, cameras, images) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# Camera list", "# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]"]
    for cid, (model, w, h, params) in cameras.items():
        lines.append(
            " ".join(
                [str(cid), model, str(w), str(h), *(repr(float(v)) for v in params)]
            )
        )
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Image list with two lines of data per image:"]
    for iid, (q, t, cid, name, points) in images.items():
        lines.append(
            " ".join([str(iid), *(repr(float(v)) for v in [*q, *t]), str(cid), name])
        )
        lines.append(
            " ".join(f"{float(x)!r} {float(y)!r} {int(pid)}" for x, y, pid in points)
        )
    (folder / "images.txt").write_text("\n".join(lines) + "\n")
    return folder


def write_binary(folder: Path, cameras, images) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    out = struct.pack("<Q", len(cameras))
    for cid, (model, w, h, params) in cameras.items():
        out += struct.pack("<iiQQ", cid, MODEL_IDS[model], w, h)
        out += struct.pack(f"<{len(params)}d", *params)
    (folder / "cameras.bin").write_bytes(out)
    out = struct.pack("<Q", len(images))
    for iid, (q, t, cid, name, points) in images.items():
        out += struct.pack("<I7dI", iid, *q, *t, cid) + name.encode() + b"\0"
        out += struct.pack("<Q", len(points))
        for x, y, pid in points:
            out += struct.pack("<ddq", x, y, pid)
    (folder / "images.bin").write_bytes(out)
    return folder


def write_images(folder: Path, cameras, images, seed: int = 0) -> None:
    """Random-texture image files of the cameras' sizes."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    for _, _, cid, name, _ in images.values():
        _, w, h, _ = cameras[cid]
        cv2.imwrite(str(folder / name), rng.integers(0, 255, (h, w, 3), np.uint8))
