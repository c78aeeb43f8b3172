"""The web page at `/`, driven in headless Chromium against the real app.

The app runs in a uvicorn thread on a free 127.0.0.1 port with a temporary data directory;
a few shared CC0 panoramas are uploaded through the API and processed by the ingestion
worker in-process. A query rendered from one of them is then located through the page.
Base-map tiles, where a test wants them, come from a small tile server of the test's own on
127.0.0.1: the page must not reach the internet.
"""

from __future__ import annotations

import csv
import http.server
import io
import math
import os
import re
import shutil
import socket
import tempfile
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from xml.etree import ElementTree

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
#: Uploaded through the upload tab, one placed by a manifest, one by its table row.
MANIFEST_FILE, TYPED_FILE = "ph_quarry_01.jpg", "ph_snowy_field.jpg"
#: Uploaded through the API while the page is open (another client's ingest).
ELSEWHERE_FILE = "ph_spree_bank.jpg"
#: At the right end of the panoramas' extent: the map must keep its view cone in the frame.
QUERY_FILE = "ph_leadenhall_market.jpg"
QUERY_YAW_DEG = 40.0
#: Between the window FOVs (60, 90, 120), so the page can tell the photo's FOV from the window's.
QUERY_FOV_DEG = 75.0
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
from selenium.webdriver.common.action_chains import ActionChains  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import WebDriverWait  # noqa: E402


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _manifest_coords() -> dict[str, tuple[float, float]]:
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



class TileServer:
    """A base-map tile server on 127.0.0.1: a plain PNG for ``/tiles/{z}/{x}/{y}.png``, 404
    elsewhere; remembers the paths asked for."""

    def __init__(self):
        buf = io.BytesIO()
        Image.new("RGB", (256, 256), (196, 226, 196)).save(buf, "PNG")
        png, requested = buf.getvalue(), []
        self.requested = requested

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self):  # noqa: N802 (the stdlib's name)
                requested.append(self.path)
                if not self.path.startswith("/tiles/"):
                    self.send_error(404)
                    return
                self.send_response(200)
                self.send_header("Content-Type", "image/png")
                self.send_header("Content-Length", str(len(png)))
                self.end_headers()
                self.wfile.write(png)

            def log_message(self, *args):
                pass

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        threading.Thread(target=self.httpd.serve_forever, name="web-test-tiles", daemon=True).start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@contextmanager
def _page_settings(live, **changes):
    """The live app answers with these settings changed (through the settings dependency)."""
    from app.api.deps import get_settings_dep

    overrides = live.app.dependency_overrides
    before = overrides.get(get_settings_dep)
    changed = live.settings.model_copy(update=changes)
    overrides[get_settings_dep] = lambda: changed
    # The security headers (the page's CSP allows the tile server) read the app's settings.
    before_state, live.app.state.settings = live.app.state.settings, changed
    try:
        yield
    finally:
        if before is None:
            overrides.pop(get_settings_dep, None)
        else:
            overrides[get_settings_dep] = before
        live.app.state.settings = before_state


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
    _wait_css(driver, "#map path.pano", "map dots")


def _rect(driver, element) -> dict[str, float]:
    return driver.execute_script(
        "const b = arguments[0].getBoundingClientRect();"
        "return {left: b.left, top: b.top, right: b.right, bottom: b.bottom};", element)


def _centre(driver, element) -> tuple[float, float]:
    r = _rect(driver, element)
    return (r["left"] + r["right"]) / 2, (r["top"] + r["bottom"]) / 2


def _inside(inner: dict[str, float], outer: dict[str, float]) -> bool:
    return (inner["left"] >= outer["left"] and inner["top"] >= outer["top"]
            and inner["right"] <= outer["right"] and inner["bottom"] <= outer["bottom"])


def _distance_m(a: tuple[float, float], b: tuple[float, float]) -> float:
    """Great-circle distance on Leaflet's sphere (radius 6,371 km)."""
    (lat1, lon1), (lat2, lon2) = (tuple(map(math.radians, p)) for p in (a, b))
    h = (math.sin((lat2 - lat1) / 2) ** 2
         + math.cos(lat1) * math.cos(lat2) * math.sin((lon2 - lon1) / 2) ** 2)
    return 2 * 6_371_000 * math.asin(math.sqrt(h))


