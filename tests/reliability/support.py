"""Helpers of the reliability tests: settings on a temporary data directory with the
tiny test backbone, an in-process client, a worker step, image factories (good, odd and
malicious uploads), and a real server in a subprocess on 127.0.0.1.

Everything is small on purpose (panoramas 256 x 128, the `tiny-test` backbone): these tests
are about the service's behaviour, not about the model.
"""

from __future__ import annotations

import io
import os
import signal
import socket
import struct
import subprocess
import sys
import time
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PIL import Image

REPO_ROOT = Path(__file__).resolve().parents[2]

#: Environment for child processes: one thread each (the CI machine has two cores).
CHILD_ENV_BASE = {
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "PYTHONUNBUFFERED": "1",
}

PANO_HEIGHT_PX = 128


# --- settings, app, worker -------------------------------------------------------------------


def settings_kwargs(data_dir: Path, **overrides) -> dict:
    """The small, fast configuration every reliability test starts from."""
    base = dict(
        data_dir=data_dir,
        database_url=None,
        backbone="tiny-test",
        backbone_weights=None,
        pano_height_px=PANO_HEIGHT_PX,
        window_fovs_deg=[60.0, 90.0],
        heading_verify=False,
        spatial_rescoring=False,
        worker_poll_s=0.05,
        index_refresh_s=0.2,
        worker_lease_s=30.0,
        api_key=None,
        query_api_key=None,
    )
    base.update(overrides)
    return base


def settings_env(data_dir: Path, **overrides) -> dict[str, str]:
    """The same configuration as ``PANOLOC_*`` environment variables, for subprocesses."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PANOLOC_")}
    env.pop("DATABASE_URL", None)
    env.update(CHILD_ENV_BASE)
    values = settings_kwargs(data_dir, **overrides)
    for key, value in values.items():
        if value is None:
            continue
        if isinstance(value, bool):
            text = "true" if value else "false"
        elif isinstance(value, list):
            text = "[" + ",".join(str(v) for v in value) + "]"
        else:
            text = str(value)
        env[f"PANOLOC_{key.upper()}"] = text
    return env


def open_client(settings, with_worker: bool = False):
    """A TestClient around ``create_app(settings)``; use as a context manager (lifespan)."""
    from fastapi.testclient import TestClient

    from app.main import create_app

    return TestClient(create_app(settings, with_worker=with_worker), raise_server_exceptions=False)


def run_worker_until_idle(settings, max_jobs: int = 50) -> int:
    """Process queued panoramas in this process until none is left; returns jobs done."""
    from workers.ingest import Worker

    worker = Worker(settings)
    done = 0
    while done < max_jobs and worker.run_once():
        done += 1
    return done


def assert_error(response, status_code: int) -> str:
    """The response has this status and a readable ``detail`` string; returns the detail."""
    assert response.status_code == status_code, (
        f"expected {status_code}, got {response.status_code}: {response.text[:500]}"
    )
    body = response.json()
    detail = body.get("detail")
    assert isinstance(detail, str), f"detail should be a readable string, got {body!r}"
    assert len(detail) >= 8 and "Traceback" not in detail, detail
    return detail


# --- images ------------------------------------------------------------------------------------


def textured_rgb(width: int, height: int, seed: int = 0) -> np.ndarray:
    """Smooth random texture (so CNN features are not constant), ``H x W x 3`` uint8."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, size=(max(2, height // 8), max(2, width // 8), 3), dtype=np.uint8)
    img = Image.fromarray(coarse).resize((width, height), Image.BILINEAR)
    arr = np.asarray(img, dtype=np.int16)
    arr = arr + rng.integers(-12, 13, size=arr.shape, dtype=np.int16)
    return np.clip(arr, 0, 255).astype(np.uint8)


def encode(img: Image.Image, fmt: str, **kwargs) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format=fmt, **kwargs)
    return buf.getvalue()


def pano_jpeg(seed: int = 0, width: int = 2 * PANO_HEIGHT_PX, height: int = PANO_HEIGHT_PX,
              **kwargs) -> bytes:
    return encode(Image.fromarray(textured_rgb(width, height, seed)), "JPEG", quality=90, **kwargs)


def photo_jpeg(seed: int = 100, width: int = 160, height: int = 120, **kwargs) -> bytes:
    return encode(Image.fromarray(textured_rgb(width, height, seed)), "JPEG", quality=90, **kwargs)


