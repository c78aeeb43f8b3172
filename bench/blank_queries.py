"""A dataset of query images of NO place (for ``bench/calibrate_confidence.py --blank``): the
panoramas of an existing dataset folder, and as queries uniform noise, blurred noise, solid
colours, gradients, checkerboards and stripes, and random flat shapes, all placed far from
every panorama (so every result is wrong).

    python bench/blank_queries.py DATASET OUT [--seed 1]

``DATASET``: a dataset folder (e.g. the cross-capture one); its ``panoramas.csv`` and
``dataset.json`` are copied (paths rewritten to stay valid from ``OUT``). Seeded: the same
seed gives the same images. ``tests/services/test_search_confidence_real.py`` tests other
images of the same kinds (seed 0) against the calibration made with these.
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
from pathlib import Path

import cv2
import numpy as np


def blank_images(seed: int) -> dict[str, np.ndarray]:
    """name -> BGR uint8 image: 44 images of no place."""
    rng = np.random.default_rng(seed)
    out: dict[str, np.ndarray] = {}
    sizes = [(480, 640), (640, 480), (300, 400), (720, 960), (250, 250)]
    for i in range(10):
        out[f"noise_{i}"] = rng.integers(0, 256, (*sizes[i % 5], 3), dtype=np.uint8)
    for i in range(6):
        noise = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
        out[f"blurnoise_{i}"] = cv2.GaussianBlur(noise, (0, 0), 1.0 + 3 * i)
    for i, bgr in enumerate([(0, 0, 0), (255, 255, 255), (128, 128, 128), (200, 60, 30),
                             (20, 180, 200), (10, 120, 10)]):
        out[f"solid_{i}"] = np.full((480, 640, 3), bgr, np.uint8)
    for i in range(6):
        ramp = np.linspace(0, 255, 640)[None, :] * np.ones((480, 1))
        if i % 2:
            ramp = np.linspace(0, 255, 480)[:, None] * np.ones((1, 640))
        out[f"gradient_{i}"] = (ramp[..., None] * rng.uniform(0.3, 1, 3)).astype(np.uint8)
    yy, xx = np.mgrid[0:480, 0:640]
    for i in range(6):
        k = 8 * (i + 1)
        pattern = ((yy // k + xx // k) % 2) * 255 if i < 3 else (xx // k % 2) * 200
        out[f"pattern_{i}"] = np.repeat(pattern[..., None], 3, axis=2).astype(np.uint8)
    for i in range(10):
        img = np.full((480, 640, 3), rng.integers(0, 256, 3), np.uint8)
        for _ in range(20):
            colour = tuple(int(v) for v in rng.integers(0, 256, 3))
            x, y = int(rng.integers(0, 640)), int(rng.integers(0, 480))
            if rng.random() < 0.5:
                cv2.rectangle(img, (x, y), (x + int(rng.integers(10, 200)),
                                            y + int(rng.integers(10, 200))), colour, -1)
            else:
                cv2.circle(img, (x, y), int(rng.integers(5, 80)), colour, -1)
        out[f"shapes_{i}"] = img
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args(argv)
    (args.out / "queries").mkdir(parents=True, exist_ok=True)
    with (args.dataset / "panoramas.csv").open(newline="") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        fields = reader.fieldnames
    for row in rows:  # relative to the dataset folder -> relative to OUT
        path = (args.dataset / row["file"]).resolve()
        row["file"] = os.path.relpath(path, args.out.resolve())
    with (args.out / "panoramas.csv").open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    if (args.dataset / "dataset.json").exists():
        shutil.copy(args.dataset / "dataset.json", args.out / "dataset.json")
    lat = max(-89.0, min(float(r["lat"]) for r in rows) - 10.0)  # far from every panorama
    with (args.out / "queries.csv").open("w", newline="") as fh:
        fh.write("file,lat,lon,heading_deg,fov_deg\n")
        for name, img in blank_images(args.seed).items():
            cv2.imwrite(str(args.out / "queries" / f"{name}.jpg"), img)
            fh.write(f"queries/{name}.jpg,{lat:.4f},0.0,,\n")
    print(f"wrote {args.out / 'queries.csv'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
