"""Helpers shared by the tests (the conftest files hold only fixtures).

This module: settings on a temporary data directory with the tiny test backbone, the test
databases, queued and seeded panoramas, an in-process worker step, an in-process client and
its requests. `tests.support.images`: synthetic images, good, odd and malicious.
`tests.support.processes`: real servers and workers (threads, subprocesses).
`tests.support.slow_worker`: a worker that pauses mid-job, for the kill tests.
"""

from __future__ import annotations

import contextlib
import functools
import os
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
from sqlalchemy import Engine, create_engine, text
from sqlalchemy.engine import make_url

from app.core.config import Settings

REPO_ROOT = Path(__file__).resolve().parents[2]

#: Test panoramas are ``2 * PANO_HEIGHT_PX x PANO_HEIGHT_PX``; the model resizes to it too.
PANO_HEIGHT_PX = 128

#: The tiny fake backbone on small panoramas: every test's model (fast, no weights).
TINY_MODEL = {"backbone": "tiny-test", "pano_height_px": PANO_HEIGHT_PX}


# --- settings --------------------------------------------------------------------------------

#: Database, storage and worker tests: fast polling, a generous SQLite lock wait.
TEST_SETTINGS = {**TINY_MODEL, "worker_poll_s": 0.05, "sqlite_busy_timeout_ms": 10_000}

#: API tests: also a fast index refresh and a default query FOV.
API_SETTINGS = {**TINY_MODEL, "index_refresh_s": 0.2, "worker_poll_s": 0.05,
                "default_query_fov_deg": 90.0}


def make_test_settings(data_dir: Path, database_url: str | None = None, **overrides) -> Settings:
    return Settings(data_dir=data_dir, database_url=database_url, **{**TEST_SETTINGS, **overrides})


def make_api_settings(data_dir: Path, **overrides) -> Settings:
    """The API tests' settings; no ``.env`` file is read."""
    return Settings(_env_file=None, **{"data_dir": data_dir, **API_SETTINGS, **overrides})


