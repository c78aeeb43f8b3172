"""The database's learned whitening (issue 19): pairs mined from neighbouring captures, the
fit, its files, and the switch that only the self-evaluation's evidence turns on.

What is learned: `app.vision.whitening.LearnedWhitening` ("Lw") from window pairs of two
NEIGHBOURING ready panoramas (GPS within ``learned_radius_m``; with ``learned_pairs =
cross-date`` only two captures of other dates): per window FOV, the windows that are each
other's nearest neighbours (`app.vision.whitening.matching_window_pairs`). At most
``learned_max_panorama_pairs`` panorama pairs (a seeded sample, the nearest kept first) are
read, so a fit costs bounded time at any database size; the mean and rotation are learned from
the windows of the panoramas read plus up to ``SAMPLE_PANORAMAS`` others. The fit is in the
index's search space (the windows the ranking compares), applied in the ranking's window
stage with ``learned_weight`` (`app.vision.ranking.localize`); the index itself stays as it is.

Files, under ``<data_dir>/learned/``: ``fit-<id>.npz`` (a fit and its provenance: pairs,
panoramas, date) and ``state.json`` (which fit is in use, if any, the decision that put it
there, with its numbers and date, and the confidence calibrated on the same
self-evaluation), each written atomically, the fit before the state that
names it. The previous fit stays in use until a new one wins (`LearnedStore.commit`).

`LearnedHolder` is what queries read: one reference swapped whole (``current()``), reloaded
when ``state.json`` changes, so a query ranks with the old fit or the new one, never a mix.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import os
import threading
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.core.files import atomic_write
from app.common.geo import neighbours_within
from app.exceptions import StorageError
from app.vision.ranking.confidence import Calibration, calibration_from_dict
from app.vision.whitening import FitStatistics, LearnedWhitening, matching_window_pairs
from app.vision.windows import WindowSet

logger = logging.getLogger(__name__)

#: Panoramas (beyond those of the pairs) whose windows teach the fit its mean and rotation.
SAMPLE_PANORAMAS = 200
#: At most this many windows of them (a seeded subsample above it).
SAMPLE_WINDOWS_MAX = 20_000
#: Modes of ``learned_whitening``: ``auto`` = used when the self-evaluation's decision says
#: so; ``on`` = the latest fit used whatever the decision (for experiments); ``off`` = never.
MODES = ("auto", "on", "off")
PAIR_KINDS = ("all", "cross-date")


@dataclass(frozen=True)
class PanoramaPosition:
    """What pair mining needs of a ready panorama."""

    id: int
    lat: float
    lon: float
    captured_at: dt.date | None = None


def neighbour_panorama_pairs(points: Sequence[PanoramaPosition], radius_m: float,
                             pair_kind: str = "all") -> list[tuple[int, int, float]]:
    """Every unordered pair of panoramas within ``radius_m`` ``(id_a, id_b, distance_m)``,
    nearest first; ``cross-date``: only pairs whose ``captured_at`` are two known, different
    dates."""
    if pair_kind not in PAIR_KINDS:
        raise ValueError(f"pair kind must be one of {PAIR_KINDS}, got {pair_kind!r}")
    near = neighbours_within([p.lat for p in points], [p.lon for p in points], radius_m)
    pairs = []
    for i, p in enumerate(points):
        for j, d in near[i]:
            if j <= i:
                continue
            q = points[j]
            if pair_kind == "cross-date" and (p.captured_at is None or q.captured_at is None
                                              or p.captured_at == q.captured_at):
                continue
            pairs.append((p.id, q.id, float(d)))
    pairs.sort(key=lambda t: (t[2], t[0], t[1]))
    return pairs


@dataclass
class PairSet:
    """Mined training data: the differences of matching window pairs (``diffs[k]`` = a window
    of panorama ``owner_a[k]`` minus its match in ``owner_b[k]``, float32), the ``sample``
    windows (of ``sample_owner``) for the mean and rotation, and their sums (`stats`), so a
    fit without some panoramas subtracts only theirs."""

    diffs: np.ndarray
    owner_a: np.ndarray
    owner_b: np.ndarray
    sample: np.ndarray
    sample_owner: np.ndarray
    n_panorama_pairs: int
    settings: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.stats = FitStatistics.of(self.sample, self.diffs)

    @property
    def n_pairs(self) -> int:
        return len(self.diffs)

    @property
    def panoramas(self) -> set[int]:
        return {int(x) for x in np.concatenate([self.owner_a, self.owner_b])}

    def fit(self, shrinkage: float, dim: int | None, min_pairs: int,
            without: frozenset[int] = frozenset()) -> LearnedWhitening | None:
        """The fit of these pairs, ``without`` panoramas' pairs and windows (a held-out
        panorama must not shape the fit it is evaluated on); None with fewer than
        ``min_pairs`` pairs left."""
        gone = list(without)
        pairs_out = np.isin(self.owner_a, gone) | np.isin(self.owner_b, gone)
        rows_out = np.isin(self.sample_owner, gone)
        stats = self.stats
        if pairs_out.any() or rows_out.any():
            stats = stats.minus(FitStatistics.of(self.sample[rows_out], self.diffs[pairs_out]))
        if stats.n_pairs < max(min_pairs, 1) or stats.n_windows < 2:
            return None
        left = self.panoramas - set(without)
        provenance = {"n_panorama_pairs_read": self.n_panorama_pairs,
                      "n_panoramas_paired": len(left),
                      "fitted_at": _now_iso(), **self.settings}
        if without:
            provenance["left_out"] = sorted(int(x) for x in without)
        return LearnedWhitening.from_statistics(stats, shrinkage, dim, provenance)


def mine_pairs(points: Sequence[PanoramaPosition], load_windows: Callable[[int], WindowSet | None],
               radius_m: float, pair_kind: str = "all", max_panorama_pairs: int = 2000,
               seed: int = 0) -> PairSet | None:
    """Mine `PairSet` from the ready panoramas ``points``; ``load_windows(id)`` gives a
    panorama's windows in the search space (None: gone; a cache in front of the store is
    the caller's: each panorama is asked for once per pair it is in). None when no two are
    neighbours. Memory: the pair differences (float32) and at most ``SAMPLE_WINDOWS_MAX``
    sample windows, never the panoramas' windows all at once."""
    pairs = neighbour_panorama_pairs(points, radius_m, pair_kind)
    if not pairs:
        return None
    rng = np.random.default_rng(seed)
    if len(pairs) > max_panorama_pairs:
        chosen = np.sort(rng.choice(len(pairs), max_panorama_pairs, replace=False))
        pairs = [pairs[k] for k in chosen]
    paired = {pid for a, b, _ in pairs for pid in (a, b)}
    others = [p.id for p in points if p.id not in paired]
    extra = [others[int(k)] for k in rng.permutation(len(others))[:SAMPLE_PANORAMAS]]
    # Each sampled panorama gives at most this many windows (a seeded choice) to the sample.
    per_panorama = max(1, SAMPLE_WINDOWS_MAX // max(len(paired) + len(extra), 1))
    sample, sample_owner, sampled = [], [], set()

    def windows(pid: int) -> WindowSet | None:
        ws = load_windows(pid)
        if ws is not None and len(ws) and pid not in sampled:
            sampled.add(pid)
            rows = ws.descriptors
            if len(rows) > per_panorama:
                rows = rows[np.sort(rng.choice(len(rows), per_panorama, replace=False))]
            sample.append(np.asarray(rows, dtype=np.float32))
            sample_owner.append(np.full(len(rows), pid))
        return ws

    diffs, owner_a, owner_b = [], [], []
    for id_a, id_b, _ in pairs:
        wa, wb = windows(id_a), windows(id_b)
        if wa is None or wb is None:
            continue
        xa, xb = matching_window_pairs(wa, wb)
        diffs.append((xa - xb).astype(np.float32))
        owner_a.append(np.full(len(xa), id_a))
        owner_b.append(np.full(len(xb), id_b))
    for pid in extra:
        windows(pid)
    if not diffs or not sample:
        return None
    return PairSet(np.concatenate(diffs), np.concatenate(owner_a), np.concatenate(owner_b),
                   np.concatenate(sample), np.concatenate(sample_owner), len(pairs),
                   {"radius_m": float(radius_m), "pairs": pair_kind})


# --- files and the switch ----------------------------------------------------------------------


@dataclass(frozen=True)
class LearnedState:
    """``state.json``: the fit in use (``active_fit``, None = today's ranking), the latest fit
    learned (``latest_fit``), the decision about it and when, and the number of ready
    panoramas when it was learned (the re-learning threshold counts from there)."""

    active_fit: str | None = None
    latest_fit: str | None = None
    decision: dict[str, Any] | None = None
    n_ready_at_fit: int = 0
    updated_at: str | None = None
    #: The confidence calibrated on this database's self-evaluation
    #: (`app.vision.ranking.confidence.calibration_to_dict`), None = the built-in one.
    calibration: dict[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


class LearnedStore:
    """The files of ``<data_dir>/learned/`` (see the module docstring)."""

    def __init__(self, data_dir: str | Path):
        self.dir = Path(data_dir) / "learned"
        self.state_path = self.dir / "state.json"

    def fit_path(self, fit_id: str) -> Path:
        if not fit_id.replace("-", "").isalnum():
            raise ValueError(f"not a fit id: {fit_id!r}")
        return self.dir / f"fit-{fit_id}.npz"

    def state(self) -> LearnedState:
        """The state (the empty state when none was written; `StorageError` when unreadable)."""
        try:
            raw = json.loads(self.state_path.read_text())
        except FileNotFoundError:
            return LearnedState()
        except (OSError, ValueError) as exc:
            raise StorageError(f"cannot read the learned whitening's state: {exc}") from exc
        return LearnedState(**{k: raw.get(k) for k in LearnedState.__dataclass_fields__
                               if k in raw})

    def save_fit(self, fit: LearnedWhitening) -> str:
        """Write a new fit file -> its id (not in use until `commit` names it)."""
        fit_id = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%S%f")
        path = self.fit_path(fit_id)
        try:
            with atomic_write(path) as f:
                np.savez(f, **fit.to_arrays())
        except OSError as exc:
            raise StorageError(f"cannot write the learned whitening: {exc}",
                               transient=True) from exc
        return fit_id

    def load_fit(self, fit_id: str) -> LearnedWhitening:
        path = self.fit_path(fit_id)
        try:
            with np.load(path, allow_pickle=False) as arrays:
                return LearnedWhitening.from_arrays(arrays)
        except (OSError, ValueError, KeyError) as exc:
            raise StorageError(f"cannot read the learned whitening fit {fit_id}: {exc}") from exc

    def commit(self, new_fit: str | None, decision: dict[str, Any], use_new: bool,
               n_ready: int, calibration: dict[str, Any] | None = None) -> LearnedState:
        """Record a decision about ``new_fit``: it becomes the fit in use when ``use_new``;
        else the fit in use stays (today's ranking if none). Old fit files but the two named
        are removed."""
        old = self.state()
        state = LearnedState(active_fit=new_fit if use_new else old.active_fit,
                             latest_fit=new_fit, decision=decision, n_ready_at_fit=n_ready,
                             updated_at=_now_iso(),
                             calibration=calibration if calibration is not None
                             else old.calibration)
        try:
            with atomic_write(self.state_path) as f:
                f.write(json.dumps(state.to_json(), indent=2, sort_keys=True).encode())
        except OSError as exc:
            raise StorageError(f"cannot write the learned whitening's state: {exc}",
                               transient=True) from exc
        keep = {f"fit-{x}.npz" for x in (state.active_fit, state.latest_fit) if x}
        for path in self.dir.glob("fit-*.npz"):
            if path.name not in keep:
                path.unlink(missing_ok=True)
        return state


class LearnedHolder:
    """The fit queries rank with (``current()``), reloaded by `refresh` when ``state.json``
    changed. ``mode``: ``auto`` (the decision's fit), ``on`` (the latest fit), ``off``."""

    def __init__(self, store: LearnedStore, mode: str = "auto"):
        if mode not in MODES:
            raise ValueError(f"learned whitening mode must be one of {MODES}, got {mode!r}")
        self.store, self.mode = store, mode
        self._lock = threading.Lock()
        self._loaded: tuple[float | None, LearnedState, LearnedWhitening | None,
                            Calibration | None] = (None, LearnedState(), None, None)

    def current(self) -> LearnedWhitening | None:
        """The fit in use now (None: today's ranking)."""
        return self._loaded[2]

    def calibration(self) -> Calibration | None:
        """The confidence calibrated on this database (None: the built-in one)."""
        return self._loaded[3]

    @property
    def state(self) -> LearnedState:
        return self._loaded[1]

    def refresh(self) -> bool:
        """Reload when ``state.json`` changed since the last load -> whether it changed. A
        state or fit that cannot be read leaves the previous one in use (logged)."""
        try:
            mtime: float | None = os.stat(self.store.state_path).st_mtime_ns
        except FileNotFoundError:
            mtime = None
        except OSError as exc:
            logger.warning("learned whitening state unreadable, keeping the current: %s", exc)
            return False
        with self._lock:
            if mtime == self._loaded[0]:
                return False
            try:
                state = self.store.state()
                fit_id = {"auto": state.active_fit, "on": state.latest_fit}.get(self.mode)
                fit = self.store.load_fit(fit_id) if fit_id else None
                calibration = (calibration_from_dict(state.calibration)
                               if state.calibration else None)
            except ValueError as exc:
                logger.warning("learned calibration not reloaded, keeping the current: %s", exc)
                return False
            except StorageError as exc:
                logger.warning("learned whitening not reloaded, keeping the current: %s",
                               exc.message)
                return False
            self._loaded = (mtime, state, fit, calibration)
        logger.info("learned whitening: %s (mode %s)",
                    f"fit {fit_id} in use" if fit is not None else "none in use", self.mode)
        return True

    def status(self) -> dict[str, Any]:
        """For `/readyz` and `/stats/accuracy`: the mode, the fit in use and the decision."""
        state, fit = self.state, self.current()
        decision = state.decision or {}
        calibration = self.calibration()
        return {"mode": self.mode, "in_use": fit is not None,
                "confidence_calibration": None if calibration is None else calibration.source,
                "fit": state.active_fit if self.mode == "auto" else state.latest_fit,
                "provenance": None if fit is None else fit.provenance,
                "decision": decision.get("reason"), "decided_at": decision.get("decided_at")}


def _now_iso() -> str:
    return dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
