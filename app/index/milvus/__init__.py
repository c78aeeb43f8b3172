"""The Milvus backend (milvus-lite or a server): `backend` (`MilvusBackend`: one collection row
per window), `kind` (`MilvusKind`: the build, and the snapshot entry checked against the
collection), `client` (the only code that calls pymilvus), `rows` (the row layout, write
batches, the GPS prior's box). It imports no FAISS code."""
