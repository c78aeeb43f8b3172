"""Temporary alias of the old module path for importers on branches merged after this one
(workers/ingest.py, tests/workers/test_ingest.py): import from `app.index` instead, and
delete this file once nothing imports ``app.index.store``."""

from app.index.facade import PanoramaIndex
from app.index.faiss_index import labels_for

__all__ = ["PanoramaIndex", "labels_for"]
