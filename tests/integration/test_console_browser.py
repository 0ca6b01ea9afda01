"""The operator console in a real browser (headless Chromium, selenium) against the emulated rig: real emulator,
core and API processes on free loopback ports, the console reached through a reverse proxy that serves the API
under a sub-path (``/lab/stringpose/``), as a lab's nginx would.

In order, one browser, shared processes: bad login, login, bad input beside the field (and nothing started),
homing with each string ticked off, the live pose following the emulated robot, a small calibration (parameters
with standard errors, held-out validation), activate it, roll it back, an evaluation and its plots, and the stale
banner once the core is stopped. A screenshot of every step goes to ``test-artifacts/console/``.

Without chromium + chromedriver the test skips, except in CI (``CI`` set), where it fails.
"""

from __future__ import annotations

import contextlib
import time

import httpx
import pytest
import yaml

from tests.support.api_http import api_status
from tests.support.api_rig import start_api, start_core, start_emulator
from tests.support.browser import ARTIFACTS, browser_paths, start_chromium
from tests.support.prefix_proxy import PrefixProxy
from tests.support.processes import emulator_command, free_tcp_port, free_udp_port, wait_until

pytestmark = pytest.mark.integration

TOKEN = "console-browser-token-0123456789"
SHOTS = ARTIFACTS / "console"


class Rig:
    def __init__(self, tmp) -> None:
        self.tmp = tmp
        udp, self.zport, self.http = free_udp_port(), free_tcp_port(), free_tcp_port()
        self.endpoint = f"tcp/127.0.0.1:{self.zport}"
        self.emu_endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.config = tmp / "rig.yaml"
        self.config.write_text(
            yaml.safe_dump(
                {
                    "rig": {"id": "rig1"},
                    "board": {"host": "127.0.0.1", "port": udp},
                    "emulator": {
                        "host": "127.0.0.1",
                        "port": udp,
                        "robot_speed_mm_s": 250.0,
                        "robot_speed_deg_s": 180.0,
                        "robot_settle_s": 0.02,
                        "seed": 5,
                    },
                    "zenoh": {"listen": [self.endpoint]},
                    "core": {"calibration_store": str(tmp / "store")},
                    "api": {"host": "127.0.0.1", "port": self.http, "state_dir": str(tmp / "state")},
                }
            )
        )
        self.url = f"http://127.0.0.1:{self.http}"

    def emulator_cmd(self, verb: str, payload: dict | None = None) -> dict:
        return emulator_command("rig1", self.emu_endpoint, verb, payload)


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    browser_paths()  # skip (or, in CI, fail) before starting anything
    tmp = tmp_path_factory.mktemp("console-rig")
    r = Rig(tmp)
    with contextlib.ExitStack() as stack:
        r.emulator = start_emulator(stack, r.config, tmp, r.endpoint, r.emu_endpoint)
        r.core = start_core(stack, r.config, tmp, r.zport)
        r.api = start_api(stack, r.config, tmp, r.url, TOKEN)
        with httpx.Client(base_url=r.url, timeout=30) as c:
            wait_until(lambda: api_status(c).get("homed") is not None, 30, "core status through the API", r.api)
        r.proxy = stack.enter_context(PrefixProxy("/lab/stringpose", r.http))
        yield r


@pytest.fixture(scope="module")
def page(rig):
    SHOTS.mkdir(parents=True, exist_ok=True)
    driver = start_chromium()
    try:
        yield Page(driver, rig)
    finally:
        driver.quit()


