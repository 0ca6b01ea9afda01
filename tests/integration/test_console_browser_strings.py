"""The operator console on an eight-string rig in a real browser (headless Chromium): real emulator, core and API
processes on loopback (the rig of tests/integration/test_redundant_rig.py), homed through the API.

The string table lists all eight strings with their residuals and the 3D view draws eight; string 3 is detached,
and the console shows that string, and only that one, as the core judged it: excluded (left out of the pose: the
banner stays VALID and says a string is left out) or, where the leave-one-out could not name it, inconsistent (the
banner not VALID) . Screenshots go to ``test-artifacts/console/``. Without chromium +
chromedriver the test skips, except in CI (``CI`` set), where it fails.

Every wait is on what the page shows (its table, banner and 3D view), never on time: a loaded host only makes the
waits longer (a script the renderer is too busy to answer is asked again). The table is re-rendered at every
frame, so what each rendering said of string 3 is kept by a MutationObserver in the page and a transient state
cannot be missed between two polls.
"""

from __future__ import annotations

import contextlib

import pytest
from selenium.common.exceptions import TimeoutException

from tests.integration.test_console_browser import Page
from tests.integration.test_redundant_rig import FAULT_LEG, TOKEN, _rig
from tests.support.browser import ARTIFACTS, browser_paths, start_chromium

pytestmark = pytest.mark.integration

SHOTS = ARTIFACTS / "console"
LEG = FAULT_LEG + 1  # the table's string numbers start at 1

# every state the table showed for string LEG since the observer was installed, in order (repeats collapsed)
WATCH_LEG = """
window.legStates = [];
const leg = arguments[0];
const note = () => {
  const row = document.querySelector(`#strings tr[data-leg="${leg}"]`);
  const s = row ? row.dataset.state : null;
  if (s && window.legStates[window.legStates.length - 1] !== s) window.legStates.push(s);
};
new MutationObserver(note).observe(document.querySelector('#strings'), {childList: true, subtree: true});
note();
"""


class PatientPage(Page):
    """A script the renderer does not answer within chromedriver's 10 s (a loaded host: SwiftShader draws the 3D
    view on the CPU) is asked again, a few times; each wait's own deadline still bounds what the page must show."""

    def js(self, script: str, *args, tries: int = 6):
        for k in range(tries):
            try:
                return self.d.execute_script(script, *args)
            except TimeoutException:
                if k == tries - 1:
                    raise
        return None


def _shot(page: Page, name: str) -> None:
    """A screenshot for the artifacts; one the renderer is too busy to take is said, not failed on (it asserts
    nothing)."""
    try:
        page.d.save_screenshot(str(SHOTS / f"{name}.png"))
    except TimeoutException:
        print(f"screenshot {name}: the renderer did not answer in time (a loaded host); not taken")


def _login(page: Page, url: str) -> None:
    with contextlib.suppress(TimeoutException):  # a slow renderer: the page goes on loading; the wait below judges
        page.d.get(url + "/console/")
    page.wait("document.body.dataset.ready === 'yes'", 90, "the console to start")
    page.fill("#token", TOKEN)
    page.click("#login")
    page.wait("document.body.dataset.auth === 'yes'", 30, "logged in")


def _eight_strings(page: Page) -> None:
    """Eight rows, each in range, with residuals, a VALID banner and eight strings drawn (all at one frame)."""
    page.wait("window.consoleState.banner && window.consoleState.banner.state === 'valid'", 90, "a valid pose")
    page.wait("document.querySelectorAll('#strings tr[data-leg]').length === 8 && "
              "document.querySelectorAll('#strings tr[data-state=in_range]').length === 8", 60,
              "eight strings in range in the table")  # fmt: skip
    assert "residual" in page.text("#strings")
    page.wait("window.consoleState.view3d.ok && window.consoleState.view3d.stringColours.length === 8", 60,
              "eight strings in the 3D view")  # fmt: skip


def _detached_shown(page: Page) -> str:
    """After the detach: the state the table settles on for the string, checked against the banner."""
    seen = page.wait("window.legStates.find((s) => s === 'excluded' || s === 'inconsistent')", 60,
                     "the detached string shown excluded or inconsistent")  # fmt: skip
    if seen == "excluded":
        # named: the others' pose is VALID and the banner says a string is left out; only string 3 is excluded
        page.wait("window.consoleState.banner.state === 'valid' && "
                  "document.getElementById('banner').textContent.includes('left out')", 60,
                  "the others' pose VALID, a string left out")  # fmt: skip
        excluded = page.js("return [...document.querySelectorAll('#strings tr[data-state=excluded]')]"
                           ".map((r) => r.dataset.leg)")  # fmt: skip
        assert excluded in ([], [str(LEG)]), excluded  # [] only on a frame gone stale (every row "unknown")
    else:
        # caught, not named (a known limit of the rule, docs/redundant-strings.md): no VALID pose while it shows
        page.wait(
            f"document.querySelector('#strings tr[data-leg=\"{LEG}\"]').dataset.state !== 'in_range' && "
            "window.consoleState.banner.state !== 'valid'",
            60,
            "the banner not VALID",
        )
    return seen


@pytest.mark.timeout(480)  # three processes, a homing and a browser on a loaded host
def test_the_console_shows_eight_strings_and_the_detached_one(tmp_path):
    browser_paths()  # skip (or, in CI, fail) before starting anything
    SHOTS.mkdir(parents=True, exist_ok=True)
    with _rig(tmp_path, 8) as r:
        r.home()
        d = start_chromium()
        page = PatientPage(d, r)
        try:
            _login(page, r.url)
            _eight_strings(page)
            _shot(page, "strings-8")
            page.js(WATCH_LEG, LEG)
            assert r.emulator_cmd("fault", {"kind": "detach", "leg": FAULT_LEG}).get("ok")
            seen = _detached_shown(page)
            print(f"string {LEG} as the table showed it after the detach: {page.js('return window.legStates')}")
            _shot(page, f"strings-8-{seen}")
        finally:
            d.quit()
            r.emulator_cmd("fault", {"kind": "clear"})
