"""`DescriptorCache`: a thread-safe LRU of loaded descriptor files in front of a
`app.storage.descriptors.DescriptorStore` (the ranking reads the same candidates' windows
query after query)."""

from __future__ import annotations

import collections
import threading

from app.storage.descriptors import DescriptorStore, StoredDescriptors


class DescriptorCache:
    """A thread-safe LRU of loaded `StoredDescriptors` in front of a `DescriptorStore`: the
    ranking reads the same candidates' windows query after query. Whoever knows that a file
    changed or went away calls `forget` (the index does when it drops a panorama)."""

    def __init__(self, store: DescriptorStore, max_items: int = 512):
        self.store = store
        self.max_items = max_items
        self._lock = threading.Lock()
        self._items: collections.OrderedDict[int, StoredDescriptors] = collections.OrderedDict()

    def load(self, panorama_id: int) -> StoredDescriptors:
        """The stored descriptors of a panorama, from memory when cached (`StorageError` as
        `DescriptorStore.load`)."""
        pid = int(panorama_id)
        with self._lock:
            stored = self._items.get(pid)
            if stored is not None:
                self._items.move_to_end(pid)
                return stored
        stored = self.store.load(pid)  # outside the lock: file reads do not serialise
        with self._lock:
            self._items[pid] = stored
            while len(self._items) > self.max_items:
                self._items.popitem(last=False)
        return stored

    def forget(self, panorama_id: int) -> None:
        with self._lock:
            self._items.pop(int(panorama_id), None)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()
