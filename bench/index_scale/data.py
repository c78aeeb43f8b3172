"""Data of bench/index_scale.py: REAL window descriptors and query descriptors of the shared
panoramas (extracted once with the default model and cached), and synthetic panoramas made
from them for size.

Real data (`extract`): every panorama of ``../shared/data/cc0-panoramas`` (49, the sanity set)
and ``../shared/data/cc0-series`` (18, the cross-capture set) through
``VisionModel.from_settings(Settings())`` (the service's default model and windows: 144
windows x 320 dims), saved as the service's own descriptor files (`DescriptorStore`), plus
their local features (SIFT, what geometric verification reads) and their manifest positions,
plus ``n_per_pano`` queries per panorama rendered by `app.eval.make_queries` (random yaw,
pitch, FOV 60-100 deg, photometric change, JPEG) and described twice, with their local
features: at their FOV (known FOV, source "request") and at the default 90 deg (unknown FOV,
source "default"). Cached in ``bench/results/cache/index_scale/`` (gitignored).

Synthetic panoramas (`SyntheticPanoramas`): panorama ``i`` >= n_real is real panorama
``base(i)`` — one of the 44 cc0-panoramas that are not copies of a cc0-series member, so a
cross-capture query never meets a copy of the member it was rendered from (left out of the
database by its protocol) — turned by a random yaw (its windows circularly shifted by ``shift(i)`` columns
within each FOV, its band rolled by as many columns: exactly what turning the camera does to
the sliding windows), plus Gaussian noise of ``sigma`` times the per-dimension spread of the
real windows, then L2-renormalised. Every window (real ones too) is then quantised as a
format-2 descriptor file holds it (`app.storage.quantize.quantize_windows`: int8 codes times one
scale per window), the values the service's indices hold exactly (the compact one's window
store as int8); recipe r2 kept the float32 windows. The noise comes from a fixed pool of
``n_noise`` noise blocks (one block = every window of one panorama), block ``noise(i)``: so a panorama's
windows are a pure function of ``i`` (the fine stage and the exact baseline regenerate the
same ones) and cost one add and one normalisation to make (a million panoramas take minutes,
not the hour fresh Gaussian noise would). (base, shift, noise) is distinct for every ``i``.
"""

from __future__ import annotations

import json
import pickle
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO / ".." / "shared" / "data"
CACHE = REPO / "bench" / "results" / "cache" / "index_scale"
sys.path.insert(0, str(REPO))

from app.storage.quantize import dequantize_windows, quantize_windows  # noqa: E402

#: Version of the synthetic recipe (in the names of cached ground truths).
RECIPE = "r3"
#: Version of the cached real data (v2: local features, positions).
REAL_VERSION = "v2"


def twin_names() -> tuple[str, ...]:
    """The cc0-panoramas that copy a cc0-series member (same source asset: the cross-capture
    protocol's rule, `app.eval.cross_capture.asset_id`): left out of the cross-capture
    answers, as that protocol leaves them out of its database."""
    from app.eval.cross_capture import load_distractors, load_series

    members = load_series(SHARED / "cc0-series")
    assets = {m.asset_id for m in members} | {m.member.lower() for m in members}
    return tuple(sorted(d.record.name for d in load_distractors(SHARED / "cc0-panoramas")
                        if d.asset_id in assets))


TWINS = twin_names()


@dataclass
class RealQuery:
    pano: int  # index of the panorama it was rendered from
    fov_deg: float
    known: object  # QueryFeatures at its own FOV (source "request")
    unknown: object  # QueryFeatures at the default FOV (source "default")


@dataclass
class RealData:
    names: list[str]  # file names, cc0-panoramas first
    series: list[str | None]  # cc0-series: series name; cc0-panoramas: None
    windows: np.ndarray  # (n_real, n_windows, dim) float32, L2-normalised
    fov_deg: np.ndarray  # (n_windows,) FOV of each window (the same for every panorama)
    descriptors_dir: Path  # the service's descriptor files, <i>.npz (i = index in names)
    queries: list[RealQuery]
    lat: np.ndarray  # (n_real,) WGS84 degrees, from the manifests
    lon: np.ndarray