def _dot(driver, pano_id: str):
    return driver.find_element(By.CSS_SELECTOR, f'#map path.pano[data-id="{pano_id}"]')


def _scale_bar_m_per_px(driver) -> float:
    bar = driver.find_element(By.CSS_SELECTOR, "#map .leaflet-control-scale-line")
    value, unit = bar.text.split()
    metres = float(value) * {"m": 1, "km": 1000}[unit]
    rect = _rect(driver, bar)
    return metres / (rect["right"] - rect["left"])


def _locate(driver, photo: Path, fov_deg: float | None = None) -> None:
    driver.find_element(By.ID, "query-file").send_keys(str(photo))
    fov = driver.find_element(By.ID, "fov")
    fov.clear()
    if fov_deg is not None:
        fov.send_keys(f"{fov_deg:g}")
    driver.find_element(By.ID, "locate").click()


def _row_input(driver, file_name: str, field: str):
    return driver.find_element(By.CSS_SELECTOR, f'#pano-rows tr[data-file="{file_name}"] '
                                                f'input[name="{field}"]')


def _choose_files(driver, input_id: str, *paths: Path) -> None:
    chooser = driver.find_element(By.ID, input_id)
    driver.execute_script("arguments[0].value = '';", chooser)
    chooser.send_keys("\n".join(str(p) for p in paths))


def _set_key(driver, value: str) -> None:
    key = driver.find_element(By.ID, "api-key")
    key.clear()
    if value:
        key.send_keys(value)


def test_locate_shows_the_right_panorama_first(live, browser, query_path):
    _open(browser, live)
    dots = browser.find_elements(By.CSS_SELECTOR, "#map path.pano")
    assert sorted(d.get_attribute("data-id") for d in dots) == sorted(live.ids.values())
    _locate(browser, query_path, QUERY_FOV_DEG)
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
    # The photo's FOV is shown beside the matching window's, and in the status line.
    fov_text = results[0].find_element(By.CSS_SELECTOR, ".fov").text
    assert fov_text.startswith(f"your photo {QUERY_FOV_DEG:.0f}° · window ")
    assert f"FOV {QUERY_FOV_DEG:.0f}° (as given)" in browser.find_element(By.ID, "status").text
    # The probability and the window-score margin, each labelled for what it is.
    labels = [dt.text for dt in results[0].find_elements(By.CSS_SELECTOR, "dt")]
    assert "confidence (P right place)" in labels and "heading margin" in labels
    percent = results[0].find_element(By.CSS_SELECTOR, ".confidence").text
    assert percent.endswith(" %") and 0 <= float(percent.removesuffix(" %")) <= 100
    float(results[0].find_element(By.CSS_SELECTOR, ".heading-margin").text)
    # Every stage's time, the total last.
    timings = browser.find_element(By.ID, "timings").text
    for stage in ("decode", "CNN", "search", "load", "rank"):
        assert re.search(rf"\b{stage} \d+ ms · ", timings), (stage, timings)
    assert re.search(r"· total \d+ ms · model ", timings), timings

    # The map numbers the results, the best one on top of its dot ...
    hits = browser.find_elements(By.CSS_SELECTOR, "#map .hit")
    assert len(hits) == len(results)
    assert hits[0].get_attribute("data-id") == expected_id
    assert "best" in hits[0].get_attribute("class") and hits[0].text == "1"
    assert _centre(browser, hits[0]) == pytest.approx(_centre(browser, _dot(browser, expected_id)),
                                                      abs=0.6)
    # ... with a cone of the best heading and the photo's FOV, all of it inside the frame
    # (the best panorama lies on the right edge of the panoramas' extent, the cone points
    # to the right).
    (cone,) = browser.find_elements(By.CSS_SELECTOR, "#map .view-cone")
    assert float(cone.get_attribute("data-heading-deg")) == pytest.approx(heading_deg, abs=0.01)
    assert float(cone.get_attribute("data-fov-deg")) == QUERY_FOV_DEG
    assert _centre(browser, cone) == pytest.approx(_centre(browser, hits[0]), abs=0.6)
    frame = _rect(browser, browser.find_element(By.ID, "map"))
    assert _inside(_rect(browser, cone), frame)
    assert all(_inside(_rect(browser, h), frame) for h in hits)

    ARTIFACTS_DIR.mkdir(exist_ok=True)
    shot = ARTIFACTS_DIR / "web-locate.png"
    # (docs/screenshot.png is made the same way from all 49 panoramas: see the README.)
    assert browser.save_screenshot(str(shot))


