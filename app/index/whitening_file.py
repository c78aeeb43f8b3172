"""The PCA-whitening's file beside the index snapshot (``whitening.npz``): written atomically,
read back checked. The transform itself is `app.vision.whitening.PCAWhitening` (pure); its
arrays (`to_arrays` / `from_arrays`) are what the file holds."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.core.files import atomic_write
from app.exceptions import StorageError
from app.vision.whitening import PCAWhitening


def save_whitening(whitening: PCAWhitening, path: str | Path) -> Path:
    """Write an ``.npz`` atomically (`app.core.files.atomic_write`: a temporary file in the
    same folder, then rename); ``StorageError`` when it cannot be written."""
    path = Path(path)
    try:
        with atomic_write(path) as f:
            np.savez(f, **whitening.to_arrays())
    except OSError as exc:
        raise StorageError(f"cannot write whitening file {str(path)!r}: {exc}") from exc
    return path


def load_whitening(path: str | Path) -> PCAWhitening:
    """Read a file written by `save_whitening`; ``ValueError`` when it is not one,
    ``FileNotFoundError`` when there is none."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as arrays:
            return PCAWhitening.from_arrays(arrays)
    except FileNotFoundError:
        raise
    except (OSError, ValueError, KeyError) as exc:
        raise ValueError(f"{str(path)!r} is not a whitening file: {exc}") from exc
