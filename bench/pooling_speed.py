"""How long one panorama's window pooling takes, and that it does not grow with window width.

    OMP_NUM_THREADS=1 python bench/pooling_speed.py [--channels 1280] [--rows 10] [--cols 32]

Prints, per pooling: the time for all windows of widths 4, 16 and 28 cells (stride 1, wrap),
a naive per-window loop for comparison, one panorama's full ``compute_windows`` (3 FOVs), and
the spatial re-scoring of one query map against one band.
"""

from __future__ import annotations

import argparse
import time
from functools import partial

import numpy as np

from app.vision.pooling import create_pooling
from app.vision.ranking.rerank import spatial_scores
from app.vision.sliding import window_starts
from app.vision.windows import WindowConfig, compute_windows


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1000)


def _naive(pool, band, width):
    W = band.shape[2]
    for s in window_starts(W, width, 1, True):
        pool.pool_map(band[:, :, (s + np.arange(width)) % W])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--channels", type=int, default=1280)
    parser.add_argument("--rows", type=int, default=10)
    parser.add_argument("--cols", type=int, default=32)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    band = np.maximum(rng.normal(size=(args.channels, args.rows, args.cols)), 0).astype(np.float32)
    print(f"band {args.channels} x {args.rows} x {args.cols}, stride 1, wrap, median of {args.repeats}")
    for name in ("gem", "mac", "rmac"):
        pool = create_pooling(name)
        line = [f"{name:5s}"]
        for width in (4, 16, 28):
            ms = _median_ms(partial(pool.pool_windows, band, width, 1, True), args.repeats)
            line.append(f"w={width:2d}: {ms:6.2f} ms")
        naive_ms = _median_ms(partial(_naive, pool, band, 16), max(3, args.repeats // 5))
        line.append(f"| naive loop w=16: {naive_ms:7.2f} ms")
        config = WindowConfig(fovs_deg=(60, 90, 120))
        map_h = args.rows * 16 // 10
        top = (map_h - args.rows) // 2
        ms = _median_ms(partial(compute_windows, band, top, map_h, pool, config), args.repeats)
        n = len(compute_windows(band, top, map_h, pool, config))
        line.append(f"| compute_windows 3 FOVs ({n} windows): {ms:6.2f} ms")
        print("  ".join(line))

    query = rng.normal(size=(args.channels, 7, 8)).astype(np.float32)
    map_h = args.rows * 16 // 10
    ms = _median_ms(lambda: spatial_scores(query, band, (map_h - args.rows) // 2, map_h), args.repeats)
    print(f"spatial_scores, query {args.channels} x 7 x 8 vs the band: {ms:.2f} ms per panorama")


if __name__ == "__main__":
    main()
