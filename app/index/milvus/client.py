"""The pymilvus side of the Milvus backend (`milvus.backend`): the connection, the collection's
schema and vector index, paged scans, the search call, and the errors. Every call to the engine
goes through `MilvusCollection`, which turns pymilvus's errors into
`IndexBackendUnavailableError` (503: what failed, and what to do).

The collection holds one row per window (`SCHEMA_FIELDS`):

- ``pk`` INT64, primary: ``panorama_id << WINDOW_BITS | window`` (`app.index.backend.labels_for`),
  so writing a panorama again is an idempotent upsert and it is never held twice;
- ``panorama_id`` INT64, ``window`` INT32 (index in the panorama's `WindowSet`), ``n_windows``
  INT32 (the panorama's window count, on every row: a scan of the ``window == 0`` rows lists
  the panoramas held), ``fov_cdeg`` INT32 (the window FOV in hundredths of a degree, the FOV
  key of `app.index.backend.fov_key`: exact in a filter, where a float would not be);
- ``lat``, ``lon`` DOUBLE: the panorama's position when it was indexed (the GPS prior's box);
- ``vector`` FLOAT_VECTOR(dim), inner product (cosine on unit vectors). milvus-lite indexes it
  FLAT (exact); a server with ``Settings.index_milvus_index_type`` (HNSW by default).

pymilvus is imported only here, and only when ``PANOLOC_INDEX_URI`` is set.
"""

from __future__ import annotations

import contextlib
import logging
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.exceptions import ConfigurationError, IndexBackendUnavailableError

logger = logging.getLogger(__name__)
# pymilvus's iterator warns on every scan that milvus-lite and 2.3 servers give it no MVCC
# timestamp and that it uses the client's clock: harmless with Strong consistency.
logging.getLogger("pymilvus.client.iterator.query_iterator").setLevel(logging.ERROR)

#: Milvus's largest ``limit`` of a search and of one query page.
MAX_TOPK = 16384
#: The fields of a row, in schema order (the vector last).
SCHEMA_FIELDS = ("pk", "panorama_id", "window", "n_windows", "fov_cdeg", "lat", "lon", "vector")
_HNSW = {"M": 16, "efConstruction": 200}
_IVF_NLIST = 1024
_TO_DO = ("check that Milvus runs at PANOLOC_INDEX_URI (and PANOLOC_INDEX_TOKEN), or unset "
          "PANOLOC_INDEX_URI to use the in-process FAISS index")
_TO_DO_LITE = ("a milvus-lite file serves one process at a time: stop the other one (the API?), "
               "use a Milvus server for several, or unset PANOLOC_INDEX_URI to use the "
               "in-process FAISS index")


@dataclass(frozen=True)
class MilvusConfig:
    """Where the collection is and how it is indexed and searched (from `Settings`)."""

    uri: str  # a path ending in ``.db`` (milvus-lite) or ``http://host:19530``
    collection: str = "panoloc_windows"
    token: str = ""
    index_type: str = "HNSW"  # on a server; milvus-lite: FLAT
    timeout_s: float = 10.0
    nprobe: int = 16  # IVF_FLAT lists visited per search (``Settings.index_nprobe``)
    #: A GPS prior of up to this many panoramas is pushed as ``panorama_id in [...]``; a larger
    #: one as the lat/lon box of their positions (then the exact id check after the search).
    in_list_max: int = 1000

    @property
    def is_lite(self) -> bool:
        return self.uri.endswith(".db")

    @property
    def vector_index(self) -> str:
        return "FLAT" if self.is_lite else self.index_type


def _pymilvus(config: MilvusConfig):
    try:
        import pymilvus
        if config.is_lite:
            import milvus_lite  # noqa: F401  (pymilvus runs a .db through it)
    except ImportError as exc:
        raise IndexBackendUnavailableError(
            f"index backend unavailable: PANOLOC_INDEX_URI={config.uri} needs the Milvus client "
            f"({exc.name} is not installed): pip install 'panoloc[milvus]', or unset "
            "PANOLOC_INDEX_URI to use the in-process FAISS index"
        ) from exc
    return pymilvus


def supports_group_by(server_version: str) -> bool:
    """Whether a search can return the best hit per panorama (``group_by_field``): Milvus 2.4
    and later, and milvus-lite 3; a 2.3 server ignores the parameter (checked on 2.3.5)."""
    match = re.search(r"(\d+)\.(\d+)", server_version)
    if match is None:
        return False
    major, minor = int(match.group(1)), int(match.group(2))
    return (major, minor) >= (3, 0) if "lite" in server_version.split("-")[0] else (major, minor) >= (2, 4)


