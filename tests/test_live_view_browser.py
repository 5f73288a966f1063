"""The live view in a real headless browser (Debian's chromium driven by selenium through chromedriver):
the real ``gangue run`` (``tests/service_process.py``) serves the page, the page shows a located target's
pictures, and changes to the next target once that is located. ``gangue demo`` announces its live view on
stderr and serves the page while it runs.

Without chromium, chromedriver or selenium the browser test skips, but fails under CI (``make test``
installs them: the Makefile's apt step and the dev extra)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from service_process import GANGUE, GangueRun, Notifications, StaticSorter, free_port

# The newest card: its target, state and pictures (naturalWidth 0 until a picture has loaded).
NEWEST = """
const c = document.querySelector('#targets .target');
const st = document.getElementById('status').textContent;
if (!c) return {status: st};
const pic = w => { const i = c.querySelector('img[data-which="' + w + '"]');
  return i ? {src: i.src, width: i.complete ? i.naturalWidth : 0} : null; };
return {status: st, id: c.dataset.targetId, state: c.dataset.state, text: c.textContent,
  crop: pic('crop'), recognition: pic('recognition')};
"""
LOCATED = ("located", "written", "acked")


def require_browser() -> tuple[str, str]:
    """(chromium, chromedriver); skip without them or selenium, but FAIL under CI."""
    chromium = shutil.which("chromium")
    driver = shutil.which("chromedriver")
    problem = ""
    if chromium is None or driver is None:
        problem = "chromium and chromedriver not installed (apt-get install chromium chromium-driver)"
    else:
        try:
            import selenium  # noqa: F401
        except ImportError:
            problem = "selenium not installed (the dev extra: pip install -e '.[dev]')"
    if problem:
        if os.environ.get("CI"):
            pytest.fail(f"{problem}, but CI is set: `make test` installs it")
        pytest.skip(f"{problem} (`make test` as root installs it); under CI this fails")
    assert chromium is not None and driver is not None
    return chromium, driver


@pytest.fixture
def browser(tmp_path: Path) -> Iterator[Any]:
    chromium, driver = require_browser()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service as DriverService

    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"):
        options.add_argument(arg)
    options.add_argument(f"--user-data-dir={tmp_path / 'chromium'}")
    web = webdriver.Chrome(options=options, service=DriverService(executable_path=driver))
    web.set_page_load_timeout(30)
    yield web
    web.quit()


def newest_shown(web: Any, target_id: str, timeout_s: float) -> dict[str, Any]:
    """Wait until the page's newest card is ``target_id``, located, with both pictures loaded."""
    deadline = time.monotonic() + timeout_s
    seen: dict[str, Any] = {}
    while time.monotonic() < deadline:
        seen = web.execute_script(NEWEST) or {}
        pics = [seen.get("crop"), seen.get("recognition")]
        if seen.get("id") == target_id and seen.get("state") in LOCATED and all(p and p["width"] > 0 for p in pics):
            return seen
        time.sleep(0.2)
    raise AssertionError(f"the page never showed {target_id} located with its pictures; last seen: {seen}")


@pytest.fixture
def sorter(tmp_path: Path) -> Iterator[StaticSorter]:
    s = StaticSorter.build(tmp_path / "sorter")
    yield s
    s.stop()


@pytest.mark.slow
def test_page_shows_each_located_target_with_its_pictures(browser: Any, sorter: StaticSorter, tmp_path: Path) -> None:
    port = free_port()
    notify = Notifications(tmp_path / "notify.sock")
    run = GangueRun(sorter.config(port), notify.path)
    try:
        notify.wait_for("READY=1", 60)
        browser.get(f"http://127.0.0.1:{port}/")
        sorter.write_target("t1")
        first = newest_shown(browser, "t1", 60)
        assert first["status"] == "ok"
        assert "x " in first["text"] and " mm" in first["text"] and "inliers" in first["text"]  # the belt pose
        sorter.write_target("t2")
        second = newest_shown(browser, "t2", 60)
        assert second["crop"]["src"] != first["crop"]["src"]
        cards = browser.execute_script("return [...document.querySelectorAll('#targets .target')].length")
        assert cards == 2
    finally:
        run.kill()
        notify.close()


@pytest.mark.slow
def test_demo_announces_and_serves_its_live_view(tmp_path: Path) -> None:
    proc = subprocess.Popen(
        [str(GANGUE), "demo", "--targets", "3", "--quiet", "--state-dir", str(tmp_path / "demo")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stderr is not None
        lines = [proc.stderr.readline() for _ in range(1)]
        while not lines[-1].startswith("live view:") and lines[-1] and len(lines) < 50:  # after any warnings
            lines.append(proc.stderr.readline())
        line = lines[-1]
        assert line.startswith("live view: http://127.0.0.1:") and line.endswith("/\n"), line
        url = line.removeprefix("live view: ").strip()
        with urllib.request.urlopen(url, timeout=10) as resp:
            assert resp.status == 200 and b"gangue live view" in resp.read()
        with urllib.request.urlopen(url + "live.json", timeout=10) as resp:
            assert "targets" in json.loads(resp.read())
        out, _ = proc.communicate(timeout=300)
        assert proc.returncode == 0, out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
