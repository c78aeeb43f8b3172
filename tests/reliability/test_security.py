"""Security: API keys (required, constant-time, never logged), upload limits, streamed
uploads, and the container files (non-root user, healthcheck, no secrets)."""

from __future__ import annotations

import hmac
import logging
import re
import secrets
import shlex
from pathlib import Path

import httpx
import pytest
import yaml

from tests.support import REPO_ROOT, multipart_body, open_client, settings_env
from tests.support.images import pano_jpeg, photo_jpeg
from tests.support.processes import ServerProcess

WRITE_KEY = "pk-write-3f9a1c7e5b2d4f60a8e1"
QUERY_KEY = "pk-query-c0ffee5eed1234abcd99"


def _upload(client, headers=None, seed: int = 1):
    return client.post(
        "/panoramas",
        files={"image": ("p.jpg", pano_jpeg(seed=seed), "image/jpeg")},
        data={"lat": "47.0", "lon": "8.0"},
        headers=headers or {},
    )


def _query(client, headers=None):
    return client.post("/query", files={"image": ("q.jpg", photo_jpeg(), "image/jpeg")},
                       headers=headers or {})


# --- API keys ---------------------------------------------------------------------------------


@pytest.fixture
def keyed_client(make_settings):
    settings = make_settings(api_key=WRITE_KEY, query_api_key=QUERY_KEY)
    with open_client(settings) as client:
        yield client


def test_write_endpoints_need_the_key(keyed_client) -> None:
    from tests.support import assert_error

    client = keyed_client
    detail = assert_error(_upload(client), 401)
    assert "X-API-Key" in detail
    assert_error(_upload(client, {"X-API-Key": "wrong"}), 403)
    assert_error(_upload(client, {"X-API-Key": WRITE_KEY + "x"}), 403)
    assert_error(_upload(client, {"X-API-Key": QUERY_KEY}), 403)  # the query key cannot write
    assert_error(client.delete("/panoramas/1"), 401)
    assert_error(client.delete("/panoramas/1", headers={"X-API-Key": "nope"}), 403)
    assert client.get("/panoramas").json()["total"] == 0

    created = _upload(client, {"X-API-Key": WRITE_KEY})
    assert created.status_code == 202, created.text
    pid = created.json()["id"]
    # Reads stay open.
    assert client.get(f"/panoramas/{pid}").status_code == 200
    assert client.get("/panoramas").status_code == 200
    assert client.get("/healthz").status_code == 200
    assert client.delete(f"/panoramas/{pid}", headers={"X-API-Key": WRITE_KEY}).status_code == 204


def test_query_key_when_configured(keyed_client) -> None:
    from tests.support import assert_error

    client = keyed_client
    assert_error(_query(client), 401)
    assert_error(_query(client, {"X-API-Key": "guess"}), 403)
    assert _query(client, {"X-API-Key": QUERY_KEY}).status_code == 200
    assert _query(client, {"X-API-Key": WRITE_KEY}).status_code == 200  # writers may query


def test_no_key_configured_means_open_and_a_warning(make_settings, caplog) -> None:
    caplog.set_level(logging.WARNING)
    with open_client(make_settings()) as client:
        assert _upload(client).status_code == 202
        assert _query(client).status_code == 200
    assert any("PANOLOC_API_KEY" in r.getMessage() for r in caplog.records)


def test_an_empty_api_key_leaves_writes_open_with_a_warning(make_settings, caplog) -> None:
    """``PANOLOC_API_KEY=`` used to require a key nobody could send while /readyz said ok."""
    caplog.set_level(logging.WARNING)
    with open_client(make_settings(api_key="", query_api_key="")) as client:
        assert client.get("/readyz").status_code == 200
        assert _upload(client).status_code == 202
        assert _query(client).status_code == 200
    messages = [r.getMessage() for r in caplog.records]
    assert any("PANOLOC_API_KEY is set but empty" in m for m in messages), messages


def test_security_headers_on_the_page_and_the_api(client) -> None:
    for path in ("/", "/panoramas", "/docs"):
        r = client.get(path)
        assert r.headers["X-Content-Type-Options"] == "nosniff"
        assert r.headers["X-Frame-Options"] == "DENY"
        assert "frame-ancestors 'none'" in r.headers["Content-Security-Policy"]
    assert "access-control-allow-origin" not in client.get(
        "/panoramas", headers={"Origin": "https://attacker.example"}).headers


def test_keys_are_compared_in_constant_time(keyed_client, monkeypatch) -> None:
    """The check must go through compare_digest (hmac or secrets), never ``==``."""
    calls: list[tuple] = []
    original = hmac.compare_digest

    def spy(a, b):
        calls.append((a, b))
        return original(a, b)

    import app.api.deps as deps

    monkeypatch.setattr(hmac, "compare_digest", spy)
    monkeypatch.setattr(secrets, "compare_digest", spy)
    for name in ("compare_digest",):
        if hasattr(deps, name):
            monkeypatch.setattr(deps, name, spy)
    response = _upload(keyed_client, {"X-API-Key": "wrong-key-of-some-length"})
    assert response.status_code == 403
    assert calls, "the API key was not compared with compare_digest"
    ok = _upload(keyed_client, {"X-API-Key": WRITE_KEY})
    assert ok.status_code == 202
    # And the source has no plain equality on key values.
    source = Path(deps.__file__).read_text()
    assert not re.search(r"(x_api_key|sent)\s*[!=]=\s*", source), "plain == on an API key"


