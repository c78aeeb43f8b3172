"""``/docs`` renders in a real headless Chromium with no internet: the Swagger UI assets come
from the package (fastapi-offline), and the endpoints are listed."""

from __future__ import annotations

import shutil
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
    base_url = live_server()
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support import expected_conditions as ec
    from selenium.webdriver.support.ui import WebDriverWait

    browser.get(f"{base_url}/docs")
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
    assert sources and all(s.startswith(base_url) for s in sources), sources
    # The X-API-Key security scheme gives the page its Authorize button.
    assert browser.find_elements(By.CSS_SELECTOR, ".auth-wrapper .authorize")
    # Its Content-Security-Policy lets Swagger UI and ReDoc run: nothing of theirs is refused
    # (ReDoc's "powered by" logo no longer comes from its CDN: app.api.docs).
    browser.get(f"{base_url}/redoc")
    WebDriverWait(browser, 30).until(
        ec.presence_of_all_elements_located((By.CSS_SELECTOR, ".api-content h2"))
    )
    refused = [e["message"] for e in browser.get_log("browser")
               if "Content Security Policy" in e["message"] or "Refused to" in e["message"]]
    assert refused == []
    sources = browser.execute_script(
        "return Array.from(document.querySelectorAll('script[src],img[src]')).map(e => e.src)")
    assert all(s.startswith((base_url, "data:")) for s in sources), sources
