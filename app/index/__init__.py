from app.index.store import PanoramaIndex

__all__ = ["PanoramaIndex"]