def extract(n_per_pano: int = 4, cache: Path = CACHE) -> RealData:
    """The real panoramas and queries, from the cache when there (else ~10 min here)."""
    path = cache / f"real_{REAL_VERSION}_q{n_per_pano}.pkl"
    if path.is_file():
        try:
            with open(path, "rb") as fh:
                return pickle.load(fh)
        except (ModuleNotFoundError, AttributeError) as exc:
            # A pickle names the modules of its classes: one written before a class moved
            # (this module, the vision core's features) cannot be read back. Extract again.
            print(f"  {path}: written by an older layout of the code ({exc}); extracting again",
                  flush=True)
    import cv2

    from app.core.config import Settings
    from app.eval.dataset import load_manifest
    from app.eval.make_queries import QueryRenderConfig, read_rgb, render_queries_for_panorama
    from app.services.model import VisionModel
    from app.storage import DescriptorStore
    from app.vision.panorama import resize_panorama

    settings = Settings(data_dir=cache / "data")
    model = VisionModel.from_settings(settings)
    store = DescriptorStore(settings.data_dir)
    records = load_manifest(SHARED / "cc0-panoramas") + load_manifest(SHARED / "cc0-series")
    series_of = {}
    import csv

    with open(SHARED / "cc0-series" / "manifest.csv") as fh:
        for row in csv.DictReader(fh):
            series_of[Path(row["file"]).name] = row["series"]
    config = QueryRenderConfig(n_per_pano=n_per_pano, seed=12)
    windows, queries = [], []
    fov_deg = None
    t0 = time.perf_counter()
    for i, rec in enumerate(records):
        rgb = read_rgb(rec.path)
        feats = model.extract_panorama(resize_panorama(rgb, model.pano_config.height_px))
        store.save(i, feats, model.fingerprint, model.extract_panorama_local(rgb))
        windows.append(feats.windows.descriptors.astype(np.float32))
        if fov_deg is None:
            fov_deg = feats.windows.fov_deg.astype(np.float32)
        assert np.array_equal(fov_deg, feats.windows.fov_deg.astype(np.float32))
        for rendered, jpeg in render_queries_for_panorama(rgb, rec, i, config):
            view = cv2.cvtColor(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR),
                                cv2.COLOR_BGR2RGB)
            # With local features (the service's defaults verify geometrically).
            known = model.describe_query(view, rendered.fov_deg, "request", with_local=True)
            unknown = model.describe_query(view, settings.default_query_fov_deg, "default",
                                           with_local=True)
            queries.append(RealQuery(i, rendered.fov_deg, known, unknown))
        print(f"  {i + 1}/{len(records)} {rec.name} {time.perf_counter() - t0:.0f} s", flush=True)
    data = RealData(
        names=[r.name for r in records],
        series=[series_of.get(r.name) for r in records],
        windows=np.stack(windows), fov_deg=fov_deg,
        descriptors_dir=settings.descriptors_dir, queries=queries,
        lat=np.array([r.lat for r in records]), lon=np.array([r.lon for r in records]),
    )
    cache.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as fh:
        pickle.dump(data, fh)
    (cache / "README.txt").write_text(json.dumps({
        "what": "bench/index_scale/data.py: real window + query descriptors, default model",
        "fingerprint_hash": model.fingerprint_hash, "n_panoramas": len(records),
        "n_queries": len(queries)}, indent=1))
    return data


class SyntheticPanoramas:
    """Panorama ``i`` of a database of ``n`` (the first ``n_real`` are the real ones); see the
    module docstring for how the others are made."""

    def __init__(self, real: RealData, n: int, sigma: float, n_noise: int = 512, seed: int = 0):
        self.real = real
        self.n = n
        self.n_real = len(real.windows)
        self.sigma = sigma
        self.fov_deg = real.fov_deg
        n_win, dim = real.windows.shape[1:]
        self.n_windows, self.dim = n_win, dim
        rng = np.random.default_rng(seed)
        bases = np.array([i for i, (name, series) in enumerate(zip(real.names, real.series))
                          if series is None and name not in TWINS])
        spread = real.windows.reshape(-1, dim).std(axis=0)  # per dimension
        self.noise = (rng.standard_normal((n_noise, n_win, dim), dtype=np.float32)
                      * (sigma * spread).astype(np.float32))
        # Window blocks per FOV (the windows of one FOV are consecutive, one per column).
        self.blocks = [np.flatnonzero(self.fov_deg == f) for f in np.unique(self.fov_deg)]
        n_cols = min(len(b) for b in self.blocks)
        n_syn = max(0, n - self.n_real)
        # A distinct (base, shift, noise) triple for every synthetic panorama.
        combos = rng.choice(len(bases) * n_cols * n_noise, size=n_syn, replace=False)
        self.base = np.concatenate([np.arange(self.n_real), bases[combos // (n_cols * n_noise)]])
        self.shift = np.concatenate([np.zeros(self.n_real, int), (combos // n_noise) % n_cols])
        self.noise_of = np.concatenate([np.zeros(self.n_real, int), combos % n_noise])
        # The column permutation of each shift, per FOV block.
        self._perm = np.stack([np.concatenate([np.roll(b, -s) for b in self.blocks])
                               for s in range(n_cols)])

    def windows(self, ids: np.ndarray, block: int = 32) -> np.ndarray:
        """``(len(ids), n_windows, dim)`` float32 L2-normalised windows of panoramas ``ids``,
        as a descriptor file gives them back (int8 codes times a scale). Made ``block``
        panoramas at a time, so the temporaries stay in the cache: 1000 panoramas in one go
        took 1.9 s here, in blocks of 32 0.2 s (the same values)."""
        ids = np.asarray(ids)
        out = np.empty((len(ids), self.n_windows, self.dim), np.float32)
        for lo in range(0, len(ids), block):
            part = ids[lo:lo + block]
            x = self.real.windows[self.base[part][:, None], self._perm[self.shift[part]]]
            syn = part >= self.n_real
            if syn.any():
                x[syn] += self.noise[self.noise_of[part[syn]]]
                x[syn] /= np.linalg.norm(x[syn], axis=2, keepdims=True)
            out[lo:lo + block] = dequantize_windows(
                *quantize_windows(x.reshape(-1, self.dim))).reshape(x.shape)
        return out

    def chunks(self, chunk: int = 2000):
        """``(ids, windows)`` over the whole database, ``chunk`` panoramas at a time."""
        for lo in range(0, self.n, chunk):
            ids = np.arange(lo, min(self.n, lo + chunk))
            yield ids, self.windows(ids)


if __name__ == "__main__":
    # Through the package, so the cache pickles `index_scale.data.RealData`, not `__main__.`.
    sys.path.insert(0, str(REPO / "bench"))
    from index_scale import data as data_module

    data = data_module.extract()
    print(len(data.names), "panoramas", data.windows.shape, len(data.queries), "queries")
