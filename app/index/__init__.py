"""The search index over the window descriptors of every ready panorama."""

from app.index.store import PanoramaIndex

__all__ = ["PanoramaIndex"]