def test_keys_are_never_logged_nor_echoed(make_settings, caplog) -> None:
    caplog.set_level(logging.DEBUG)
    settings = make_settings(api_key=WRITE_KEY, query_api_key=QUERY_KEY, log_level="DEBUG")
    texts = []
    with open_client(settings) as client:
        for headers in ({"X-API-Key": WRITE_KEY}, {"X-API-Key": "wrong-" + WRITE_KEY[:10]}, {}):
            texts.append(_upload(client, headers, seed=3).text)
            texts.append(_query(client, headers).text)
        for path in ("/readyz", "/metrics", "/openapi.json", "/healthz"):
            texts.append(client.get(path).text)
    texts.append(repr(settings))
    texts.append(str(settings.model_dump()))
    logged = "\n".join(r.getMessage() + " " + str(r.args) for r in caplog.records)
    assert caplog.records, "nothing was logged at all: the check would be empty"
    for secret in (WRITE_KEY, QUERY_KEY, WRITE_KEY[:10]):
        assert secret not in logged, f"an API key appears in the log: {secret}"
        assert all(secret not in t for t in texts), f"an API key is echoed: {secret}"


# --- uploads are streamed to disk -------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_large_upload_is_streamed_not_held_twice(data_dir: Path, tmp_path: Path) -> None:
    """A 30 MB body sent in 64 KiB chunks to a real server: its peak RSS grows by well under
    2x the body (held twice would be >= 60 MB), and the file lands on disk whole."""
    body_mb = 30
    image = pano_jpeg(seed=9)
    padding = b"\x00" * (body_mb * 1024 * 1024 - len(image))  # ignored after the JPEG EOI
    body, content_type = multipart_body({"lat": "47.0", "lon": "8.0"}, "image", "big.jpg",
                                        image + padding)

    def chunks():
        view = memoryview(body)
        for start in range(0, len(view), 64 * 1024):
            yield bytes(view[start:start + 64 * 1024])

    env = settings_env(data_dir)
    with ServerProcess(env, log_path=tmp_path / "server.log") as server:
        server.wait_ready()
        # Warm the upload path once with a small file, so imports are not counted.
        with httpx.Client(base_url=server.base_url, timeout=60) as client:
            warm = client.post("/panoramas", files={"image": ("w.jpg", pano_jpeg(seed=10))},
                               data={"lat": "1", "lon": "1"})
            assert warm.status_code == 202, warm.text
            rss_before_kib = server.rss_kib()
            hwm_before_kib = server.peak_rss_kib()
            response = client.post("/panoramas", content=chunks(),
                                   headers={"Content-Type": content_type})
            assert response.status_code == 202, response.text
            hwm_after_kib = server.peak_rss_kib()
    growth_mb = (hwm_after_kib - max(rss_before_kib, 0)) / 1024
    stored = list((data_dir / "images").rglob(f"{response.json()['sha256']}.jpg"))
    assert len(stored) == 1 and stored[0].stat().st_size == len(image) + len(padding)
    print(f"30 MB streamed upload: server peak RSS grew by {growth_mb:.1f} MB")
    assert growth_mb < 1.5 * body_mb, (
        f"peak RSS grew by {growth_mb:.1f} MB for a {body_mb} MB upload "
        f"(RSS before {rss_before_kib / 1024:.0f} MB, peak before {hwm_before_kib / 1024:.0f} MB, "
        f"peak after {hwm_after_kib / 1024:.0f} MB)"
    )


def test_upload_service_stages_in_chunks_under_data_dir() -> None:
    """The staging code copies in bounded chunks into data_dir/tmp (read(n) with n fixed)."""
    import inspect

    from app.services import uploads

    source = inspect.getsource(uploads.stage_upload)
    assert "uploads_tmp_dir" in source
    assert re.search(r"await read\(\s*CHUNK_BYTES\s*\)", source)
    assert 0 < uploads.CHUNK_BYTES <= 8 * 1024 * 1024


# --- the container files ------------------------------------------------------------------------

_SECRET_NAME = re.compile(r"(PASSWORD|SECRET|TOKEN|API_KEY|PRIVATE|CREDENTIAL)", re.I)
_INTERPOLATION = re.compile(r"^\$\{[A-Z0-9_]+(:?-)?\}$")


def _dockerfile_instructions() -> list[tuple[str, str]]:
    text = (REPO_ROOT / "Dockerfile").read_text()
    text = re.sub(r"\\\n", " ", text)  # join continuation lines
    out = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        keyword, _, rest = line.partition(" ")
        out.append((keyword.upper(), rest.strip()))
    return out


