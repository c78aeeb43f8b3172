"""``panoloc`` CLI: ingest (resumable, failures reported, exit code, one listing request per
poll with a progress bar, stops at a refused key), query, reindex, worker, --version, the
service URL in --help, against a real server on 127.0.0.1."""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import pytest

from app.cli import build_parser, main
from app.cli_ingest import default_state_path
from app.vision.projection import render_perspective
from tests.support.fixtures import _fresh_engines  # noqa: F401  (autouse fixture)
from tests.support.images import encode, synthetic_panorama

PANO_H = 256


def _write_dataset(directory: Path, n: int = 3, broken: bool = True) -> list[str]:
    directory.mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(n):
        name = f"pano_{i}.jpg"
        (directory / name).write_bytes(encode(synthetic_panorama(100 + i, PANO_H)))
        rows.append({"file": name, "lat": 47.0, "lon": 8.0 + 0.0013 * i, "heading_deg": 10 * i,
                     "place_id": f"P{i}"})
    if broken:
        (directory / "broken.jpg").write_bytes(b"not an image at all")
        rows.append({"file": "broken.jpg", "lat": 47.0, "lon": 9.0, "heading_deg": "",
                     "place_id": "bad"})
        rows.append({"file": "missing.jpg", "lat": 47.0, "lon": 9.1, "heading_deg": "",
                     "place_id": "gone"})
    with open(directory / "manifest.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["file", "lat", "lon", "heading_deg", "place_id"])
        writer.writeheader()
        writer.writerows(rows)
    return [r["file"] for r in rows]


@pytest.fixture
def settings_env(tmp_path, monkeypatch):
    """Environment settings for the commands that read them (reindex, worker)."""
    from app.core.config import get_settings

    monkeypatch.setenv("PANOLOC_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.setenv("PANOLOC_BACKBONE", "tiny-test")
    monkeypatch.setenv("PANOLOC_PANO_HEIGHT_PX", str(PANO_H))
    get_settings.cache_clear()
    yield
    get_settings.cache_clear()


def test_ingest_reports_failures_resumes_and_waits(live_server, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    api = live_server(with_worker=True, pano_height_px=PANO_H)
    data = tmp_path / "set"
    _write_dataset(data)
    argv = ["ingest", str(data), "--manifest", str(data / "manifest.csv"), "--api", api,
            "--no-progress", "--wait", "--wait-timeout", "60"]
    assert main(argv) == 1  # the broken and the missing file
    err = capsys.readouterr().err
    assert "3 uploaded" in err and "2 failed" in err
    assert "FAILED broken.jpg: HTTP 415" in err and "FAILED missing.jpg" in err
    state_path = default_state_path(data, api)
    assert state_path.parent == Path.cwd()  # the data set's folder is never written to
    state = json.loads(state_path.read_text())
    assert sorted(state["files"]) == ["pano_0.jpg", "pano_1.jpg", "pano_2.jpg"]

    # Resumable: a second run skips what was done and re-reports only the failures.
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "0 uploaded" in err and "3 skipped" in err and "2 failed" in err

    # --force re-sends: the service recognises the same images (200, not duplicates).
    clean = tmp_path / "clean"
    _write_dataset(clean, broken=False)
    assert main(["ingest", str(clean), "--api", api, "--no-progress", "--wait"]) == 0
    err = capsys.readouterr().err
    assert "0 uploaded, 3 already in the database" in err

    import httpx

    listing = httpx.get(f"{api}/panoramas", params={"status": "ready"}).json()
    assert listing["total"] == 3
    assert {p["external_id"] for p in listing["items"]} == {"P0", "P1", "P2"}

    # panoloc query prints the service's JSON.
    view = render_perspective(synthetic_panorama(101, PANO_H), 37.0, 0.0, 90.0, 192, 144)
    query_path = tmp_path / "q.jpg"
    query_path.write_bytes(encode(view))
    assert main(["query", str(query_path), "--api", api, "--fov", "90", "--top-n", "2"]) == 0
    answer = json.loads(capsys.readouterr().out)
    assert len(answer["results"]) == 2 and "timings_ms" in answer


def test_ingest_state_is_per_service_and_wait_counts_only_this_data_set(
    live_server, tmp_path, capsys, monkeypatch
):
    """Issue 21, item 6: against a second service from the same working directory every
    file is sent (nothing "skipped" for what the first one holds), and --wait counts this
    data set's panoramas only, never the second service's own under the same ids."""
    import httpx

    monkeypatch.chdir(tmp_path)
    first = live_server(with_worker=True, pano_height_px=PANO_H)
    second = live_server(with_worker=True, pano_height_px=PANO_H, data_dir=tmp_path / "data2")
    # The second service holds panoramas of its own first: ids 1-3 there are not ours.
    with httpx.Client(base_url=second) as other:
        for seed in (7, 8, 9):
            response = other.post("/panoramas", data={"lat": "10", "lon": "10"}, files={
                "image": ("other.jpg", encode(synthetic_panorama(seed, PANO_H)))})
            assert response.status_code == 202, response.text
    data = tmp_path / "set"
    _write_dataset(data, broken=False)
    argv = ["ingest", str(data), "--no-progress", "--wait", "--wait-timeout", "60"]
    assert main(argv + ["--api", first]) == 0
    err = capsys.readouterr().err
    assert "3 uploaded" in err and "wait: 3 ready, 0 failed, 0 deleted" in err

    assert main(argv + ["--api", second + "/"]) == 0
    err = capsys.readouterr().err
    assert "3 uploaded" in err and "0 skipped" in err, err
    assert "wait: 3 ready, 0 failed, 0 deleted, 0 still processing (of 3)" in err, err
    listing = httpx.get(f"{second}/panoramas", params={"limit": 100}).json()
    assert listing["total"] == 6
    assert {p["external_id"] for p in listing["items"]} >= {"P0", "P1", "P2"}

    # Each service's state resumes on its own.
    assert default_state_path(data, first) != default_state_path(data, second)
    assert main(argv + ["--api", first]) == 0
    err = capsys.readouterr().err
    assert "0 uploaded" in err and "3 skipped" in err and "wait: 3 ready" in err

    # The first service's database reset (a fresh one on the same URL is not reachable in a
    # test: its state is pointed at the second service's ids of other images instead).
    state_path = default_state_path(data, first)
    state = json.loads(state_path.read_text())
    for entry, pid in zip(state["files"].values(), (1, 2, 3)):
        entry["id"] = pid  # the second service's own panoramas
    state["api"] = second.rstrip("/")
    state_path_second = default_state_path(data, second)
    state_path_second.write_text(json.dumps(state))
    assert main(argv + ["--api", second]) == 1
    err = capsys.readouterr().err
    assert "wait: 0 ready" in err and "3 another image" in err, err
    assert err.count("is another image") == 3
    assert main(argv + ["--api", second]) == 0  # sent again: the service knows the images
    assert "3 already in the database" in capsys.readouterr().err


def test_ingest_unreachable_api_fails_once_naming_the_url(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    data = tmp_path / "set"
    _write_dataset(data, n=3, broken=False)
    assert main(["ingest", str(data), "--api", "http://127.0.0.1:9", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "request failed: cannot connect to http://127.0.0.1:9/panoramas" in err
    assert err.count("FAILED") == 1 and "1 failed" in err  # not once per file
    assert "stopped at the first such failure" in err and "PANOLOC_API_URL" in err
    image = data / "pano_0.jpg"
    assert main(["query", str(image), "--api", "http://127.0.0.1:9"]) == 2
    assert "cannot connect to http://127.0.0.1:9/query" in capsys.readouterr().err


def _requests_total(metrics_text: str, method: str, route: str) -> float:
    prefix = f'panoloc_http_requests_total{{method="{method}",route="{route}",'
    return sum(float(line.rsplit(" ", 1)[1]) for line in metrics_text.splitlines()
               if line.startswith(prefix))


def test_ingest_wait_polls_one_listing_per_poll_with_progress(live_server, tmp_path, capsys,
                                                              monkeypatch):
    import httpx

    import app.client

    monkeypatch.chdir(tmp_path)
    api = live_server(with_worker=True, pano_height_px=PANO_H)
    data = tmp_path / "set"
    _write_dataset(data, n=3, broken=False)
    wait_until_settled = app.client.wait_until_settled
    progress_calls = []  # `wait_until_settled` reports progress once after each poll

    def counting_wait(*args, on_progress, **kwargs):
        def progress(outcomes):
            progress_calls.append(len(outcomes))
            on_progress(outcomes)

        return wait_until_settled(*args, on_progress=progress, **kwargs)

    monkeypatch.setattr(app.client, "wait_until_settled", counting_wait)
    assert main(["ingest", str(data), "--api", api, "--wait", "--poll", "0.2"]) == 0
    err = capsys.readouterr().err
    assert "wait: 3 ready, 0 failed" in err
    assert "processing" in err and "ready=3" in err  # the progress bar and its counts
    metrics = httpx.get(f"{api}/metrics").text
    assert _requests_total(metrics, "GET", "/panoramas/{panorama_id}") == 0  # none per panorama
    polls = _requests_total(metrics, "GET", "/panoramas")
    assert progress_calls and progress_calls[-1] == 3
    assert polls == len(progress_calls)  # one request per poll, whatever the number of panoramas


def test_ingest_stops_at_the_first_refused_key(live_server, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("PANOLOC_API_KEY", raising=False)
    api = live_server(api_key="the-right-key", pano_height_px=PANO_H)
    data = tmp_path / "set"
    _write_dataset(data, n=3, broken=False)
    argv = ["ingest", str(data), "--api", api, "--no-progress", "--wait"]
    assert main(argv + ["--api-key", "a-wrong-key"]) == 1
    err = capsys.readouterr().err
    assert err.count("FAILED") == 1 and "HTTP 403" in err
    assert "stopped at the first such failure" in err and "PANOLOC_API_KEY" in err
    assert main(argv) == 1
    assert capsys.readouterr().err.count("HTTP 401") == 1


def test_version_and_the_service_url_in_help(capsys, monkeypatch):
    import app

    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"panoloc {app.__version__}"
    assert "PANOLOC_API_URL" in build_parser().format_help()
    with pytest.raises(SystemExit):
        main(["ingest", "--help"])
    assert "PANOLOC_API_URL" in capsys.readouterr().out
    monkeypatch.setenv("PANOLOC_API_URL", "http://10.1.2.3:9000")
    assert build_parser().parse_args(["query", "q.jpg"]).api == "http://10.1.2.3:9000"
    assert build_parser().parse_args(["ingest", "d"]).api == "http://10.1.2.3:9000"


def test_reindex_without_data_says_so_and_creates_nothing(settings_env, tmp_path, capsys):
    assert main(["reindex"]) == 2
    err = capsys.readouterr().err
    assert "nothing to reindex" in err and "PANOLOC_DATA_DIR" in err
    assert not (tmp_path / "data").exists()


def test_query_errors_have_nonzero_exit(live_server, tmp_path, capsys):
    api = live_server()
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"text")
    assert main(["query", str(bad), "--api", api]) == 1
    assert "HTTP 415" in capsys.readouterr().err
    assert main(["query", str(tmp_path / "none.jpg"), "--api", api]) == 2


def test_worker_and_reindex_commands(settings_env, tmp_path, capsys):
    from fastapi.testclient import TestClient

    from app.core.config import get_settings
    from app.main import create_app
    from tests.support import upload

    with TestClient(create_app(get_settings())) as client:
        for i in range(2):
            assert upload(client, synthetic_panorama(i, PANO_H)).status_code == 202
    assert main(["worker", "--once"]) == 0
    assert main(["worker", "--once"]) == 0
    assert main(["reindex"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["panoramas"] == 2 and summary["vectors"] > 0
    assert (tmp_path / "data" / "index" / "manifest.json").is_file()


def test_parser_has_every_command():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert {"serve", "worker", "ingest", "query", "reindex", "eval"} <= set(sub.choices)
    args = parser.parse_args(["serve", "--host", "0.0.0.0", "--port", "9000", "--with-worker"])
    assert (args.host, args.port, args.with_worker) == ("0.0.0.0", 9000, True)


def test_the_client_commands_never_import_torch(tmp_path):
    """Issue 21, item 7: `panoloc --help`, `ingest` and `query --api` took 2-4 s to start,
    importing torch (through the eval harness's parser); now none of them imports torch or
    OpenCV, and each starts in a fraction of a second (measured: README)."""
    import subprocess
    import sys

    from tests.support.processes import importable_env

    data = tmp_path / "set"
    _write_dataset(data, n=1, broken=False)
    script = f"""
import contextlib, io, sys
from app.cli import main
for argv in (["--help"], ["ingest", "--help"], ["eval", "run", "--help"]):
    with contextlib.redirect_stdout(io.StringIO()), contextlib.suppress(SystemExit):
        main(argv)
with contextlib.redirect_stderr(io.StringIO()):
    main(["ingest", {str(data)!r}, "--api", "http://127.0.0.1:9", "--no-progress"])
    main(["query", {str(data / "pano_0.jpg")!r}, "--api", "http://127.0.0.1:9"])
print(sorted(m for m in ("torch", "cv2", "faiss") if m in sys.modules))
"""
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=False,
                         cwd=tmp_path, env=importable_env(dict(__import__("os").environ)),
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout


def test_serve_runs_numpy_blas_on_one_thread_unless_the_environment_says(monkeypatch):
    """``panoloc serve`` sets ``OPENBLAS_NUM_THREADS`` before numpy loads (its spinning BLAS
    threads took the cores from the CNN); a value the environment sets is kept."""
    from app import cli

    seen = []
    monkeypatch.setattr(cli, "cmd_serve",
                        lambda args: seen.append(os.environ.get("OPENBLAS_NUM_THREADS")))
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    assert cli.main(["serve"]) == 0
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "3")
    assert cli.main(["serve"]) == 0
    assert seen == [cli.SERVE_BLAS_THREADS, "3"]