#: Per value of a result's facts: how many lines its text takes (a range's line boxes).
_LINES_OF_FACTS_JS = """
const lines = (el) => { const r = document.createRange(); r.selectNodeContents(el);
  return new Set(Array.from(r.getClientRects()).filter(b => b.width > 0)
    .map(b => Math.round(b.top))).size; };
return Array.from(document.querySelectorAll(
    '#results .facts dd.score, #results .facts dd.confidence, #results .facts dd.heading-margin,'
    + ' #results .facts dd.latlon, #results .facts .fov .part'))
  .map(el => [el.className || el.parentNode.className, el.textContent, lines(el)]);
"""
#: The FOV field's placeholder: its text width, and the room the field leaves for it.
_PLACEHOLDER_FITS_JS = """
const input = document.getElementById('fov'), style = getComputedStyle(input);
const ctx = document.createElement('canvas').getContext('2d');
ctx.font = `${style.fontStyle} ${style.fontWeight} ${style.fontSize} ${style.fontFamily}`;
const room = input.clientWidth - parseFloat(style.paddingLeft) - parseFloat(style.paddingRight);
return [ctx.measureText(input.placeholder).width, room - 18];  // 18 px: the number spinner
"""


@pytest.mark.parametrize("width_px, height_px", [(1280, 900), (390, 844)])
def test_layout_at_desktop_and_phone_sizes(live, browser, query_path, width_px, height_px):
    """Issue 21, item 7: the facts column broke its values ("47.000000 / , 8.007903",
    "41.4 / °"), the photo had two file controls (the link and the browser's button) and the
    FOV placeholder was cut; screenshots in test-artifacts/."""
    browser.set_window_size(width_px, height_px)
    try:
        _open(browser, live)
        # One file control: the "choose a file" label; the input is there but not drawn.
        chooser = browser.find_element(By.ID, "query-file")
        size = _rect(browser, chooser)
        assert size["right"] - size["left"] <= 1 or chooser.value_of_css_property("opacity") == "0"
        assert browser.find_element(By.CSS_SELECTOR, 'label[for="query-file"]').is_displayed()
        text_px, room_px = browser.execute_script(_PLACEHOLDER_FITS_JS)
        assert text_px <= room_px, f"the FOV placeholder needs {text_px:.0f} px, has {room_px:.0f}"
        _locate(browser, query_path, QUERY_FOV_DEG)
        _wait_css(browser, "#results .result", "results")
        facts = browser.execute_script(_LINES_OF_FACTS_JS)
        assert len(facts) >= 5, facts
        broken = [f for f in facts if f[2] != 1]
        ARTIFACTS_DIR.mkdir(exist_ok=True)
        browser.save_screenshot(str(ARTIFACTS_DIR / f"web-layout-{width_px}x{height_px}.png"))
        assert broken == [], f"values broken over lines: {broken}"
        # Nothing wider than the window (no sideways scrolling on a phone).
        assert browser.execute_script(
            "return document.documentElement.scrollWidth") <= width_px
    finally:
        browser.set_window_size(1400, 1100)


def test_map_has_a_true_scale_bar_and_pans_and_zooms(live, browser):
    _open(browser, live)
    # One column, two rows apart, near the middle: both stay in view when zoomed in.
    names = "ph_venice_sunset.jpg", "ph_spruit_sunrise.jpg"
    coords = _manifest_coords()
    metres = _distance_m(coords[names[0]], coords[names[1]])

    def dots_m_per_px() -> float:
        (xa, ya), (xb, yb) = (_centre(browser, _dot(browser, live.ids[n])) for n in names)
        return metres / math.hypot(xb - xa, yb - ya)

    # The scale bar says what the map shows.
    before = dots_m_per_px()
    assert _scale_bar_m_per_px(browser) == pytest.approx(before, rel=0.02)
    # Zoom in by one step: twice the pixels per metre, and the scale bar follows.
    browser.find_element(By.CSS_SELECTOR, "#map .leaflet-control-zoom-in").click()
    _wait(browser, lambda d: abs(dots_m_per_px() / before - 0.5) < 0.01, "the map to zoom in")
    assert _scale_bar_m_per_px(browser) == pytest.approx(dots_m_per_px(), rel=0.02)
    # Pan by dragging the map: the dots follow the mouse.
    dot = _dot(browser, live.ids[names[0]])
    x0, y0 = _centre(browser, dot)
    map_el = browser.find_element(By.ID, "map")
    ActionChains(browser).move_to_element_with_offset(map_el, 10, 10).click_and_hold() \
        .move_by_offset(30, 20).move_by_offset(30, 20).release().perform()
    _wait(browser, lambda d: _centre(d, dot)[0] - x0 >= 55, "the map to pan")
    x1, y1 = _centre(browser, dot)
    assert y1 - y0 >= 35 and abs((y1 - y0) / (x1 - x0) - 40 / 60) < 0.15
    # "Show all" brings every panorama back inside the frame.
    browser.find_element(By.CSS_SELECTOR, "#map .map-fit").click()
    frame = _rect(browser, map_el)
    _wait(browser, lambda d: all(_inside(_rect(d, p), frame)
                                 for p in d.find_elements(By.CSS_SELECTOR, "#map path.pano")),
          "all dots inside the frame")
    assert _scale_bar_m_per_px(browser) == pytest.approx(before, rel=0.02)


