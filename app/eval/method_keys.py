"""The evaluation's method rows by key, in table order (``panoloc eval run --methods``): apart
from `app.eval.methods`, so that the CLI's parser names them without importing numpy, OpenCV
or the vision core (`panoloc --help` starts in a fraction of a second)."""

#: Row keys, in table order (``--methods``).
METHOD_KEYS = (
    "views4", "views8", "paper-s2", "paper-s3", "wrap", "multi-fov", "whitening", "spatial",
    "heading-verify", "spatial-verify", "geometric", "default", "default-no-geometric",
    "default-no-fusion", "rerank", "learned",
)
