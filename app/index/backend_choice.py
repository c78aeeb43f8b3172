"""Which backend serves the index, from the settings (``index_mode``) and the database's size.

- ``exact``: the exact FAISS backend (`faiss.kinds.ExactKind`) at every size;
- ``compact``: exact below ``index_compact_min_panoramas``, the compact one
  (`faiss.kinds.CompactKind`) from there on: a rebuild at that size builds it, and an exact
  index that grows to it is converted (`serving.ServingIndex.upgrade_backend_if_due`); a
  compact index is never converted back (a rebuild below the threshold builds exact).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from app.core.config import Settings
from app.exceptions import ConfigurationError
from app.index.backend import BackendKind, BaseKind, IndexBackend
from app.index.faiss.compact import CompactConfig
from app.index.faiss.kinds import CompactKind, ExactKind


@dataclass(frozen=True)
class BackendChoice:
    """``base`` serves below ``upgrade_from`` panoramas, ``upgrade`` (when set) from there."""

    base: BaseKind
    upgrade: BackendKind | None = None
    upgrade_from: int = 0

    @property
    def kinds(self) -> dict[str, BackendKind]:
        """Name -> kind of every backend this choice may serve (whose snapshots load)."""
        return {kind.name: kind for kind in (self.base, self.upgrade) if kind is not None}

    def for_size(self, n_panoramas: int) -> BackendKind:
        """The kind a rebuild of ``n_panoramas`` builds."""
        if self.upgrade is not None and n_panoramas >= self.upgrade_from:
            return self.upgrade
        return self.base

    def upgrade_for(self, backend: IndexBackend) -> BackendKind | None:
        """The kind ``backend`` (serving now) is due to be converted to, or None."""
        if self.upgrade is None or backend.name != self.base.name:
            return None
        return self.upgrade if len(backend.windows) >= self.upgrade_from else None


def compact_config(settings: Settings) -> CompactConfig:
    return CompactConfig(
        factory=settings.index_compact_factory,
        nlist=settings.index_compact_nlist,
        nprobe=settings.index_compact_nprobe,
        window_step=settings.index_compact_window_step,
        candidates=settings.index_compact_candidates,
    )


def milvus_kind(settings: Settings) -> BaseKind:
    """The Milvus kind of ``settings.index_uri``. A server is shared by several processes,
    each of which would fit its own PCA whitening and write vectors in its own space: refused
    with whitening (milvus-lite serves one process)."""
    from app.index.milvus.client import MilvusConfig
    from app.index.milvus.kind import MilvusKind
    from app.index.ready_set import DbCatalog

    config = MilvusConfig(
        uri=settings.index_uri, collection=settings.index_collection,
        token=settings.index_token.get_secret_value() if settings.index_token else "",
        index_type=settings.index_milvus_index_type, timeout_s=settings.index_timeout_s,
        nprobe=settings.index_nprobe,
    )
    if settings.whitening and not config.is_lite:
        raise ConfigurationError(
            "PANOLOC_WHITENING=true cannot be used with a shared Milvus server "
            f"(PANOLOC_INDEX_URI={settings.index_uri}): every process would fit its own whitening "
            "into one collection; set PANOLOC_WHITENING=false, or use a milvus-lite .db file"
        )
    return MilvusKind(config, DbCatalog(settings))


def choose_backends(settings: Settings) -> BackendChoice:
    """The `BackendChoice` of ``settings.index_uri`` (Milvus) or else ``settings.index_mode``."""
    if settings.index_uri:
        return BackendChoice(milvus_kind(settings))
    exact = ExactKind(settings.index_factory, settings.index_nprobe)
    if settings.index_mode == "compact":
        compact = CompactKind(compact_config(settings), Path(settings.index_dir))
        return BackendChoice(exact, compact, settings.index_compact_min_panoramas)
    return BackendChoice(exact)
