"""``/docs`` renders in a real headless Chromium with no internet: the Swagger UI assets come
from the package (fastapi-offline), and the endpoints are listed."""

from __future__ import annotations

import shutil
import socket
import threading
import time
from pathlib import Path

import pytest

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        not (CHROMIUM.exists() and CHROMEDRIVER.exists()),
        reason="Debian chromium/chromium-driver not installed (make browser-deps)",
    ),
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def live_server(tmp_path):
    import uvicorn

    from app.main import create_app
    from tests.api.conftest import make_settings

    port = _free_port()
    app = create_app(make_settings(tmp_path / "data"))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}"
    server.should_exit = True
    thread.join(timeout=10)


@pytest.fixture
def browser(tmp_path):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = str(CHROMIUM)
    for arg in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--disable-background-networking", "--disable-component-update",
                "--disable-sync", "--no-first-run", f"--user-data-dir={tmp_path / 'chrome'}"):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(str(CHROMEDRIVER)), options=options)
    driver.set_page_load_timeout(30)
    yield driver
    driver.quit()
    shutil.rmtree(tmp_path / "chrome", ignore_errors=True)


def test_swagger_ui_lists_the_endpoints(live_server, browser):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    browser.get(f"{live_server}/docs")
    WebDriverWait(browser, 30).until(
        ec.presence_of_all_elements_located((By.CSS_SELECTOR, ".opblock-summary-path"))
    )
    paths = {el.get_attribute("data-path") or el.text
             for el in browser.find_elements(By.CSS_SELECTOR, ".opblock-summary-path")}
    for expected in ("/panoramas", "/panoramas/{panorama_id}", "/panoramas/{panorama_id}/view",
                     "/query", "/healthz", "/readyz", "/metrics"):
        assert expected in paths, (expected, paths)
    # Every script and stylesheet came from this server, none from a CDN.
    sources = browser.execute_script(
        "return Array.from(document.querySelectorAll('script[src],link[href]'))"
        ".map(e => e.src || e.href)"
    )
    assert sources and all(s.startswith(live_server) for s in sources), sources