def test_dockerfile_runs_as_non_root_with_healthcheck() -> None:
    instructions = _dockerfile_instructions()
    keywords = [k for k, _ in instructions]
    assert instructions[0][0] == "FROM" and "python:3.11-slim" in instructions[0][1]
    users = [v for k, v in instructions if k == "USER"]
    assert users, "no USER instruction: the container would run as root"
    final_user = users[-1].split(":")[0]
    assert final_user not in ("root", "0"), final_user
    # The last USER comes after every RUN (nothing runs as root at the end), before CMD.
    last_user = max(i for i, k in enumerate(keywords) if k == "USER")
    assert all(i < last_user for i, k in enumerate(keywords) if k == "RUN")
    assert keywords.index("CMD") > last_user
    # That user exists and owns the data volume.
    runs = " ".join(v for k, v in instructions if k == "RUN")
    assert re.search(rf"useradd\b.*\b{final_user}\b", runs)
    assert re.search(rf"chown\s+\S*{final_user}\S*\s+/data", runs)
    assert any(k == "VOLUME" and "/data" in v for k, v in instructions)
    assert any(k == "ENV" and "PANOLOC_DATA_DIR=/data" in v for k, v in instructions)
    health = [v for k, v in instructions if k == "HEALTHCHECK"]
    assert health and "/healthz" in health[0] and "urllib" in health[0]
    cmd = [v for k, v in instructions if k == "CMD"][-1]
    assert "panoloc" in cmd and "serve" in cmd and "0.0.0.0" in cmd and "8000" in cmd
    # The torch pin of pyproject is the one installed (a CPU build).
    pin = re.search(r'"torch==([0-9.]+)"', (REPO_ROOT / "pyproject.toml").read_text()).group(1)
    assert f"torch=={pin}" in runs


def test_dockerfile_has_no_secrets() -> None:
    for keyword, value in _dockerfile_instructions():
        if keyword in ("ENV", "ARG", "LABEL"):
            for token in shlex.split(value):
                name, _, val = token.partition("=")
                if _SECRET_NAME.search(name):
                    assert val == "", f"{keyword} {name} carries a value in the Dockerfile"
    ignored = (REPO_ROOT / ".dockerignore").read_text().split()
    assert ".env" in ignored and ".git" in ignored and "data/" in ignored


def _compose() -> dict:
    return yaml.safe_load((REPO_ROOT / "docker-compose.yml").read_text())


def _env_items(service: dict) -> list[tuple[str, str]]:
    env = service.get("environment") or {}
    if isinstance(env, list):
        return [tuple(item.split("=", 1)) if "=" in item else (item, "") for item in env]
    return [(k, "" if v is None else str(v)) for k, v in env.items()]


def test_compose_services_and_shared_volume() -> None:
    compose = _compose()
    services = compose["services"]
    assert {"api", "worker", "postgres"} <= set(services)
    api, worker, postgres = services["api"], services["worker"], services["postgres"]
    assert "serve" in " ".join(api["command"]) and "0.0.0.0" in " ".join(api["command"])
    assert " ".join(worker["command"]) == "panoloc worker"
    for service in (api, worker):
        volumes = service["volumes"]
        assert any(v.split(":")[1] == "/data" for v in volumes)
        assert dict(_env_items(service)).get("PANOLOC_DATA_DIR") == "/data"
        assert "profiles" not in service
    assert {v.split(":")[0] for v in api["volumes"]} == {v.split(":")[0] for v in worker["volumes"]}
    volume_name = api["volumes"][0].split(":")[0]
    assert volume_name in compose["volumes"], "the shared volume must be a named volume"
    assert postgres["profiles"] == ["postgres"] and postgres["image"].startswith("postgres:16")
    # The API is published on loopback only by default.
    assert all(str(p).startswith("127.0.0.1:") for p in api.get("ports", []))
    # The worker does not serve HTTP: the image's healthcheck is turned off for it.
    assert worker.get("healthcheck", {}).get("disable") is True


def test_compose_has_no_secrets() -> None:
    compose = _compose()
    for name, service in compose["services"].items():
        for key, value in _env_items(service):
            if _SECRET_NAME.search(key) or key == "DATABASE_URL":
                assert value == "" or _INTERPOLATION.match(value), (
                    f"{name}.{key} = {value!r}: secrets must come from the environment or .env"
                )
            assert not re.search(r"://[^/\s:@]+:[^@\s$]+@", value), f"{name}.{key} has a password"
    text = (REPO_ROOT / "docker-compose.yml").read_text()
    assert not re.search(r"(?i)password[ \t]*[:=][ \t]*[\"']?[A-Za-z0-9]{6,}", text.replace(
        "${POSTGRES_PASSWORD:-}", "")), "a literal password in docker-compose.yml"
    tracked_env = REPO_ROOT / ".env"
    assert ".env" in (REPO_ROOT / ".gitignore").read_text().split()
    if tracked_env.exists():  # a developer's local file is fine, but never in git
        import subprocess

        out = subprocess.run(["git", "ls-files", ".env"], cwd=REPO_ROOT, capture_output=True,
                             text=True)
        assert out.stdout.strip() == ""
