"""The warning tone's audio graph in headless Chromium (web/js/sound.js in the surgeon view): an honest
"click to enable" state before the first gesture, two voices panned left (PSM2) / right (PSM1), a beep plan
that follows the gauges' distances, mute, and silence (shown as NO DATA) when the frames stop."""

from __future__ import annotations

import httpx
import pytest

from console_live import STALE_MS, wait_js

pytestmark = pytest.mark.browser


def _sound(page):
    return page.evaluate("window.safearStats.sound")


def test_surgeon_view_sound_graph(browser, fake_console):
    page = browser.new_page(viewport={"width": 1280, "height": 720})
    try:
        page.goto(fake_console.url + "/surgeon")
        wait_js(page, "window.safearStats && window.safearStats.sound && window.safearStats.gauges.psm1.mm !== null")
        s = _sound(page)
        assert s["enabled"] is True  # on by default in the surgeon view...
        button = page.locator("#sound")
        if s["context"] != "running":  # ...but the browser waits for a gesture, and the page says so
            assert s["running"] is False and s["label"]["kind"] == "blocked"
            assert "click to enable" in button.inner_text()
            button.click()
        # Headless Chromium sometimes lets the context run without a gesture (its autoplay heuristics): then
        # the button said "sound on" before the click, and the click muted, as shown. Unmute to go on.
        wait_js(page, "window.safearStats.sound.context === 'running'", 5.0)
        if not _sound(page)["enabled"]:
            assert button.get_attribute("data-state") == "muted"
            button.click()
        s = wait_js(page, "window.safearStats.sound.running && window.safearStats.sound", 5.0)
        assert s["context"] == "running" and s["label"]["kind"] == "on" and s["master"] == 1
        assert button.get_attribute("data-state") == "on" and "sound on" in button.inner_text()
        assert s["voices"]["psm2"]["pan"] == -1 and s["voices"]["psm1"]["pan"] == 1  # left PSM2, right PSM1

        # Each voice plays what the page's own gauge reading maps to (fake distances: PSM1 10..30 mm).
        checked = 0
        for _ in range(20):
            g, s = page.evaluate("[window.safearStats.gauges, window.safearStats.sound]")
            for k in ("psm1", "psm2"):
                mm, v = g[k]["mm"], s["voices"][k]
                if mm is None or abs(mm - 30) < 0.5 or abs(mm - 5) < 0.5:
                    continue  # sampled across a threshold between the two reads
                if mm < 5:
                    assert v["mode"] == "continuous"
                elif mm < 30:
                    assert v["mode"] == "beep", (mm, v)
                    assert v["periodMs"] == pytest.approx(120 + (mm - 5) / 25 * 880, abs=40)  # mm moves between reads
                else:
                    assert v["mode"] == "silent" and v["why"] == "far"
                checked += 1
            page.wait_for_timeout(100)
        assert checked >= 20
        # the beep gate really opens and closes on the audio clock
        gates = set()
        for _ in range(40):
            gates.add(round(page.evaluate("window.safearStats.sound.voices.psm1.gate"), 3))
            page.wait_for_timeout(15)
        assert gates == {0.0, 0.25} or page.evaluate("window.safearStats.gauges.psm1.mm") >= 30, gates

        page.keyboard.press("m")  # the operator mutes
        s = wait_js(page, "!window.safearStats.sound.enabled && window.safearStats.sound")
        assert s["master"] == 0 and s["running"] is False and s["label"]["kind"] == "muted"
        assert "muted" in button.inner_text()
        page.keyboard.press("m")
        wait_js(page, "window.safearStats.sound.running")

        # Frames stop: NO DATA -> both voices silent with the gate shut, and the control says why.
        assert httpx.post(fake_console.url + "/api/pause", timeout=5).status_code == 200
        s = wait_js(page, "window.safearStats.gauges.psm1.mm === null && window.safearStats.sound.voices.psm1.gate === 0 "
                          "&& window.safearStats.sound.voices.psm2.gate === 0 && window.safearStats.sound",
                    STALE_MS / 1000 + 2.0, 0.02)
        for k in ("psm1", "psm2"):
            assert s["voices"][k]["mode"] == "silent" and s["voices"][k]["why"] == "no data"
        assert "NO DATA" in button.inner_text() and s["label"]["noData"] == ["psm1", "psm2"]
        httpx.post(fake_console.url + "/api/resume", timeout=5)
    finally:
        page.close()