def test_fov_and_results_inputs_have_the_apis_limits(live, browser):
    spec = httpx.get(live.url + "/openapi.json").json()
    body = spec["paths"]["/query"]["post"]["requestBody"]["content"]["multipart/form-data"]
    schema = spec["components"]["schemas"][body["schema"]["$ref"].rsplit("/", 1)[1]]["properties"]

    def limits(prop: dict) -> tuple[float, float]:
        number = next(s for s in prop.get("anyOf", [prop]) if s.get("type") in ("number", "integer"))
        return float(number["minimum"]), float(number["maximum"])

    _open(browser, live)
    for input_id, field in (("fov", "fov_deg"), ("top-n", "top_n")):
        box = browser.find_element(By.ID, input_id)
        shown = float(box.get_attribute("min")), float(box.get_attribute("max"))
        assert shown == limits(schema[field]), field


def test_failed_query_clears_the_old_results(live, browser, query_path, tmp_dir):
    not_an_image = tmp_dir / "notes.txt"
    not_an_image.write_text("this is not a photo\n")
    with open(not_an_image, "rb") as f:
        resp = httpx.post(live.url + "/query", files={"image": ("notes.txt", f, "text/plain")})
    assert resp.status_code == 415
    detail = resp.json()["detail"]
    _open(browser, live)
    _locate(browser, query_path)
    _wait_css(browser, "#results .result", "results")
    _wait_css(browser, "#map .view-cone", "the cone")
    assert browser.find_element(By.ID, "timings").text

    _locate(browser, not_an_image)
    error = browser.find_element(By.ID, "error")
    _wait(browser, lambda d: error.is_displayed(), "the error message")
    assert error.get_attribute("role") == "alert"
    assert error.text == detail
    # Nothing of the previous answer is left, on the list or on the map.
    assert not browser.find_elements(By.CSS_SELECTOR, "#results .result")
    assert not browser.find_elements(By.CSS_SELECTOR, "#map .hit, #map .view-cone")
    assert browser.find_element(By.ID, "timings").text == ""
    assert browser.find_element(By.ID, "status").text == ""


def test_page_works_offline_without_a_base_layer(live, browser):
    assert httpx.get(live.url + "/page-config").json() == {"map_tile_url": None}
    _open(browser, live)
    assert browser.execute_script("return typeof L === 'object' && typeof L.map === 'function'")
    assert not browser.find_elements(By.CSS_SELECTOR, "#map img.leaflet-tile")
    assert browser.find_elements(By.CSS_SELECTOR, "#map .paper-tile")
    # Every file the page loaded came from this server (nothing from a CDN).
    loaded = browser.execute_script(
        "return performance.getEntriesByType('resource').map((e) => e.name)")
    assert any(u.endswith("/vendor/leaflet/leaflet.js") for u in loaded)
    assert [u for u in loaded if not u.startswith(live.url + "/")] == []


