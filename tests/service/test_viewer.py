"""The viewer (GET /viewer) in a real browser: Chromium driven by Playwright for Python.

A real uvicorn server with the paper's scenarios (``CROWDPATH_DEMO``) serves the page; the
tests click on the canvas at points given in metres, wait for the page's answer and compare it
with what the API answers to the same request. The page and its assets are also checked over
plain HTTP (public, Content-Security-Policy, no inline script or style). Debian's Chromium is
used (Playwright's own browser download is not reachable): the browser tests skip only when
/usr/bin/chromium is missing (``.ci/system-packages`` installs it).
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import Browser, Page, expect, sync_playwright

from service.auth import key_digest
from service.routes.viewer import ASSETS
from tests.service.conftest import assert_problem
from tests.service.servers import ROOT, CrashServer

CHROMIUM = Path("/usr/bin/chromium")
NO_CHROMIUM = pytest.mark.skipif(
    not CHROMIUM.exists(),
    reason="the viewer's browser tests need Debian's Chromium at /usr/bin/chromium "
           "(apt-get install chromium, or run .ci/system-packages)")


def browser_test(test):
    """Marks a test ``browser`` (``-m "not browser"`` leaves them out) and skips it only
    where /usr/bin/chromium is missing."""
    return pytest.mark.browser(NO_CHROMIUM(test))

KEY = "viewer-test-key"
GRANTS = {key_digest(KEY): {"tenant": "site", "role": "read"}}
#: A quick roadmap for the scenarios (the page and the API both use the service default).
ENV = {"CROWDPATH_DEMO": "true", "CROWDPATH_DEFAULT_SAMPLES": "2500",
       "CROWDPATH_BUILD_PROCESSES": "0", "CROWDPATH_INTEGRATION_THREADS": "1",
       # Fewer than the concert hall's 28,341 nodes: the page asks for its derived layers in
       # pieces of at most this many points, as the 413 it gets says.
       "CROWDPATH_MAX_POINTS": "12000"}
#: The concert hall's start and goal (core.paper.scenarios) and a point inside the wall of the
#: inner room (y 7..7.2 m at x = 10 m).
START, GOAL, IN_WALL = (18.0, 1.5), (10.0, 11.0), (10.0, 7.1)
#: The README's picture: refreshed only when asked (CROWDPATH_UPDATE_SCREENSHOT=1), so that a
#: test run leaves the checkout as it found it.
SCREENSHOT = ROOT / "docs" / "viewer.png"
TIMEOUT_MS = 30_000


@pytest.fixture(scope="module")
def open_server(tmp_path_factory) -> Iterator[CrashServer]:
    tmp = tmp_path_factory.mktemp("viewer-open")
    server = CrashServer(tmp / "data", tmp / "server.log", ENV).start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def keyed_server(tmp_path_factory) -> Iterator[CrashServer]:
    tmp = tmp_path_factory.mktemp("viewer-keyed")
    env = ENV | {"CROWDPATH_API_KEYS": json.dumps(GRANTS)}
    server = CrashServer(tmp / "data", tmp / "server.log", env).start()
    yield server
    server.stop()


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    if not CHROMIUM.exists():
        pytest.skip("no /usr/bin/chromium")
    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=str(CHROMIUM),
                                              args=["--no-sandbox", "--disable-gpu"])
        yield chromium
        chromium.close()


@pytest.fixture
def page(browser: Browser) -> Iterator[Page]:
    context = browser.new_context(viewport={"width": 1360, "height": 860})
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.on("console", lambda m: errors.append(m.text) if "Content Security Policy" in m.text
            else None)
    page.set_default_timeout(TIMEOUT_MS)
    yield page
    context.close()
    assert not errors, f"script errors or CSP violations in the page: {errors}"


def field_id(server: CrashServer, name: str, key: str | None = None) -> str:
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    items = httpx.get(f"{server.url}/v1/fields?limit=50", headers=headers,
                      timeout=10).json()["items"]
    return next(item["id"] for item in items if item["name"] == name)


def open_field(page: Page, server: CrashServer, fid: str) -> None:
    page.goto(f"{server.url}/viewer?field={fid}")
    expect(page.locator("#map")).to_have_attribute("data-field", fid)


def click_at(page: Page, x: float, y: float) -> None:
    """Click the map at (x, y) metres, by the plot placement the page publishes."""
    plot = json.loads(page.get_attribute("#map", "data-plot") or "{}")
    page.click("#map", position={"x": plot["left"] + (x - plot["xmin"]) * plot["scale"],
                                 "y": plot["top"] + (plot["ymax"] - y) * plot["scale"]})


def point(text: str) -> list[float]:
    return [float(v) for v in text.split(",")]


def api_plan(server: CrashServer, fid: str, start, goal, key: str | None = None,
             **options) -> dict:
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    r = httpx.post(f"{server.url}/v1/fields/{fid}/plan", headers=headers, timeout=60,
                   json={"start": start, "goal": goal, "profile": True, **options})
    assert r.status_code == 200, r.text
    return r.json()


def assert_summary_matches_api(page: Page, server: CrashServer, fid: str,
                               key: str | None = None, **options) -> dict:
    summary = page.locator("#summary")
    expect(summary).to_be_visible()
    start, goal = point(summary.get_attribute("data-start")), point(
        summary.get_attribute("data-goal"))
    social = api_plan(server, fid, start, goal, key, **options)
    naive = api_plan(server, fid, start, goal, key, planner="naive", **options)
    # Exactly the API's doubles: parsing the attribute gives the very same float.
    assert float(summary.get_attribute("data-social-invasiveness")) == social["invasiveness"]
    assert float(summary.get_attribute("data-naive-invasiveness")) == social["naive"][
        "invasiveness"]
    assert float(summary.get_attribute("data-naive-plan-invasiveness")) == naive["invasiveness"]
    assert summary.get_attribute("data-roadmap") == social["roadmap"]["id"]
    assert f"{100 * social['improvement']:.1f} %" in summary.inner_text()
    return social


# -- over plain HTTP --------------------------------------------------------------------------

def test_page_and_assets_are_public_and_carry_a_self_only_csp(keyed_server):
    """A keyed service serves the viewer without a key (the API itself still wants one), with
    a CSP allowing only its own origin, and the page has no inline script or style."""
    url = keyed_server.url
    assert_problem(httpx.get(f"{url}/v1/fields", timeout=10), 401, "unauthorized")
    for path, media in [("/viewer", "text/html"), ("/viewer/viewer.js", "text/javascript"),
                        ("/viewer/viewer.css", "text/css")]:
        r = httpx.get(url + path, timeout=10)
        assert r.status_code == 200, (path, r.text)
        assert r.headers["content-type"].startswith(media)
        csp = r.headers["content-security-policy"]
        directives = dict(d.strip().split(" ", 1) for d in csp.split(";"))
        assert directives["default-src"] == "'self'"
        assert directives["script-src"] == "'self'" and directives["connect-src"] == "'self'"
        assert "unsafe" not in csp and "http" not in csp
    assert httpx.head(f"{url}/viewer", timeout=10).status_code == 200
    redirect = httpx.get(f"{url}/viewer/", timeout=10)
    assert redirect.status_code == 307 and redirect.headers["location"] == "/viewer"
    html = httpx.get(f"{url}/viewer", timeout=10).text
    scripts = re.findall(r"<script\b([^>]*)>(.*?)</script>", html, re.S)
    assert scripts and all('src="/viewer/' in attrs and not body.strip()
                           for attrs, body in scripts)
    assert "style=" not in html and "<style" not in html and "on" + "click=" not in html
    assert all(name in ASSETS for name in re.findall(r'"/viewer/([^"]+)"', html))
    assert_problem(httpx.get(f"{url}/viewer/secrets.txt", timeout=10), 404, "not_found")


# -- in the browser ---------------------------------------------------------------------------

@browser_test
def test_clicked_plans_show_the_apis_totals_tree_and_screenshot(page, open_server, tmp_path):
    fid = field_id(open_server, "concert_hall")
    open_field(page, open_server, fid)
    click_at(page, *START)
    click_at(page, *GOAL)
    expect(page.locator("#summary")).to_have_attribute("data-social-invasiveness",
                                                       re.compile(r"\d"))
    social = assert_summary_matches_api(page, open_server, fid)
    assert social["improvement"] > 0  # the concert hall's point: going round the crowd pays
    assert page.locator("#message").is_hidden()
    assert page.locator("#time-control").is_hidden()  # a static field has no departure time
    assert point(page.get_attribute("#summary", "data-start")) == pytest.approx(START, abs=0.05)
    assert "start=" in page.url and "goal=" in page.url  # shareable, and no key in it
    # The minimally invasive tree from the start, on request.
    page.click("#tree-button")
    expect(page.locator("#map")).to_have_attribute("data-tree", re.compile(r"^\d{3,}$"))
    page.click("#tree-button")  # the picture for the README: paths, arrows, profiles
    expect(page.locator("#map")).to_have_attribute("data-tree", "")
    shot = SCREENSHOT if os.environ.get("CROWDPATH_UPDATE_SCREENSHOT") else tmp_path / "v.png"
    page.screenshot(path=str(shot), full_page=True)
    assert shot.stat().st_size > 20_000


@browser_test
def test_a_link_with_start_and_goal_plans_at_once_and_a_cold_roadmap_shows_progress(
        page, open_server):
    fid = field_id(open_server, "concert_hall")
    page.goto(f"{open_server.url}/viewer?field={fid}&start=18,1.5&goal=10,11")
    expect(page.locator("#summary")).to_have_attribute("data-start", "18,1.5")
    assert_summary_matches_api(page, open_server, fid)
    # New roadmap parameters: a cold roadmap is built in the background, with a progress bar.
    page.evaluate("""() => { window.progressSeen = false;
        new MutationObserver(() => { if (!document.getElementById('progress-box').hidden)
            window.progressSeen = true; }).observe(document.getElementById('progress-box'),
            {attributes: true}); }""")
    old = page.get_attribute("#summary", "data-roadmap")
    page.fill("#samples", "1800")
    page.fill("#seed", "7")
    page.click("#roadmap-form button[type=submit]")
    expect(page.locator("#summary")).not_to_have_attribute("data-roadmap", old)
    expect(page.locator("#summary")).to_have_attribute("data-social-invasiveness",
                                                       re.compile(r"\d"))
    assert page.evaluate("window.progressSeen") is True
    assert_summary_matches_api(page, open_server, fid, roadmap={"samples": 1800, "seed": 7})


@browser_test
def test_every_layer_is_drawn_the_derived_ones_from_the_point_query(page, open_server):
    fid = field_id(open_server, "concert_hall")
    queries: list[int] = []
    page.on("request", lambda r: queries.append(len(json.loads(r.post_data)["points"]))
            if r.method == "POST" and r.url.endswith("/invasiveness") else None)
    open_field(page, open_server, fid)
    expect(page.locator("#map")).to_have_attribute("data-layer", "density")
    for layer in ("speed", "variance", "optimal_speed", "invasiveness_rate"):
        page.select_option("#layer-select", layer)
        expect(page.locator("#map")).to_have_attribute("data-layer", layer)
    assert page.locator("#message").is_hidden()
    # One refused query of every node (413: max_points), then pieces of max_points at most.
    assert queries[0] == 201 * 141 and max(queries[1:]) == 12000
    assert sum(queries[1:]) == 201 * 141
    # Roadmap parameters without a start and goal: the roadmap is built (or found) at once.
    page.fill("#samples", "1500")
    page.click("#roadmap-form button[type=submit]")
    expect(page.locator("#message")).to_contain_text("ready: 1500 vertices")


@browser_test
def test_a_click_inside_an_obstacle_shows_the_apis_problem(page, open_server):
    fid = field_id(open_server, "concert_hall")
    open_field(page, open_server, fid)
    click_at(page, *START)
    click_at(page, *IN_WALL)
    message = page.locator("#message")
    expect(message).to_be_visible()
    expect(message).to_contain_text("Point inside an obstacle")
    expect(message).to_contain_text("move it into free space")
    assert page.get_attribute("#summary", "data-social-invasiveness") is None
    # Out of the field's bounds (the canvas margin below the x axis): the API's words too.
    click_at(page, 5.0, 3.0)
    click_at(page, 5.0, -0.8)
    expect(message).to_contain_text("outside")


@browser_test
def test_a_keyed_service_asks_for_a_key_and_then_works(page, keyed_server):
    fid = field_id(keyed_server, "concert_hall", KEY)
    page.goto(f"{keyed_server.url}/viewer?field={fid}&start=18,1.5&goal=10,11")
    form = page.locator("#key-form")
    expect(form).to_be_visible()
    page.fill("#key-input", "not-the-key")
    page.click("#key-form button[type=submit]")
    expect(page.locator("#key-reason")).to_contain_text("refused")  # asked again
    page.fill("#key-input", KEY)
    page.click("#key-form button[type=submit]")
    expect(form).to_be_hidden()
    expect(page.locator("#summary")).to_have_attribute("data-start", "18,1.5")
    assert_summary_matches_api(page, keyed_server, fid, KEY)
    assert page.evaluate("sessionStorage.getItem('crowdpath.apiKey')") == KEY
    assert KEY not in page.url


@browser_test
def test_a_time_dependent_field_gets_a_departure_slider_sent_as_depart_at(page, open_server):
    """Runs where the service has time-dependent fields (``--demo`` then loads the swapping
    lanes, whose metadata carries ``time_range``)."""
    items = httpx.get(f"{open_server.url}/v1/fields?limit=50", timeout=10).json()["items"]
    lanes = [item for item in items if item.get("time_range")]
    if not lanes:
        pytest.skip("this service has no time-dependent fields (no demo field with time_range)")
    fid, (t0, t1) = lanes[0]["id"], lanes[0]["time_range"]
    sent: list[dict] = []
    page.on("request", lambda r: sent.append(json.loads(r.post_data))
            if r.method == "POST" and r.url.endswith("/plan") else None)
    page.goto(f"{open_server.url}/viewer?field={fid}&start=1,5&goal=19,5")
    expect(page.locator("#time-control")).to_be_visible()
    expect(page.locator("#summary")).to_have_attribute("data-social-invasiveness",
                                                       re.compile(r"\d"))
    assert {body["depart_at"] for body in sent} == {t0}
    middle = (t0 + t1) / 2
    sent.clear()
    page.locator("#depart-at").fill(str(middle))
    expect(page.locator("#roadmap-info")).to_contain_text(f"departs {middle:.1f} s")
    assert sent and {body["depart_at"] for body in sent} == {middle}
    assert_summary_matches_api(page, open_server, fid, depart_at=middle)
