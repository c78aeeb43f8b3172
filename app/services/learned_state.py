"""The database's learned whitening on disk and in use (issue 19; learned from the pairs of
`app.services.learned`).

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
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.common.clock import utc_now_iso
from app.core.files import atomic_write
from app.exceptions import StorageError
from app.vision.learned_whitening import LearnedWhitening
from app.vision.ranking.confidence import Calibration, calibration_from_dict

logger = logging.getLogger(__name__)

#: Modes of ``learned_whitening``: ``auto`` = used when the self-evaluation's decision says
#: so; ``on`` = the latest fit used whatever the decision (for experiments); ``off`` = never.
MODES = ("auto", "on", "off")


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
                             updated_at=utc_now_iso(),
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