def test_base_layer_from_the_tile_url_setting(live, browser):
    tiles = TileServer()
    try:
        with _page_settings(live, map_tile_url=tiles.url + "/tiles/{z}/{x}/{y}.png"):
            _open(browser, live)
            tile = _wait_css(browser, "#map img.leaflet-tile", "base-map tiles")[0]
            _wait(browser, lambda d: d.execute_script(
                "return arguments[0].complete && arguments[0].naturalWidth === 256", tile),
                "a tile to load")
            assert tile.get_attribute("src").startswith(tiles.url + "/tiles/")
            # The tile under the first panorama was asked for (slippy-map tile numbers).
            lat, lon = _manifest_coords()[PANORAMA_FILES[0]]
            z = int(tile.get_attribute("src").split("/")[-3])
            n = 2 ** z
            x = int((lon + 180) / 360 * n)
            y = int((1 - math.asinh(math.tan(math.radians(lat))) / math.pi) / 2 * n)
            assert f"/tiles/{z}/{x}/{y}.png" in tiles.requested
            credit = browser.find_element(By.CSS_SELECTOR, "#map .leaflet-control-attribution")
            assert f"base map: {tiles.url.removeprefix('http://')}" in credit.text
            assert browser.find_element(By.ID, "map-note").text == ""

        # Tiles that do not load: the page says so and still draws the panoramas.
        with _page_settings(live, map_tile_url=tiles.url + "/missing/{z}/{x}/{y}.png"):
            _open(browser, live)
            note = browser.find_element(By.ID, "map-note")
            _wait(browser, lambda d: "does not load" in note.text, "the note on the base map")
            assert browser.find_elements(By.CSS_SELECTOR, "#map path.pano")
    finally:
        tiles.close()


def test_map_refreshes_after_an_ingest_elsewhere(live, browser):
    _open(browser, live)
    before = len(browser.find_elements(By.CSS_SELECTOR, "#map path.pano"))
    lat, lon = _manifest_coords()[ELSEWHERE_FILE]
    with open(PANORAMAS_DIR / ELSEWHERE_FILE, "rb") as f:
        resp = httpx.post(live.url + "/panoramas", headers={"X-API-Key": API_KEY},
                          files={"image": (ELSEWHERE_FILE, f, "image/jpeg")},
                          data={"lat": lat, "lon": lon})
    assert resp.status_code == 202, resp.text
    live.process_queue()
    # No reload: the page notices the new panorama by itself.
    _wait_css(browser, f'#map path.pano[data-id="{resp.json()["id"]}"]', "the new dot")
    assert len(browser.find_elements(By.CSS_SELECTOR, "#map path.pano")) == before + 1
    assert browser.find_element(By.ID, "map-caption").text.startswith(
        f"{before + 1} indexed panoramas")


def test_upload_tab_polls_until_ready(live, browser):
    name = "ph_potsdamer_platz.jpg"
    external_id = "web-upload <b>not markup</b>"
    _open(browser, live)
    browser.find_element(By.ID, "tab-upload").click()
    assert browser.find_element(By.ID, "panel-upload").is_displayed()
    assert not browser.find_element(By.ID, "panel-locate").is_displayed()

    # A file without its position is not sent; the page names it.
    _set_key(browser, "")
    _choose_files(browser, "pano-files", PANORAMAS_DIR / EXTRA_FILE)
    browser.find_element(By.ID, "upload").click()
    error = browser.find_element(By.ID, "upload-error")
    _wait(browser, lambda d: error.is_displayed(), "the missing-position error")
    assert EXTRA_FILE in error.text and "latitude and longitude" in error.text
    assert _row_input(browser, EXTRA_FILE, "lat").get_attribute("aria-invalid") == "true"
    assert not browser.find_elements(By.CSS_SELECTOR, "#upload-list .upload")

    # Without the API key the server refuses, and the page says so.
    _row_input(browser, EXTRA_FILE, "lat").send_keys("47.01")
    _row_input(browser, EXTRA_FILE, "lon").send_keys("8.01")
    browser.find_element(By.ID, "upload").click()
    row = _wait_css(browser, '#upload-list .upload[data-status="rejected"]', "the rejection")[0]
    assert "API key" in row.text
    assert browser.find_element(By.ID, "upload-error").is_displayed()

    # With the key: queued, then ready once the worker ran; the key stays in localStorage.
    _set_key(browser, API_KEY)
    _row_input(browser, EXTRA_FILE, "external_id").send_keys(external_id)
    browser.find_element(By.ID, "upload").click()
    row = _wait_css(browser, "#upload-list .upload[data-id]", "the accepted upload")[0]
    new_id = row.get_attribute("data-id")
    assert row.get_attribute("data-status") in ("queued", "processing", "ready")
    live.process_queue()
    _wait(browser, lambda d: row.get_attribute("data-status") == "ready", "status ready")
    assert browser.execute_script("return localStorage.getItem('panoloc.apiKey')") == API_KEY
    # The new panorama appears as a dot on the map, its external id in the tooltip and in
    # the popup as text (an external id is anyone's text, never markup).
    browser.find_element(By.ID, "tab-locate").click()
    dot = _wait_css(browser, f'#map path.pano[data-id="{new_id}"]', "the new dot")[0]
    assert external_id in dot.find_element(By.TAG_NAME, "title").get_attribute("textContent")
    browser.find_element(By.CSS_SELECTOR, "#map .map-fit").click()
    ActionChains(browser).move_to_element(dot).click().perform()
    popup = _wait_css(browser, "#map .leaflet-popup-content", "the popup")[0]
    # textContent: the popup may still be panning into view.
    assert external_id in popup.get_attribute("textContent")
    assert not popup.find_elements(By.TAG_NAME, "b")

    # A duplicate of an indexed panorama is answered with the existing one (200), shown ready.
    browser.find_element(By.ID, "tab-upload").click()
    _choose_files(browser, "pano-files", PANORAMAS_DIR / name)
    _row_input(browser, name, "lat").send_keys("47.0")
    _row_input(browser, name, "lon").send_keys("8.0")
    browser.find_element(By.ID, "upload").click()
    _wait_css(browser, f'#upload-list .upload[data-id="{live.ids[name]}"][data-status="ready"]',
              "the duplicate shown as ready")