def image_in_mode(mode: str, width: int, height: int, seed: int = 0) -> tuple[bytes, str]:
    """An image stored in an unusual mode -> (bytes, file suffix)."""
    rgb = Image.fromarray(textured_rgb(width, height, seed))
    if mode == "CMYK":
        return encode(rgb.convert("CMYK"), "JPEG", quality=90), ".jpg"
    if mode == "L":
        return encode(rgb.convert("L"), "PNG"), ".png"
    if mode == "I;16":
        grey = np.asarray(rgb.convert("L"), dtype=np.uint16) * 257
        return png_from_rows(grey, bit_depth=16, color_type=0), ".png"
    if mode == "RGB16":
        # 16 bits per channel RGB PNG: PIL cannot write it; build it by hand.
        arr = np.asarray(rgb, dtype=np.uint16) * 257
        return png_from_rows(arr, bit_depth=16, color_type=2), ".png"
    if mode == "RGBA":
        rgba = rgb.convert("RGBA")
        rgba.putalpha(Image.fromarray(np.full((height, width), 128, dtype=np.uint8)))
        return encode(rgba, "PNG"), ".png"
    if mode == "LA":
        return encode(rgb.convert("LA"), "PNG"), ".png"
    if mode == "P":
        return encode(rgb.convert("P", palette=Image.ADAPTIVE), "PNG"), ".png"
    if mode == "WEBP-RGBA":
        return encode(rgb.convert("RGBA"), "WEBP", quality=80), ".webp"
    raise ValueError(f"unknown mode {mode!r}")


def _png_chunk(kind: bytes, payload: bytes) -> bytes:
    return (struct.pack(">I", len(payload)) + kind + payload
            + struct.pack(">I", zlib.crc32(kind + payload) & 0xFFFFFFFF))


def png_from_rows(arr: np.ndarray, bit_depth: int, color_type: int) -> bytes:
    """A PNG from an ``H x W [x C]`` array (big-endian samples), filter 0 on every row."""
    height, width = arr.shape[:2]
    raw = arr.astype(">u2" if bit_depth == 16 else "u1").reshape(height, -1).tobytes()
    row_len = len(raw) // height
    rows = b"".join(b"\x00" + raw[i * row_len:(i + 1) * row_len] for i in range(height))
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, color_type, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr)
            + _png_chunk(b"IDAT", zlib.compress(rows)) + _png_chunk(b"IEND", b""))


