"""The web page at `/`, driven in headless Chromium against the real app.

The app runs in a uvicorn thread on a free 127.0.0.1 port with a temporary data directory;
a few shared CC0 panoramas are uploaded through the API and processed by the ingestion
worker in-process. A query rendered from one of them is then located through the page.
"""

from __future__ import annotations

import os
import shutil
import socket
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from PIL import Image

REPO = Path(__file__).resolve().parents[2]
# Resolved: chromedriver refuses file paths that are not canonical.
PANORAMAS_DIR = (REPO / ".." / "shared" / "data" / "cc0-panoramas").resolve()
ARTIFACTS_DIR = REPO / "test-artifacts"
CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")
API_KEY = "web-test-key"
#: Different scenes spread over three rows of the manifest's 7x7 grid, so the map is 2-D.
PANORAMA_FILES = [
    "ph_potsdamer_platz.jpg",
    "ph_venice_sunset.jpg",
    "ph_leadenhall_market.jpg",
    "ph_adams_place_bridge.jpg",
    "ph_rooitou_park.jpg",
    "ph_spruit_sunrise.jpg",
]
#: Uploaded through the page's upload tab.
EXTRA_FILE = "ph_noon_grass.jpg"
QUERY_FILE = "ph_venice_sunset.jpg"
QUERY_YAW_DEG = 40.0
QUERY_FOV_DEG = 90.0
WAIT_S = 60

pytestmark = [pytest.mark.browser, pytest.mark.timeout(600)]

if not (CHROMIUM.exists() and CHROMEDRIVER.exists()):
    pytest.skip(f"needs {CHROMIUM} and {CHROMEDRIVER} (apt-get install chromium chromium-driver, "
                "or `make browser-deps`)", allow_module_level=True)
if not PANORAMAS_DIR.is_dir():
    pytest.skip(f"shared panoramas not found at {PANORAMAS_DIR}",
                allow_module_level=True)

pytest.importorskip("selenium", reason="selenium is not installed (pip install '.[test]')")
from selenium import webdriver  # noqa: E402
from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _manifest_coords() -> dict[str, tuple[float, float]]:
    import csv

    with open(PANORAMAS_DIR / "manifest.csv", newline="") as f:
        return {row["file"]: (float(row["lat"]), float(row["lon"])) for row in csv.DictReader(f)}


class LiveServer:
    """The real app in a uvicorn thread, plus an in-process ingestion worker."""

    def __init__(self, data_dir: Path):
        import uvicorn

        from app.core.config import Settings
        from app.main import create_app

        # Pinned so a developer's .env or DATABASE_URL cannot point the test elsewhere.
        self.settings = Settings(
            _env_file=None, data_dir=data_dir, database_url=None, query_api_key=None,
            # The real default model: tiny-test's random filters do not rank real photos.
            backbone=os.environ.get("PANOLOC_TEST_WEB_BACKBONE", "efficientnet-lite0"),
            api_key=API_KEY, index_refresh_s=0.2,
        )
        self.app = create_app(self.settings)
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(
            self.app, host="127.0.0.1", port=self.port, log_level="warning", lifespan="on"))
        self.thread = threading.Thread(target=self.server.run, name="web-test-uvicorn", daemon=True)
        self.worker = None

    def start(self) -> None:
        self.thread.start()
        deadline = time.monotonic() + WAIT_S
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the app did not start (see the log above)")
            time.sleep(0.05)
        from workers.ingest import Worker

        state = self.app.state
        self.worker = Worker(self.settings, engine=state.engine, model=state.model)

    def process_queue(self) -> None:
        """Run the worker until the queue is empty."""
        while self.worker.run_once():
            pass

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30)


