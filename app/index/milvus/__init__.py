"""The Milvus backend (milvus-lite or a server): `backend` (`MilvusBackend`, `MilvusKind`),
`client` (the only code that calls pymilvus), `rows` (the row layout), `snapshot` (the manifest
entry checked against the collection). It imports no FAISS code."""
