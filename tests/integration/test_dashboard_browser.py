"""The dashboard page in a real browser (the system's Chromium, driven by Playwright) against a real fleet:
every robot shown, a task submitted through the form accepted with its robot, then cancelled; a `kill -9`
of an agent shown failed within 2 s; a closed road drawn on the map. Skipped (and said so) without Chromium."""

from __future__ import annotations

import os
import shutil
import signal
import time

import httpx
import pytest

from tests.integration.dashboard_harness import start_dashboard, start_fleet

CHROMIUM = os.environ.get("JITFLEET_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]

pytestmark = [pytest.mark.integration,
              pytest.mark.skipif(not os.path.exists(CHROMIUM),
                                 reason=f"browser tests need Chromium ({CHROMIUM} missing: apt-get install chromium)")]


@pytest.fixture
def browser():
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS, headless=True)
        try:
            yield b
        finally:
            b.close()


def open_page(browser, base):
    page = browser.new_page(viewport={"width": 1400, "height": 1100})
    page.goto(base + "/")
    page.wait_for_function("() => document.querySelectorAll('#robots tbody tr').length > 0", timeout=15000)
    return page


def test_page_shows_every_robot_submit_and_cancel_a_task_and_a_closed_road(fleet, browser):
    start_fleet(fleet, n=3)
    base = start_dashboard(fleet)
    page = open_page(browser, base)
    page.wait_for_function("() => ['r1','r2','r3'].every(r => window.drawn.robots.includes(r))", timeout=10000)
    assert sorted(page.eval_on_selector_all("#robots tbody tr", "rs => rs.map(r => r.dataset.robot)")) == \
        ["r1", "r2", "r3"]
    assert page.locator("#health").inner_text() == "live"
    # submit through the form (station names), see it accepted with its robot
    page.fill("#submit input[name=pickup]", "P00")
    page.fill("#submit input[name=delivery]", "K1")
    page.fill("#submit input[name=time]", "150")
    page.fill("#submit input[name=id]", "W1")
    page.click("#submit button[type=submit]")
    page.wait_for_function("() => document.querySelector('#submit-result').textContent.startsWith('accepted W1')",
                           timeout=20000)
    row = page.locator("tr[data-task=W1]")
    row.wait_for(timeout=5000)
    page.wait_for_function("() => { const r = document.querySelector('tr[data-task=W1]');"
                           " return r && /^r[123]$/.test(r.querySelector('.robot').textContent) &&"
                           " ['planned','started'].includes(r.querySelector('.state').textContent); }", timeout=5000)
    # cancel it from the table
    page.click("tr[data-task=W1] button[data-act=cancel]")
    page.wait_for_function("() => document.querySelector('tr[data-task=W1] .state').textContent === 'cancelled'",
                           timeout=5000)
    # close a road by dragging a rectangle on the map; it is drawn
    page.click("#mode-road")
    box = page.locator("#map").bounding_box()
    x, y = box["x"] + box["width"] * 0.45, box["y"] + box["height"] * 0.45
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + 40, y + 30, steps=4)
    page.mouse.up()
    page.wait_for_function("() => window.drawn.closures.length === 1", timeout=5000)
    road = page.evaluate("() => window.drawn.closures[0]")
    assert road in fleet.world_status().closure_ids
    page.locator(f"#roads li[data-road='{road}']").wait_for(timeout=3000)
    # the pixel at the centre of the rectangle is the closure's red
    rgba = page.evaluate(f"() => Array.from(document.querySelector('#map').getContext('2d')"
                         f".getImageData({box['width'] * 0.45 + 20}, {box['height'] * 0.45 + 15}, 1, 1).data)")
    assert rgba[0] > rgba[1] + 50 and rgba[0] > rgba[2] + 50, rgba  # the closure red over the floor
    page.click(f"#roads li[data-road='{road}'] button")
    page.wait_for_function("() => window.drawn.closures.length === 0", timeout=5000)


def test_kill_9_of_an_agent_shows_the_robot_failed_within_2_s(fleet, browser):
    start_fleet(fleet, n=2)
    base = start_dashboard(fleet)
    page = open_page(browser, base)
    page.wait_for_function("() => document.querySelector('tr[data-robot=r2] .mode').textContent !== 'unreachable'",
                           timeout=10000)
    t0 = time.monotonic()
    fleet.by_name["agent-r2"].signal(signal.SIGKILL)
    page.wait_for_function("() => document.querySelector('tr[data-robot=r2] .mode').textContent === 'failed'",
                           timeout=2000)
    assert time.monotonic() - t0 <= 2.0
    # clear its body from the page: it leaves the table and the map
    page.click("tr[data-robot=r2] button[data-act=clear]")
    page.wait_for_function("() => !document.querySelector('tr[data-robot=r2]') && !window.drawn.robots.includes('r2')",
                           timeout=5000)


def test_the_page_says_when_the_coordinator_is_unreachable_and_recovers(fleet, browser):
    start_fleet(fleet, n=1)
    base = start_dashboard(fleet, timeout=1.0)
    page = open_page(browser, base)
    fleet.by_name["coordinator"].stop()
    page.wait_for_function("() => document.querySelector('#health').textContent === 'coordinator unreachable'",
                           timeout=5000)
    assert "Coordinator unreachable" in page.locator("#banner").inner_text()
    fleet.start_coordinator()
    page.wait_for_function("() => document.querySelector('#health').textContent === 'live'", timeout=10000)
    assert httpx.get(base + "/api/status").status_code == 200
