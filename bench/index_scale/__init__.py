"""The parts of ``bench/index_scale.py`` (the entry point: its flags and what it measures are
in its docstring), one job per module:

- `data`: the real descriptors and queries (extracted once, cached) and the synthetic
  panoramas made from them for size;
- `truth`: the query sets, the streamed exact ground truth (cached), what counts as right;
- `compact`: the compact index built over the synthetic database (its window store real,
  reused or regenerated from the recipe);
- `timing`: search, fine stage, snapshot restart and exact-index timings;
- `ranking`: the service's ranking after the search, over real and synthetic candidates;
- `diagnostics`: why the compact list differs from the exact one;
- `experiments`: one database size, the (nprobe, candidates) sweep, the band experiment;
- `report`: the markdown tables of docs/index-scale.md.
"""

import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

#: What the service asks the index for: max(top_n * 3, rerank_k) with top_n = 5.
SERVICE_TOP_N = 15