@pytest.fixture(scope="module")
def tmp_dir():
    path = Path(tempfile.mkdtemp(prefix="panoloc-web-"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


@pytest.fixture(scope="module")
def live(tmp_dir):
    server = LiveServer(tmp_dir / "data")
    server.start()
    coords = _manifest_coords()
    ids = {}
    with httpx.Client(base_url=server.url, headers={"X-API-Key": API_KEY}, timeout=60) as client:
        for name in PANORAMA_FILES:
            lat, lon = coords[name]
            with open(PANORAMAS_DIR / name, "rb") as f:
                resp = client.post("/panoramas", files={"image": (name, f, "image/jpeg")},
                                   data={"lat": lat, "lon": lon, "external_id": name})
            assert resp.status_code == 202, resp.text
            ids[name] = str(resp.json()["id"])
        server.process_queue()
        for name, pano_id in ids.items():
            assert client.get(f"/panoramas/{pano_id}").json()["status"] == "ready", name
        # The API sees ready panoramas within index_refresh_s; wait until all are searchable.
        deadline = time.monotonic() + WAIT_S
        while client.get("/readyz").status_code != 200 or len(
                client.get("/panoramas", params={"status": "ready"}).json()["items"]) < len(ids):
            assert time.monotonic() < deadline, "panoramas did not become ready"
            time.sleep(0.2)
    server.ids = ids
    yield server
    server.stop()


@pytest.fixture(scope="module")
def browser(tmp_dir):
    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for arg in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--no-first-run",
                "--window-size=1400,1100", f"--user-data-dir={tmp_dir / 'chromium-profile'}"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    driver.set_page_load_timeout(WAIT_S)
    yield driver
    driver.quit()


@pytest.fixture(scope="module")
def query_path(tmp_dir) -> Path:
    from app.vision.projection import render_perspective

    pano = np.asarray(Image.open(PANORAMAS_DIR / QUERY_FILE).convert("RGB"))
    view = render_perspective(pano, QUERY_YAW_DEG, 0.0, QUERY_FOV_DEG, 640, 480)
    path = tmp_dir / "query.jpg"
    Image.fromarray(view).save(path, quality=90)
    return path


def _wait(driver, condition, what: str):
    try:
        return WebDriverWait(driver, WAIT_S).until(lambda d: condition(d))
    except Exception as error:
        raise AssertionError(f"timed out waiting for {what}; browser log: "
                             f"{driver.get_log('browser')}") from error


def _wait_css(driver, css: str, what: str):
    """The elements matching ``css``, once there is at least one."""
    return _wait(driver, lambda d: d.find_elements(By.CSS_SELECTOR, css), what)


def _open(driver, live) -> None:
    driver.get(live.url + "/")
    _wait_css(driver, "#map circle.pano", "map dots")


def test_locate_shows_the_right_panorama_first(live, browser, query_path):
    _open(browser, live)
    dots = browser.find_elements(By.CSS_SELECTOR, "#map circle.pano")
    assert sorted(d.get_attribute("data-id") for d in dots) == sorted(live.ids.values())
    browser.find_element(By.ID, "query-file").send_keys(str(query_path))
    browser.find_element(By.ID, "fov").send_keys(str(QUERY_FOV_DEG))
    browser.find_element(By.ID, "locate").click()
    results = _wait(browser, lambda d: d.find_elements(By.CSS_SELECTOR, "#results .result"),
                    "results")
    assert not browser.find_element(By.ID, "error").is_displayed()
    expected_id = live.ids[QUERY_FILE]
    assert results[0].get_attribute("data-panorama-id") == expected_id
    title = results[0].find_element(By.CSS_SELECTOR, ".pano-id").text
    assert f"panorama {expected_id}" in title and QUERY_FILE in title  # external_id shown
    # The rendered view of the best panorama loads (a real JPEG from /panoramas/{id}/view).
    view = results[0].find_element(By.CSS_SELECTOR, "img.view")
    assert f"/panoramas/{expected_id}/view" in view.get_attribute("src")
    assert "width=480" in view.get_attribute("src")
    _wait(browser, lambda d: d.execute_script(
        "return arguments[0].complete && arguments[0].naturalWidth", view), "the rendered view")
    # The compass needle is rotated by the result's heading.
    heading_text = results[0].find_element(By.CSS_SELECTOR, ".heading").text
    needle = results[0].find_element(By.CSS_SELECTOR, ".compass .needle")
    heading_deg = float(needle.get_attribute("transform").removeprefix("rotate(").rstrip(")"))
    assert f"{heading_deg:.1f}°" in heading_text
    # ... and it is the heading the photo was taken at (the panorama's heading is unknown: 0).
    assert abs((heading_deg - QUERY_YAW_DEG + 180) % 360 - 180) < 10.0, heading_deg
    # The map highlights the results, numbered, with the best one on top of its dot.
    hits = browser.find_elements(By.CSS_SELECTOR, "#map .hit")
    assert len(hits) == len(results)
    assert hits[0].get_attribute("data-id") == expected_id
    assert hits[0].find_element(By.TAG_NAME, "text").text == "1"
    top_dot = browser.find_element(By.CSS_SELECTOR, f'#map circle.pano[data-id="{expected_id}"]')
    hit_dot = hits[0].find_element(By.TAG_NAME, "circle")
    assert float(top_dot.get_attribute("cx")) == pytest.approx(float(hit_dot.get_attribute("cx")))
    assert float(top_dot.get_attribute("cy")) == pytest.approx(float(hit_dot.get_attribute("cy")))
    assert "model" in browser.find_element(By.ID, "timings").text

    ARTIFACTS_DIR.mkdir(exist_ok=True)
    shot = ARTIFACTS_DIR / "web-locate.png"
    assert browser.save_screenshot(str(shot))
    if os.environ.get("PANOLOC_UPDATE_SCREENSHOT") == "1":
        shutil.copyfile(shot, REPO / "docs" / "screenshot.png")


def test_api_error_is_shown_readably(live, browser, tmp_dir):
    not_an_image = tmp_dir / "notes.txt"
    not_an_image.write_text("this is not a photo\n")
    with open(not_an_image, "rb") as f:
        resp = httpx.post(live.url + "/query", files={"image": ("notes.txt", f, "text/plain")})
    assert resp.status_code == 415
    detail = resp.json()["detail"]
    _open(browser, live)
    browser.find_element(By.ID, "query-file").send_keys(str(not_an_image))
    browser.find_element(By.ID, "locate").click()
    error = browser.find_element(By.ID, "error")
    _wait(browser, lambda d: error.is_displayed(), "the error message")
    assert error.get_attribute("role") == "alert"
    assert error.text == detail
    assert not browser.find_elements(By.CSS_SELECTOR, "#results .result")


def test_upload_tab_polls_until_ready(live, browser):
    name = "ph_potsdamer_platz.jpg"
    _open(browser, live)
    browser.find_element(By.ID, "tab-upload").click()
    assert browser.find_element(By.ID, "panel-upload").is_displayed()
    assert not browser.find_element(By.ID, "panel-locate").is_displayed()

    # Without the API key the server refuses, and the page says so.
    key = browser.find_element(By.ID, "api-key")
    key.clear()
    browser.find_element(By.ID, "pano-files").send_keys(str(PANORAMAS_DIR / EXTRA_FILE))
    browser.find_element(By.ID, "pano-lat").send_keys("47.01")
    browser.find_element(By.ID, "pano-lon").send_keys("8.01")
    browser.find_element(By.ID, "upload").click()
    row = _wait_css(browser, '#upload-list .upload[data-status="rejected"]', "the rejection")[0]
    assert "API key" in row.text
    assert browser.find_element(By.ID, "upload-error").is_displayed()

    # With the key: queued, then ready once the worker ran; the key stays in localStorage.
    key.send_keys(API_KEY)
    browser.find_element(By.ID, "pano-external").send_keys("web-upload")
    browser.find_element(By.ID, "upload").click()
    row = _wait_css(browser, "#upload-list .upload[data-id]", "the accepted upload")[0]
    new_id = row.get_attribute("data-id")
    assert row.get_attribute("data-status") in ("queued", "processing", "ready")
    live.process_queue()
    _wait(browser, lambda d: row.get_attribute("data-status") == "ready", "status ready")
    assert browser.execute_script("return localStorage.getItem('panoloc.apiKey')") == API_KEY
    # The new panorama appears as a dot on the map (with its external id in the tooltip).
    browser.find_element(By.ID, "tab-locate").click()
    dot = _wait_css(browser, f'#map circle.pano[data-id="{new_id}"]', "the new dot")[0]
    assert "web-upload" in dot.find_element(By.TAG_NAME, "title").get_attribute("textContent")

    # A duplicate of an indexed panorama is answered with the existing one (200), shown ready.
    browser.find_element(By.ID, "tab-upload").click()
    files = browser.find_element(By.ID, "pano-files")
    browser.execute_script("arguments[0].value = '';", files)
    files.send_keys(str(PANORAMAS_DIR / name))
    browser.find_element(By.ID, "upload").click()
    _wait_css(browser, f'#upload-list .upload[data-id="{live.ids[name]}"][data-status="ready"]',
              "the duplicate shown as ready")


def test_upload_tab_shows_the_failure_reason(live, browser):
    """A panorama the worker gave up on shows `failed` with the error text from the API."""
    from sqlalchemy import update
    from sqlalchemy.orm import Session

    from app.models import Panorama

    reason = "the panorama could not be decoded (web test)"
    _open(browser, live)
    browser.find_element(By.ID, "tab-upload").click()
    key = browser.find_element(By.ID, "api-key")
    key.clear()
    key.send_keys(API_KEY)
    for field, value in (("pano-lat", "47.002"), ("pano-lon", "8.002")):
        browser.find_element(By.ID, field).clear()
        browser.find_element(By.ID, field).send_keys(value)
    files = browser.find_element(By.ID, "pano-files")
    browser.execute_script("arguments[0].value = '';", files)
    files.send_keys(str(PANORAMAS_DIR / "ph_kloppenheim_05.jpg"))
    browser.find_element(By.ID, "upload").click()
    row = _wait_css(browser, '#upload-list .upload[data-id][data-status="queued"]', "the upload")[0]
    # Record the failure as the worker does after its last attempt (no worker runs meanwhile).
    with Session(live.app.state.engine) as session, session.begin():
        session.execute(update(Panorama).where(Panorama.id == int(row.get_attribute("data-id")))
                        .values(status="failed", error=reason))
    _wait(browser, lambda d: row.get_attribute("data-status") == "failed", "status failed")
    assert row.find_element(By.CSS_SELECTOR, ".detail").text == reason