def test_upload_tab_places_each_file_by_manifest_or_row(live, browser, tmp_dir):
    manifest = tmp_dir / "manifest.csv"
    with open(manifest, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["file", "lat", "lon", "heading_deg", "external_id", "note"])
        # A folder in the path, and a quoted field with a comma and a line break.
        writer.writerow([f"some/folder/{MANIFEST_FILE}", "47.0101", "8.0102", "33.5",
                         "from-manifest", "a note, with a comma\nand a second line"])
        writer.writerow(["not_chosen.jpg", "1", "2", "", "", ""])
    _open(browser, live)
    _set_key(browser, API_KEY)
    browser.find_element(By.ID, "tab-upload").click()
    _choose_files(browser, "pano-files", PANORAMAS_DIR / MANIFEST_FILE, PANORAMAS_DIR / TYPED_FILE)
    _choose_files(browser, "pano-manifest", manifest)
    _wait(browser, lambda d: _row_input(d, MANIFEST_FILE, "lat").get_attribute("value") == "47.0101",
          "the manifest's values in the table")
    assert _row_input(browser, MANIFEST_FILE, "heading_deg").get_attribute("value") == "33.5"
    assert _row_input(browser, TYPED_FILE, "lat").get_attribute("value") == ""
    note = browser.find_element(By.ID, "manifest-note").text
    assert "2 rows" in note and "1 of 2 chosen files" in note and TYPED_FILE in note
    for field, value in (("lat", "47.0202"), ("lon", "8.0203"), ("external_id", "typed")):
        _row_input(browser, TYPED_FILE, field).send_keys(value)
    browser.find_element(By.ID, "upload").click()
    rows = _wait(browser, lambda d: len(d.find_elements(
        By.CSS_SELECTOR, "#upload-list .upload[data-id]")) >= 2 and d.find_elements(
        By.CSS_SELECTOR, "#upload-list .upload[data-id]"), "both uploads accepted")
    ids = {r.find_element(By.CSS_SELECTOR, ".name").text.split(" → ")[0]: r.get_attribute("data-id")
           for r in rows[:2]}
    assert set(ids) == {MANIFEST_FILE, TYPED_FILE}
    live.process_queue()
    expected = {MANIFEST_FILE: (47.0101, 8.0102, 33.5, "from-manifest"),
                TYPED_FILE: (47.0202, 8.0203, None, "typed")}
    for name, pano_id in ids.items():
        pano = httpx.get(f"{live.url}/panoramas/{pano_id}").json()
        lat, lon, heading_deg, external_id = expected[name]
        assert pano["lat"] == pytest.approx(lat) and pano["lon"] == pytest.approx(lon), name
        assert pano["heading_deg"] == heading_deg and pano["external_id"] == external_id, name
        _wait_css(browser, f'#upload-list .upload[data-id="{pano_id}"][data-status="ready"]',
                  f"{name} ready")