class Page:
    def __init__(self, driver, rig: Rig) -> None:
        self.d = driver
        self.rig = rig

    def js(self, script: str, *args):
        return self.d.execute_script(script, *args)

    def wait(self, script: str, timeout_s: float, what: str):
        """Poll a JS expression in the page until truthy -> its value; on time-out fail with the page's state."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            v = self.js(f"return ({script});")
            if v:
                return v
            time.sleep(0.1)
        banner = self.js("return document.getElementById('banner').textContent")
        logs = self.d.get_log("browser") if hasattr(self.d, "get_log") else []
        raise AssertionError(f"timed out ({timeout_s} s) waiting for {what}; banner {banner!r}; browser log {logs}")

    def text(self, css: str) -> str:
        return self.js("const e = document.querySelector(arguments[0]); return e ? e.textContent : null;", css)

    def fill(self, css: str, value: str) -> None:
        self.js("const e = document.querySelector(arguments[0]); e.value = arguments[1];", css, value)

    def click(self, css: str) -> None:
        # found and clicked in one script: the store's table is re-rendered under the test's feet
        ok = self.js(
            "const e = document.querySelector(arguments[0]); if (!e) return false;"
            "e.scrollIntoView({block: 'center'}); e.click(); return true;",
            css,
        )
        assert ok, f"nothing to click at {css}"

    def shot(self, name: str, css: str | None = None) -> None:
        if css:
            self.js("document.querySelector(arguments[0]).scrollIntoView({block: 'start'});", css)
            time.sleep(0.2)
        self.d.save_screenshot(str(SHOTS / f"{name}.png"))

    def jobs(self) -> list:
        with httpx.Client(base_url=self.rig.url, timeout=10) as c:
            return c.get("/api/v1/jobs").json()["jobs"]

    def api_message(self, method: str, path: str, body: dict) -> str:
        """The API's own message for a bad request (what the console must show beside the field)."""
        with httpx.Client(base_url=self.rig.url, timeout=10) as c:
            r = c.request(method, path, json=body, headers={"Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 422, r.text
        return r.json()["detail"]["errors"][0]["msg"]


# ---------------------------------------------------------------- the steps (in order)
def test_opens_under_a_sub_path_and_shows_not_homed(page):
    page.d.get(page.rig.proxy.url + "/console")  # no trailing slash: the relative redirect must keep the prefix
    assert page.d.current_url == page.rig.proxy.url + "/console/"
    page.wait("document.body.dataset.ready === 'yes'", 30, "the console to start")
    page.wait("window.consoleState.frames > 10", 30, "live frames")
    assert page.js("return window.consoleState.view3d.ok") is True, page.js("return window.consoleState.view3d.error")
    page.wait("window.consoleState.banner && window.consoleState.banner.state === 'invalid'", 10, "invalid banner")
    assert "not homed" in page.text("#banner")
    assert page.text("#p-x") == "—"  # an invalid pose: no numbers shown as a measurement... but the banner says why
    page.wait("document.querySelectorAll('#strings tr[data-state=not_homed]').length === 6", 10, "strings not homed")
    page.wait("document.querySelector('#health-list dd[data-key=\"board link\"]')", 10, "health panel")
    assert page.text('#health-list dd[data-key="board link"]') == "ok"
    page.shot("01-not-homed")


def test_login_refuses_a_wrong_token_then_accepts_the_right_one(page):
    page.fill("#token", "not-the-token-at-all-000")
    page.click("#login")
    page.wait("document.querySelector('[data-error-for=token]').textContent.length > 0", 10, "login error")
    assert "not the configured API token" in page.text("[data-error-for=token]")
    assert page.text("#who") == "read only"
    page.fill("#token", TOKEN)
    page.click("#login")
    page.wait("document.body.dataset.auth === 'yes'", 10, "logged in")
    assert page.text("#who") == "logged in"
    page.shot("02-logged-in")


def test_bad_homing_input_shows_the_api_message_beside_the_field_and_starts_nothing(page):
    before = page.jobs()
    page.fill("#home-form [name=timeout_s]", "-5")
    page.click("#home-start")
    page.wait("document.querySelector('#home-form [data-error-for=timeout_s]').textContent.length > 0", 10, "error")
    expected = page.api_message("POST", "/api/v1/homing", {"timeout_s": -5, "gesture": True})
    assert page.text("#home-form [data-error-for=timeout_s]") == expected
    assert page.jobs() == before
    page.shot("03-bad-input", "#homing")


def test_homing_ticks_off_each_string(page):
    page.fill("#home-form [name=timeout_s]", "60")
    page.click("#home-start")
    page.wait("document.querySelector('#home-result').textContent.includes('homed')", 90, "homing to finish")
    assert page.js("return document.querySelectorAll('#home-strings li.done').length") == 6
    truth = page.rig.emulator_cmd("state")["true_homing_offsets_counts"]
    assert page.text("#home-result").endswith(f"offsets {', '.join(str(v) for v in truth)} counts")
    page.wait("window.consoleState.banner.state === 'valid'", 20, "valid poses after homing")
    page.wait("document.querySelectorAll('#strings tr[data-state=in_range]').length === 6", 10, "strings in range")
    page.shot("04-homed", "#homing")


def _activate_in_console(page, cal: str) -> None:
    page.click("#store-refresh")
    page.wait(f"document.querySelector('#store-table tr[data-id=\"{cal}\"] button.activate')", 10, "store row")
    page.click(f'#store-table tr[data-id="{cal}"] button.activate')
    page.wait(f"document.getElementById('store-active').textContent === '{cal}'", 15, f"{cal} active")
    wait_until(lambda: _core_calibration(page) == cal, 10, f"the core runs {cal}")


def _console_pose(page) -> list[float] | None:
    """The position the console shows (x, y, z mm), or None while it shows no valid, current pose."""
    got = page.js(
        "const b = window.consoleState.banner; if (!b || b.state !== 'valid') return null;"
        "return ['x', 'y', 'z', 'ay'].map(k => document.getElementById('p-' + k).textContent);"
    )
    try:
        return None if got is None else [float(v) for v in got]
    except ValueError:  # '—': the frame in between was not valid
        return None


def test_the_live_pose_follows_the_robot(page):
    import math

    # the emulator's true geometry is the paper's Table 2: with it active the console's pose is the truth's
    _activate_in_console(page, "paper-table2")
    page.js("window.scrollTo(0, 0)")
    seen: dict = {}
    for target_mm in ([4.0, -3.0, 2.0], [-2.0, 3.0, -4.0]):
        page.rig.emulator_cmd("move", {"pose": [*target_mm, 0.0, math.radians(2.0), 0.0]})

        def there(t=target_mm):
            truth = page.rig.emulator_cmd("state")["truth"]["pose"]
            got = _console_pose(page)
            seen.update(truth=truth, console=got, banner=page.text("#banner"))
            if got is None:
                return False
            # the console rounds to 0.001 mm; the emulator adds encoder quantization and noise
            return (
                all(abs(g - w) < 0.3 for g, w in zip(got[:3], truth[:3], strict=True))
                and abs(got[3] - math.degrees(truth[4])) < 0.3
                and all(abs(w - v) < 0.05 for w, v in zip(truth[:3], t, strict=True))
            )

        try:
            wait_until(there, 30, f"the console's pose at the robot's {target_mm}")
        except AssertionError as exc:
            page.shot("05-live-failed")
            raise AssertionError(f"{exc}; last seen {seen}") from None
    page.wait(  # green: in range (a frame in between may be stale on a loaded host, and grey)
        "window.consoleState.view3d.stringColours.length === 6 && "
        "window.consoleState.view3d.stringColours.every(c => c === 0x2e7d32)",
        10,
        "six green strings in the 3D view",
    )
    page.shot("05-live")


def test_a_small_calibration_with_standard_errors_and_validation(page):
    before = page.jobs()
    page.fill("#cal-form [name=radius_mm]", "-1")
    page.click("#cal-start")
    page.wait("document.querySelector('#cal-form [data-error-for=radius_mm]').textContent.length > 0", 10, "error")
    expected = page.api_message("POST", "/api/v1/calibrations", {"plan": {"radius_mm": -1}})
    assert page.text("#cal-form [data-error-for=radius_mm]") == expected
    assert page.jobs() == before
    page.fill("#cal-form [name=radius_mm]", "10")
    page.fill("#cal-form [name=rotation_sets]", "1")
    page.fill("#cal-form [name=note]", "console test")
    page.click("#cal-start")
    page.wait("document.querySelector('#cal-form [data-error-for=radius_mm]').textContent === ''", 5, "cleared")
    page.wait("document.getElementById('cal-new-id') || document.querySelector('#cal-result .bad-text')", 240, "cal")
    assert page.js("return document.getElementById('cal-new-id') !== null"), page.text("#cal-result")
    page.rig.cal_id = page.text("#cal-new-id")
    cells = page.js(
        "return Array.from(document.querySelectorAll('#cal-result table.params td')).map(e => e.textContent)"
    )
    assert len(cells) >= 6 * 7 and all("±" in c for c in cells[: 6 * 7])
    assert page.js("return document.getElementById('cal-validation') !== null")
    page.shot("06-calibrated", "#calibration")


def _store_active(page) -> str:
    with httpx.Client(base_url=page.rig.url, timeout=10) as c:
        return c.get("/api/v1/calibrations").json()["active"]


def _core_calibration(page) -> str | None:
    with httpx.Client(base_url=page.rig.url, timeout=10) as c:
        return api_status(c).get("calibration", {}).get("core")


def test_activate_then_roll_back(page):
    previous = "paper-table2"
    assert _store_active(page) == previous  # activated by the live-pose step
    page.click("#store-refresh")
    cal = page.rig.cal_id
    page.wait(f"document.querySelector('#store-table tr[data-id=\"{cal}\"] button.activate')", 10, "store row")
    page.click(f'#store-table tr[data-id="{cal}"] button.activate')
    page.wait(f"document.getElementById('store-active').textContent === '{cal}'", 15, "activated")
    wait_until(lambda: _core_calibration(page) == cal, 10, "the core runs the new calibration")
    page.wait(f"window.consoleState.lastFrame.pose.calibration === '{cal}'", 10, "the stream shows it")
    page.shot("07-activated", "#store")
    page.click("#rollback")
    page.wait(f"document.getElementById('store-active').textContent === '{previous}'", 15, "rolled back")
    wait_until(lambda: _core_calibration(page) == previous, 10, "the core runs the previous calibration again")
    assert _store_active(page) == previous
    for cid in (previous, cal):  # compare the two: per-leg differences of the parameters
        page.click(f'#store-table tr[data-id="{cid}"] input.cmp')
    page.click("#compare")
    page.wait("document.getElementById('compare-table')", 10, "the comparison")
    assert page.js("return document.querySelectorAll('#compare-table tr').length") == 7
    page.shot("08-rolled-back", "#store")


def test_an_evaluation_and_its_plot(page):
    cal = page.rig.cal_id
    before = page.jobs()
    page.fill("#eval-form [name=shells]", "0,2")
    page.click("#eval-start")
    page.wait("document.querySelector('#eval-form [data-error-for=shells]').textContent.length > 0", 10, "error")
    assert page.text("#eval-form [data-error-for=shells]") == page.api_message(
        "POST", "/api/v1/evaluations", {"shells": [0, 2]}
    )
    assert page.jobs() == before
    page.click("#store-refresh")
    page.wait(f"document.querySelector('#eval-form option[value=\"{cal}\"]')", 10, "calibration choices")
    page.js(f"document.querySelector('#eval-form select').value = '{cal}'")
    page.fill("#eval-form [name=shells]", "2,6")
    page.click("#eval-start")
    page.wait("document.getElementById('eval-id') || document.querySelector('#eval-summary .bad-text')", 240, "eval")
    if page.js("return document.getElementById('eval-id') === null") and "latched a length jump" in (
            page.text("#eval-summary") or ""):
        # A loaded host stalled the rig long enough for the core to latch a length jump (seen once in CI, after a
        # 100 ms board outage during the robot's moves): the job refused, as it must, and said to re-home. Do what
        # it says, through the console, and run the evaluation again -- once.
        print(f"\nevaluation refused: {page.text('#eval-summary')}; re-homing and running it again")
        page.js("document.querySelector('#home-result').textContent = ''")  # (it still says the first homing's)
        page.fill("#home-form [name=timeout_s]", "60")
        page.click("#home-start")
        page.wait("document.querySelector('#home-result').textContent.includes('homed')", 90, "re-homing")
        page.wait("window.consoleState.banner.state === 'valid'", 20, "valid poses after re-homing")
        page.click("#eval-start")
        page.wait("document.getElementById('eval-id') || document.querySelector('#eval-summary .bad-text')", 240,
                  "eval again")  # fmt: skip
    assert page.js("return document.getElementById('eval-id') !== null"), page.text("#eval-summary")
    page.wait("document.getElementById('eval-png').complete && document.getElementById('eval-png').naturalWidth > 0",
              30, "the evaluation figure")  # fmt: skip
    assert page.js("return document.querySelectorAll('#eval-plot-t canvas, #eval-plot-r canvas').length") >= 2
    assert "Overall RMS" in page.text("#eval-table")
    assert "reduced" in page.text("#eval-summary")
    page.shot("09-evaluation", "#evaluation")


def test_the_workspace_map(page):
    page.click("#ws-load")
    page.wait("document.getElementById('ws-png').complete && document.getElementById('ws-png').naturalWidth > 0",
              180, "the workspace map")  # fmt: skip
    assert "of the workspace" in page.text("#ws-summary")
    page.shot("10-workspace", "#workspace")


def test_a_stopped_core_shows_stale_never_the_old_pose(page):
    page.js("window.scrollTo(0, 0)")
    page.rig.core.stop()
    page.wait("['stale', 'core_gone', 'stream_lost'].includes(window.consoleState.banner.state)", 20, "stale banner")
    assert page.text("#p-x") == "—" and page.text("#p-z") == "—"
    assert page.js("return document.querySelectorAll('#strings tr[data-state=unknown]').length") == 6
    assert page.js("return window.consoleState.view3d.stringColours.every(c => c === 0x9e9e9e)")
    assert page.js("return document.getElementById('banner').classList.contains('bad')")
    page.shot("11-stale")