class MilvusCollection:
    """One connection to the engine and the panoloc collection on it."""

    def __init__(self, config: MilvusConfig):
        self.config = config
        self._pymilvus = _pymilvus(config)
        if config.is_lite:
            Path(config.uri).expanduser().resolve().parent.mkdir(parents=True, exist_ok=True)
        with self.calls("connecting"):
            self.client = self._pymilvus.MilvusClient(uri=config.uri, token=config.token,
                                                      timeout=config.timeout_s)
            self.server_version = str(self.client.get_server_version())
        self.group_by = supports_group_by(self.server_version)
        self._loaded = False

    @contextlib.contextmanager
    def calls(self, what: str) -> Iterator[None]:
        """Turn pymilvus's errors of the block into `IndexBackendUnavailableError`."""
        try:
            yield
        except self._pymilvus.exceptions.MilvusException as exc:
            raise IndexBackendUnavailableError(
                f"index backend unavailable: {what} (Milvus at {self.config.uri}, collection "
                f"{self.config.collection}) failed: {exc.message}; "
                f"{_TO_DO_LITE if self.config.is_lite else _TO_DO}"
            ) from exc

    # --- the collection ----------------------------------------------------------------------
    def existing_dim(self) -> int | None:
        """The vector dimension of the collection, None when there is none; a collection of
        that name with another schema is a `ConfigurationError`."""
        name = self.config.collection
        with self.calls("describing the collection"):
            if not self.client.has_collection(name):
                return None
            fields = {f["name"]: f for f in self.client.describe_collection(name)["fields"]}
        if tuple(fields) != SCHEMA_FIELDS:
            raise ConfigurationError(
                f"the Milvus collection {name} at {self.config.uri} is not a panoloc window "
                f"collection (fields {sorted(fields)}): set PANOLOC_INDEX_COLLECTION to another name"
            )
        return int(fields["vector"]["params"]["dim"])

    def ensure(self, dim: int) -> None:
        """Make the collection for ``dim``-dim vectors unless it exists with that dimension
        (one of another dimension, made for another model, is dropped), and load it."""
        existing = self.existing_dim()
        if existing is not None and existing != dim:
            logger.warning("Milvus collection %s holds %d-dim vectors, the index %d: recreated",
                           self.config.collection, existing, dim)
            with self.calls("dropping the collection"):
                self.client.drop_collection(self.config.collection)
            existing, self._loaded = None, False
        if existing is None:
            self._create(dim)
        self.load()

    def _create(self, dim: int) -> None:
        DataType = self._pymilvus.DataType
        schema = self.client.create_schema(auto_id=False, enable_dynamic_field=False,
                                           description="panoloc window vectors")
        schema.add_field("pk", DataType.INT64, is_primary=True)
        schema.add_field("panorama_id", DataType.INT64)
        for name in ("window", "n_windows", "fov_cdeg"):
            schema.add_field(name, DataType.INT32)
        schema.add_field("lat", DataType.DOUBLE)
        schema.add_field("lon", DataType.DOUBLE)
        schema.add_field("vector", DataType.FLOAT_VECTOR, dim=dim)
        params = self.client.prepare_index_params()
        kind = self.config.vector_index
        build = _HNSW if kind == "HNSW" else {"nlist": _IVF_NLIST} if kind == "IVF_FLAT" else {}
        params.add_index("vector", index_type=kind, metric_type="IP", params=build)
        with self.calls("creating the collection"):
            self.client.create_collection(self.config.collection, schema=schema,
                                          consistency_level="Strong")
            # Not waited for: the wait asks for a timestamp milvus-lite does not serve (it
            # logs an error); loading the collection next waits for the index anyway.
            self.client.create_index(self.config.collection, params, sync=False)
        logger.info("Milvus collection %s created (%d dims, %s index)", self.config.collection, dim, kind)

    def load(self) -> None:
        """Load the collection for searching (a collection reopened is released)."""
        if not self._loaded:
            with self.calls("loading the collection"):
                self.client.load_collection(self.config.collection)
            self._loaded = True

    # --- rows --------------------------------------------------------------------------------
    def upsert(self, rows: list[dict[str, Any]]) -> None:
        with self.calls("writing windows"):
            self.client.upsert(self.config.collection, rows)

    def delete(self, expr: str) -> None:
        with self.calls("deleting windows"):
            self.client.delete(self.config.collection, filter=expr)

    def count(self, expr: str = "") -> int:
        with self.calls("counting windows"):
            rows = self.client.query(self.config.collection, filter=expr, output_fields=["count(*)"],
                                     consistency_level="Strong")
        return int(rows[0]["count(*)"])

    def query(self, expr: str, fields: list[str]) -> list[dict[str, Any]]:
        """Every row matching ``expr`` (at most `MAX_TOPK`: the caller bounds it)."""
        with self.calls("reading windows"):
            return list(self.client.query(self.config.collection, filter=expr, output_fields=fields,
                                          limit=MAX_TOPK, consistency_level="Strong"))

    def scan(self, expr: str, fields: list[str], batch: int = 4096) -> Iterator[dict[str, Any]]:
        """Every row matching ``expr``, page by page (`query_iterator`)."""
        with self.calls("scanning windows"):
            pages = self.client.query_iterator(self.config.collection, batch_size=batch, filter=expr,
                                               output_fields=fields, consistency_level="Strong")
            try:
                while page := pages.next():
                    yield from page
            finally:
                pages.close()

    def search(self, q: np.ndarray, limit: int, expr: str, group_by: bool) -> list[tuple[int, int, float]]:
        """``(panorama_id, window, score)`` of the best ``limit`` windows for ``q (1, dim)``
        matching ``expr``, best first (with ``group_by``: the best window of each of the best
        ``limit`` panoramas)."""
        params: dict[str, Any] = {"metric_type": "IP", "params": {}}
        if self.config.vector_index == "HNSW":
            params["params"] = {"ef": max(64, limit)}
        elif self.config.vector_index == "IVF_FLAT":
            params["params"] = {"nprobe": self.config.nprobe}
        extra = {"group_by_field": "panorama_id"} if group_by else {}
        with self.calls("searching"):
            found = self.client.search(
                self.config.collection, data=[q[0]], limit=limit, filter=expr, search_params=params,
                output_fields=["panorama_id", "window"], consistency_level="Strong", **extra,
            )
        return [(int(hit["entity"]["panorama_id"]), int(hit["entity"]["window"]), float(hit["distance"]))
                for hit in found[0]]

    def flush(self) -> None:
        """milvus-lite searches rows not yet flushed by rebuilding their index at every search:
        a bulk write is flushed (a server seals its segments itself)."""
        if self.config.is_lite:
            with self.calls("flushing"):
                self.client.flush(self.config.collection)
