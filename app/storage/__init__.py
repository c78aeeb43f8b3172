"""Files in the data directory: content-addressed original images (`images.ImageStore`) and
per-panorama descriptor files (`descriptors.DescriptorStore`, with the `DescriptorCache` in
front of it for the ranking). Every write goes through ``<data_dir>/tmp`` and lands with a
rename, so a reader never sees a half-written file; an ``OSError`` becomes a `StorageError`.

Callers import the stores from here (``from app.storage import DescriptorStore``) and give
them the data directory, not the settings: ``DescriptorStore(settings.data_dir)``.
"""

from app.storage.descriptor_cache import DescriptorCache
from app.storage.descriptors import DescriptorStore, StoredDescriptors
from app.storage.images import ImageStore

__all__ = ["DescriptorCache", "DescriptorStore", "ImageStore", "StoredDescriptors"]