def settings_kwargs(data_dir: Path, **overrides) -> dict:
    """The small, fast configuration every reliability test starts from (as keywords)."""
    base = dict(
        data_dir=data_dir,
        database_url=None,
        **TINY_MODEL,
        backbone_weights=None,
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


#: Environment for child processes: one thread each (the CI machine has two cores).
CHILD_ENV_BASE = {
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "PYTHONUNBUFFERED": "1",
}


def settings_env(data_dir: Path, **overrides) -> dict[str, str]:
    """The `settings_kwargs` configuration as ``PANOLOC_*`` environment variables, for
    subprocesses."""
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


# --- databases and panoramas ------------------------------------------------------------------

POSTGRES_URL = os.environ.get(
    "PANOLOC_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)


@functools.cache
def postgres_unreachable_reason() -> str | None:
    """None when the test PostgreSQL answers, else why not (shown in the skip)."""
    try:
        engine = create_engine(POSTGRES_URL, connect_args={"connect_timeout": 3})
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        engine.dispose()
        return None
    except Exception as exc:  # driver missing, refused, auth: all mean "cannot test here"
        return f"PostgreSQL at {make_url(POSTGRES_URL).render_as_string()} not reachable: {exc}"


@contextlib.contextmanager
def postgres_schema_url() -> Iterator[str]:
    """The URL of a fresh, empty schema of the test PostgreSQL (``search_path`` set in the URL,
    so subprocesses given it use that schema too), dropped on exit. The caller has checked
    `postgres_unreachable_reason`."""
    schema = f"t_{uuid.uuid4().hex[:16]}"
    admin = create_engine(POSTGRES_URL)
    with admin.begin() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    url = make_url(POSTGRES_URL).update_query_dict({"options": f"-csearch_path={schema}"})
    try:
        yield url.render_as_string(hide_password=False)
    finally:
        with admin.begin() as conn:
            conn.execute(text(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE'))
        admin.dispose()


def insert_panorama(settings: Settings, engine: Engine, image: bytes, lat: float = 0.0,
                    lon: float = 0.0, ext: str = "png", width_px: int = 128,
                    height_px: int = 64) -> int:
    """Store ``image`` and queue it as the upload endpoint does; returns the panorama id."""
    from app.core.db import session_scope
    from app.models import Panorama, PanoramaStatus
    from app.storage import ImageStore

    sha256, relative = ImageStore(settings.data_dir).save_stream(image, ext)
    with session_scope(engine) as session:
        row = Panorama(
            sha256=sha256, status=PanoramaStatus.QUEUED.value, lat=lat, lon=lon,
            image_path=relative, image_format=ext, width_px=width_px, height_px=height_px,
        )
        session.add(row)
        session.flush()
        return row.id


def seed_synthetic_panoramas(settings, n: int, seed: int = 0, lat0: float = 47.0,
                             spacing_deg: float = 0.001, local_features=None) -> list[int]:
    """``n`` READY panoramas whose descriptors are synthetic: one panorama really extracted
    by the settings' model, then per panorama its windows and band perturbed with noise
    (re-normalised), written with `DescriptorStore` and recorded in the DB with the model's
    fingerprint, as the worker would. Returns their ids. All share one stored image.
    ``local_features`` (a sequence of `PanoramaLocalFeatures`): stored with them, panorama
    ``i`` gets item ``i % len``; None: none are stored."""
    import dataclasses
    import hashlib

    from app.core.db import get_engine, run_migrations, session_scope
    from app.models import Panorama, PanoramaStatus
    from app.services.model import VisionModel
    from app.storage import DescriptorStore, ImageStore
    from app.vision.imageio import decode_image
    from app.vision.windows import WindowSet
    from tests.support.images import pano_jpeg

    engine = get_engine(settings)
    run_migrations(settings, engine)
    model = VisionModel.from_settings(settings)
    template_bytes = pano_jpeg(seed=seed + 12345)
    _, image_rel = ImageStore(settings.data_dir).save_stream(template_bytes, "jpg")
    template = model.extract_panorama(decode_image(template_bytes, 1 << 26).rgb)
    store = DescriptorStore(settings.data_dir)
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
        local = local_features[(pid - ids[0]) % len(local_features)] if local_features else None
        rel = store.save(pid, features, model.fingerprint, local)
        assert rel == store.relative_path(pid)
    with session_scope(engine) as session:
        for row in session.query(Panorama).filter(Panorama.id.in_(ids)):
            row.descriptor_path = store.relative_path(row.id)
    return ids


def run_worker_until_idle(settings, max_jobs: int = 50, **worker_kwargs) -> int:
    """Process queued panoramas in this process until none is left (at most ``max_jobs``);
    returns how many were done. ``worker_kwargs`` go to `Worker` (engine, model, worker_id)."""
    from workers.ingest import Worker

    worker = Worker(settings, **worker_kwargs)
    done = 0
    while done < max_jobs and worker.run_once():
        done += 1
    return done


# --- the API in-process: client, requests, answers ------------------------------------------


def open_client(settings, with_worker: bool = False):
    """A TestClient around ``create_app(settings)``; use as a context manager (lifespan)."""
    from fastapi.testclient import TestClient

    from app.main import create_app

    return TestClient(create_app(settings, with_worker=with_worker), raise_server_exceptions=False)


def upload(client, rgb_or_bytes, *, filename: str = "pano.jpg",
           content_type: str = "image/jpeg", headers=None, **fields):
    """``POST /panoramas`` of an RGB array (sent as JPEG) or encoded bytes, at 47 N 8 E unless
    ``fields`` say otherwise (a field passed as None is left out)."""
    from tests.support.images import encode

    data = rgb_or_bytes if isinstance(rgb_or_bytes, bytes) else encode(rgb_or_bytes)
    form = {"lat": 47.0, "lon": 8.0, **fields}
    form = {k: str(v) for k, v in form.items() if v is not None}
    return client.post("/panoramas", data=form, files={"image": (filename, data, content_type)},
                       headers=headers or {})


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
         f'filename="{filename}"\r\nContent-Type: {content_type}\r\n\r\n').encode()
    )
    parts.append(data)
    parts.append(f"\r\n--{boundary}--\r\n".encode())
    return b"".join(parts), f"multipart/form-data; boundary={boundary}"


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


def wait_for(predicate: Callable[[], bool], timeout_s: float, interval_s: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return predicate()
