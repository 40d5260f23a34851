"""The dashboard in real headless Chromium (Debian's package), driven by Playwright, against a live
server with simulated people adapted. Screenshots of the three views go to $FASTADAPT_ARTIFACTS
(default: the test's temporary folder)."""

import os
import shutil
import time
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import expect

from clients.client import Client
from tests.service.data import support_of
from tests.service.live import FAST_DRIFT, live_server
from tests.service.servers import until

pytestmark = pytest.mark.full  # headless Chromium: not in make test-fast

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def browser():
    if CHROMIUM is None:
        reason = "no chromium on PATH (Debian: apt-get install chromium)"
        if os.environ.get("CI") == "true":
            pytest.fail(reason)
        pytest.skip(reason)
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--disable-gpu"])
        yield b
        b.close()


def test_the_dashboard_lists_searches_opens_and_maps_people(browser, trained, small_dataset, tmp_path):
    shots = Path(os.environ.get("FASTADAPT_ARTIFACTS", tmp_path))
    shots.mkdir(parents=True, exist_ok=True)
    people = [f"cell{i}-person" for i in range(6)]
    db = f"sqlite:///{tmp_path / 'dash.db'}"
    settings = {"checkpoint": trained, "database_url": db, "snapshot_interval_s": 0}
    with live_server(**settings) as (url, keys), Client(url, keys["operator"]) as c:
        for i, user in enumerate(people):
            s = support_of(small_dataset, i)
            c.adapt(user, s["state"], s["robot"], s["human"], s["next_human"])
        s = support_of(small_dataset, 1, offset=300)
        c.adapt(people[0], s["state"], s["robot"], s["human"], s["next_human"])  # a second version
        # The dashboard's snapshot is rebuilt beside the serving loop: wait until it holds everyone.
        board = {"Authorization": f"Bearer {keys['dashboard']}"}
        until(lambda: httpx.get(f"{url}/dashboard/map", headers=board).json()["people"] == len(people))

        # The page runs under its own Content-Security-Policy, so the waits below use locators and
        # polls of `evaluate` (Playwright's wait_for_function would need the page to allow eval).
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        violations = []
        page.on("console", lambda m: violations.append(m.text) if "Content Security Policy" in m.text else None)
        page.goto(url + "/dashboard")
        page.fill("#key", keys["dashboard"])
        page.press("#key", "Enter")
        page.wait_for_selector("#people-rows tr")
        assert page.locator("#people-rows tr").count() == 6
        expect(page.locator("#summary")).to_contain_text("6 people")
        expect(page.locator("#service")).to_contain_text("window model")  # the window model beside it
        page.screenshot(path=str(shots / "dashboard_people.png"), full_page=True)

        page.fill("#search", "cell3")
        expect(page.locator("#people-rows tr")).to_have_count(1)
        assert page.locator("#people-rows tr td").first.inner_text() == "cell3-person"
        page.fill("#search", "")
        expect(page.locator("#people-rows tr")).to_have_count(6)

        page.click(f"text={people[0]}")
        page.wait_for_selector("#versions tr")
        assert page.locator("#versions tr").count() == 2  # both versions, with their reports
        page.wait_for_selector("#similar li")
        assert page.locator("#similar li").count() == 5
        page.screenshot(path=str(shots / "dashboard_person.png"), full_page=True)

        page.click("#show-on-map")
        until(lambda: page.evaluate("state.layout ? state.layout.length : 0") > 0)
        assert page.evaluate("state.layout.length") == 6  # one point per person, on one canvas
        assert page.locator("#map canvas").count() == 1
        page.screenshot(path=str(shots / "dashboard_map.png"), full_page=True)
        # Click a point: its person opens.
        target = page.evaluate(
            """() => {
                const c = document.getElementById('map-canvas'), b = c.getBoundingClientRect();
                const p = state.layout.find((q) => q.id !== state.selected) || state.layout[0];
                return {id: p.id, x: b.left + p.px * b.width / c.width, y: b.top + p.py * b.height / c.height};
            }"""
        )
        page.mouse.move(target["x"], target["y"])
        assert page.locator("#tooltip").inner_text() != ""
        page.mouse.click(target["x"], target["y"])
        page.wait_for_url(f"**/dashboard#person/{target['id']}")
        page.wait_for_selector("#versions tr")

        page.set_viewport_size({"width": 820, "height": 1100})  # a tablet
        page.goto(url + "/dashboard#")
        page.wait_for_selector("#people-rows tr")
        page.keyboard.press("Tab")  # keyboard reachable: the first control takes the focus
        assert page.evaluate("document.activeElement.tagName") == "BUTTON"
        assert not violations, violations  # the page's own scripts and styles keep to its policy
        page.close()


def test_people_in_drift_come_first_on_the_dashboard(browser, small_dataset, tmp_path):
    """On the shipped model (which tells these people apart): one person's id streams another
    body's rows and enters drift; the page lists them first, marked, beside their stored report."""
    shots = Path(os.environ.get("FASTADAPT_ARTIFACTS", tmp_path))
    shots.mkdir(parents=True, exist_ok=True)
    db = f"sqlite:///{tmp_path / 'drift.db'}"
    fast = FAST_DRIFT
    with (
        live_server(database_url=db, stream_max_rate_hz=1e6, **fast) as (url, keys),
        Client(url, keys["operator"]) as c,
    ):
        for user, body in (("cell1-anna", 5), ("cell2-ben", 2)):
            s = support_of(small_dataset, body, n=1000)
            c.adapt(user, s["state"], s["robot"], s["human"], s["next_human"])
        # Each person's own rows first (their level is learned on them), then anna's id streams ben's body.
        for user, body, episode in (("cell2-ben", 2, 5), ("cell1-anna", 5, 5), ("cell1-anna", 2, 4)):
            r = (small_dataset.user == body) & (small_dataset.episode == episode)
            with c.stream(user) as stream:
                for x, y, z in zip(small_dataset.state[r], small_dataset.robot[r], small_dataset.human[r], strict=True):
                    stream.predict(x, y, z)
                    time.sleep(0.001)  # about a robot's 1 kHz
        until(lambda: c.user("cell1-anna") and _state(url, keys, "cell1-anna") == "drift")
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(url + "/dashboard")
        page.fill("#key", keys["dashboard"])
        page.press("#key", "Enter")
        page.wait_for_selector("#live-rows tr")
        first = page.locator("#live-rows tr").first
        expect(first).to_have_class("drift")
        assert first.locator("td").first.inner_text() == "cell1-anna"
        assert page.locator("#live-rows tr").count() == 2
        expect(page.locator("#live-info")).to_contain_text("2 people streamed, 1 of them in drift")
        page.screenshot(path=str(shots / "dashboard_drift.png"), full_page=True)
        page.click("#live-rows tr >> text=cell1-anna")
        expect(page.locator("#person-live")).to_contain_text("drift")
        page.close()


def _state(url: str, keys: dict, user: str) -> str:
    import httpx

    r = httpx.get(f"{url}/users/{user}/quality", headers={"Authorization": f"Bearer {keys['dashboard']}"})
    return r.json()["drift"]["state"]