def test_upload_tab_shows_the_failure_reason(live, browser):
    """A panorama the worker gave up on shows `failed` with the error text from the API."""
    from sqlalchemy import update
    from sqlalchemy.orm import Session

    from app.models import Panorama

    name = "ph_kloppenheim_05.jpg"
    reason = "the panorama could not be decoded (web test)"
    _open(browser, live)
    browser.find_element(By.ID, "tab-upload").click()
    _set_key(browser, API_KEY)
    _choose_files(browser, "pano-files", PANORAMAS_DIR / name)
    _row_input(browser, name, "lat").send_keys("47.002")
    _row_input(browser, name, "lon").send_keys("8.002")
    browser.find_element(By.ID, "upload").click()
    row = _wait_css(browser, '#upload-list .upload[data-id][data-status="queued"]', "the upload")[0]
    # Record the failure as the worker does after its last attempt (no worker runs meanwhile).
    with Session(live.app.state.engine) as session, session.begin():
        session.execute(update(Panorama).where(Panorama.id == int(row.get_attribute("data-id")))
                        .values(status="failed", error=reason))
    _wait(browser, lambda d: row.get_attribute("data-status") == "failed", "status failed")
    assert row.find_element(By.CSS_SELECTOR, ".detail").text == reason


def test_favicon_is_served(live, browser):
    _open(browser, live)
    icon = browser.execute_script("return document.querySelector('link[rel=\"icon\"]').href")
    assert icon == live.url + "/favicon.svg"
    svg = httpx.get(icon)
    assert svg.status_code == 200 and svg.headers["content-type"].startswith("image/svg+xml")
    assert ElementTree.fromstring(svg.content).tag == "{http://www.w3.org/2000/svg}svg"
    # Browsers and tools that ask for /favicon.ico by habit get one too (not a 404).
    ico = httpx.get(live.url + "/favicon.ico")
    assert ico.status_code == 200
    image = Image.open(io.BytesIO(ico.content))
    assert image.format == "ICO" and {(16, 16), (32, 32)} <= set(image.info["sizes"])


def _csp_violations(driver) -> list[str]:
    return [e["message"] for e in driver.get_log("browser")
            if "Content Security Policy" in e["message"] or "Refused to" in e["message"]]


def test_the_page_works_under_its_content_security_policy(live, browser, query_path):
    page = httpx.get(live.url + "/")
    assert "script-src 'self'" in page.headers["Content-Security-Policy"]
    assert page.headers["X-Frame-Options"] == "DENY"
    _csp_violations(browser)  # read (and so clear) what earlier tests left in the log
    _open(browser, live)
    _locate(browser, query_path, QUERY_FOV_DEG)  # the photo preview is a blob: URL
    results = _wait(browser, lambda d: d.find_elements(By.CSS_SELECTOR, "#results .result"),
                    "results")
    view = results[0].find_element(By.CSS_SELECTOR, "img.view")
    _wait(browser, lambda d: d.execute_script(
        "return arguments[0].complete && arguments[0].naturalWidth > 0", view), "the view")
    assert _csp_violations(browser) == []


def test_with_a_read_key_the_views_are_fetched_with_the_key_typed(live, browser, query_path):
    """An <img src> cannot send X-API-Key: where PANOLOC_READ_API_KEY protects views, the
    page fetches each view with the key typed and shows it from a blob: URL."""
    from pydantic import SecretStr

    _open(browser, live)
    live.settings.read_api_key = SecretStr("r-" + API_KEY)
    try:
        _set_key(browser, API_KEY)  # the write key reads too
        _locate(browser, query_path, QUERY_FOV_DEG)
        results = _wait(browser, lambda d: d.find_elements(By.CSS_SELECTOR, "#results .result"),
                        "results")
        view = results[0].find_element(By.CSS_SELECTOR, "img.view")
        _wait(browser, lambda d: d.execute_script(
            "return arguments[0].complete && arguments[0].naturalWidth", view), "the view")
        assert view.get_attribute("src").startswith("blob:")
        with httpx.Client(base_url=live.url) as client:  # without the key: refused
            assert client.get(f"/panoramas/{results[0].get_attribute('data-panorama-id')}"
                              "/view").status_code == 401
    finally:
        live.settings.read_api_key = None
        _set_key(browser, "")