def png_bomb_header(width: int = 40_000, height: int = 20_000) -> bytes:
    """A tiny PNG whose header claims ``width x height`` RGB pixels (a decompression bomb:
    its IDAT is a few rows of a zlib stream that would inflate to gigabytes)."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    row = b"\x00" + b"\x00" * (3 * width)
    idat = zlib.compress(row * 4, 9)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat)
            + _png_chunk(b"IEND", b""))


def jpeg_with_orientation(rgb: np.ndarray, orientation: int) -> bytes:
    img = Image.fromarray(rgb)
    exif = Image.Exif()
    exif[0x0112] = orientation
    return encode(img, "JPEG", quality=92, exif=exif.tobytes())


def multipart_body(fields: dict[str, str], file_field: str, filename: str, data: bytes,
                   content_type: str = "image/jpeg") -> tuple[bytes, str]:
    """A multipart/form-data body built by hand -> (body, content-type header)."""
    boundary = "panoloc-test-boundary-7d1f0a"
    parts = []
    for name, value in fields.items():
        parts.append(
            f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}\r\n'
            .encode()
        )
    parts.append(
        (f'--{boundary}\r\nContent-Disposition: form-data; name="{file_field}"; '
         f'filename="{filename}"\r\nContent-Type: {content_type}\r\n\r\n').encode("utf-8")
    )
    parts.append(data)
    parts.append(f"\r\n--{boundary}--\r\n".encode())
    return b"".join(parts), f"multipart/form-data; boundary={boundary}"


# --- a real server in a subprocess --------------------------------------------------------------


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class ServerProcess:
    """``panoloc serve`` on 127.0.0.1:<free port> in a subprocess, stopped on exit."""

    def __init__(self, env: dict[str, str], with_worker: bool = False, log_path: Path | None = None,
                 cwd: Path | None = None):
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        # The console script of the package (installed next to this interpreter).
        script = Path(sys.executable).with_name("panoloc")
        cmd = [str(script), "serve", "--host", "127.0.0.1", "--port", str(self.port)]
        if with_worker:
            cmd.append("--with-worker")
        self.log_path = log_path
        self._log = open(log_path, "wb") if log_path else subprocess.DEVNULL
        # Not the repository root: a developer's `.env` there must not leak into the test.
        cwd = cwd or Path(env["PANOLOC_DATA_DIR"]).parent
        self.proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=self._log,
                                     stderr=subprocess.STDOUT)

    def wait_ready(self, timeout_s: float = 60.0) -> None:
        import httpx

        deadline = time.monotonic() + timeout_s
        last = None
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}: {self.log_tail()}")
            try:
                response = httpx.get(self.base_url + "/readyz", timeout=2.0)
                if response.status_code == 200:
                    return
                last = response.text
            except httpx.HTTPError as exc:
                last = repr(exc)
            time.sleep(0.25)
        raise TimeoutError(f"server not ready after {timeout_s}s: {last}; {self.log_tail()}")

    def log_tail(self, n_chars: int = 3000) -> str:
        if self.log_path and self.log_path.exists():
            return self.log_path.read_text(errors="replace")[-n_chars:]
        return ""

    def peak_rss_kib(self) -> int:
        return _proc_status_kib(self.proc.pid, "VmHWM")

    def rss_kib(self) -> int:
        return _proc_status_kib(self.proc.pid, "VmRSS")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        if self._log is not subprocess.DEVNULL:
            self._log.close()

    def __enter__(self) -> "ServerProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def _proc_status_kib(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise KeyError(field)


def wait_for(predicate: Callable[[], bool], timeout_s: float, interval_s: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return predicate()


# --- a database of synthetic panoramas ----------------------------------------------------------


def seed_synthetic_panoramas(settings, n: int, seed: int = 0, lat0: float = 47.0,
                             spacing_deg: float = 0.001) -> list[int]:
    """``n`` READY panoramas whose descriptors are synthetic: one panorama really extracted
    by the settings' model, then per panorama its windows and band perturbed with noise
    (re-normalised), written with `DescriptorStore` and recorded in the DB with the model's
    fingerprint, as the worker would. Returns their ids. All share one stored image."""
    import dataclasses
    import hashlib

    from app.core.db import get_engine, run_migrations, session_scope
    from app.models import Panorama, PanoramaStatus
    from app.services.model import VisionModel
    from app.storage import DescriptorStore, ImageStore
    from app.vision.imageio import decode_image
    from app.vision.windows import WindowSet

    engine = get_engine(settings)
    run_migrations(settings, engine)
    model = VisionModel.from_settings(settings)
    template_bytes = pano_jpeg(seed=seed + 12345)
    _, image_rel = ImageStore(settings).save_stream(template_bytes, "jpg")
    template = model.extract_panorama(decode_image(template_bytes, 1 << 26).rgb)
    store = DescriptorStore(settings)
    rng = np.random.default_rng(seed)
    side = max(1, int(np.ceil(np.sqrt(n))))
    rows = []
    for i in range(n):
        rows.append(Panorama(
            sha256=hashlib.sha256(f"synthetic-{seed}-{i}".encode()).hexdigest(),
            status=PanoramaStatus.READY.value, attempts=1,
            lat=lat0 + (i // side) * spacing_deg, lon=8.0 + (i % side) * spacing_deg,
            heading_deg=float(rng.uniform(0, 360)), image_path=image_rel, image_format="JPEG",
            width_px=template.width_px, height_px=template.height_px,
            model_fingerprint=model.fingerprint_hash,
        ))
    with session_scope(engine) as session:
        session.add_all(rows)
        session.flush()
        ids = [int(r.id) for r in rows]
    windows = template.windows
    for pid in ids:
        desc = windows.descriptors + rng.normal(0, 0.5, windows.descriptors.shape).astype(np.float32)
        desc /= np.linalg.norm(desc, axis=1, keepdims=True)
        band = template.band * rng.uniform(0.5, 1.5, template.band.shape).astype(np.float32)
        features = dataclasses.replace(
            template, band=band,
            windows=WindowSet(descriptors=desc, yaw_deg=windows.yaw_deg, fov_deg=windows.fov_deg,
                              width_cells=windows.width_cells, start_cell=windows.start_cell),
        )
        rel = store.save(pid, features, model.fingerprint)
        assert rel == store.relative_path(pid)
    with session_scope(engine) as session:
        for row in session.query(Panorama).filter(Panorama.id.in_(ids)):
            row.descriptor_path = store.relative_path(row.id)
    return ids


class WorkerProcess:
    """``python -m workers.ingest`` in a subprocess (its log in ``log_path``)."""

    def __init__(self, env: dict[str, str], log_path: Path, extra_env: dict[str, str] | None = None):
        self.log_path = log_path
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "workers.ingest", "--worker-id", log_path.stem],
            cwd=Path(env["PANOLOC_DATA_DIR"]).parent, env={**env, **(extra_env or {})},
            stdout=self._log, stderr=subprocess.STDOUT,
        )
        self.worker_id = log_path.stem

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        if not self._log.closed:
            self._log.close()
