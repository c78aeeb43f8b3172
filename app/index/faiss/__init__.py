"""The FAISS backends: `exact` (one flat or IVF sub-index per window FOV) and `compact` (IVF-PQ
coarse indices, exact re-scoring from the `window_store`'s memory-mapped segments,
`window_segments`, scored by `row_scorer`, built by `compact_build`); `kinds` builds,
snapshots and restores them (`exact_snapshot`, `compact_snapshot`); `common` holds the FAISS
index creation both use."""
