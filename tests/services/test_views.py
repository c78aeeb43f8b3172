"""`app.services.views`: the panorama width a view is rendered from, and the cache of
downscaled panoramas (bounded in bytes, one decode per key however many ask, the budget)."""

from __future__ import annotations

import io
import threading
import time

import numpy as np
import pytest
from PIL import Image

from app.exceptions import OverloadedError
from app.services.admission import MemoryBudget
from app.services.views import VIEW_PANO_WIDTHS_PX, PanoramaCache, view_pano_width_px


def test_a_view_is_rendered_from_the_width_it_needs_not_the_largest():
    # 640 px at 90°: 640/2 px per radian at the centre -> 2011 px over 360° -> 2048.
    assert view_pano_width_px(640, 90.0, 8192) == 2048
    assert view_pano_width_px(2048, 90.0, 8192) == 4096  # needs 6434: capped
    assert view_pano_width_px(160, 60.0, 8192) == 1024  # 871 px needed
    assert view_pano_width_px(2048, 90.0, 1000) == 1000  # never beyond the panorama
    assert all(view_pano_width_px(w, f, 8192) in VIEW_PANO_WIDTHS_PX
               for w in (16, 300, 999, 2048) for f in (10.0, 75.0, 170.0))


class _Store:
    """An image store of in-memory PNGs that counts (and can slow down) its reads."""

    def __init__(self, images: dict[str, bytes], delay_s: float = 0.0):
        self.images, self.delay_s, self.reads = images, delay_s, 0
        self._lock = threading.Lock()

    def read_bytes(self, path: str) -> bytes:
        with self._lock:
            self.reads += 1
        time.sleep(self.delay_s)
        return self.images[path]


def _png(width: int, seed: int) -> bytes:
    rgb = np.random.default_rng(seed).integers(0, 256, (width // 2, width, 3), dtype=np.uint8)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG")
    return buf.getvalue()


def test_many_clients_asking_for_one_cold_panorama_decode_it_once():
    store = _Store({"a.png": _png(256, 1)}, delay_s=0.2)
    cache = PanoramaCache(store)
    results = []
    threads = [threading.Thread(target=lambda: results.append(cache.get("a.png", 128)))
               for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert store.reads == 1 and len(results) == 8
    assert all(r is results[0] for r in results) and results[0].shape == (64, 128, 3)


def test_the_cache_is_bounded_in_bytes_least_recently_used_first():
    store = _Store({f"{i}.png": _png(256, i) for i in range(4)})
    entry_bytes = 64 * 128 * 3
    cache = PanoramaCache(store, max_bytes=2 * entry_bytes)
    for i in range(3):
        cache.get(f"{i}.png", 128)
    assert len(cache) == 2 and cache.nbytes == 2 * entry_bytes
    cache.get("1.png", 128)
    assert store.reads == 3  # still cached
    cache.get("0.png", 128)  # was dropped: read again
    assert store.reads == 4
    cache.drop("0.png")
    assert cache.nbytes == entry_bytes
    big = PanoramaCache(store, max_bytes=entry_bytes - 1)
    assert big.get("3.png", 128).shape == (64, 128, 3) and len(big) == 0  # served, not kept


def test_a_cold_decode_reserves_its_bytes_from_the_budget():
    store = _Store({"a.png": _png(256, 2)})
    budget = MemoryBudget(1 << 20)
    cache = PanoramaCache(store)
    with budget.reserve(1 << 20, "query"):
        with pytest.raises(OverloadedError, match="PANOLOC_MEMORY_BUDGET_MB"):
            cache.get("a.png", 128, budget)
    assert budget.in_flight_bytes == 0
    assert cache.get("a.png", 128, budget).shape == (64, 128, 3)
    with budget.reserve(1 << 20, "query"):  # a hit needs nothing
        assert cache.get("a.png", 128, budget).shape == (64, 128, 3)


def test_render_slots_let_n_views_in_the_next_wait_and_the_rest_get_a_503():
    from app.services.views import RenderSlots

    slots = RenderSlots(1, wait_s=0.05)
    with slots.slot():
        with pytest.raises(OverloadedError, match="this one waited"):
            with slots.slot():
                pass
    with slots.slot():  # freed
        pass
    slots = RenderSlots(1, wait_s=5.0, max_waiting=1)
    entered = []
    with slots.slot():
        waiter = threading.Thread(target=lambda: entered.append(slots.slot().__enter__()))
        waiter.start()
        deadline = time.monotonic() + 5
        while slots.waiting == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert slots.waiting == 1
        started = time.monotonic()
        with pytest.raises(OverloadedError, match="1 waiting"):  # at once, no wait
            with slots.slot():
                pass
        assert time.monotonic() - started < 1.0
    waiter.join(timeout=5)
    assert entered == [None] and slots.waiting == 0
