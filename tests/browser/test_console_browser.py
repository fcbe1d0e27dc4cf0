"""End-to-end in headless Chromium: the operator console and the surgeon view against a live server.

Prints the measured display FPS, capture-to-display latency (p50/p95/max), the longest gap between drawn
images, the CPU used and the load average, and saves screenshots (SAFEAR_ARTIFACTS, default /tmp).
SAFEAR_QUIET_MACHINE=1 asserts the acceptance bar; otherwise a loaded-machine floor (console_live.py)."""

from __future__ import annotations

import dataclasses
import math
import os
import time

import cv2
import numpy as np
import pytest

from console_live import (
    ARTIFACTS, QUIET_MACHINE, STALE_MS, LiveConsole, free_port, load_text, measure, perf_bounds, wait_js,
)

pytestmark = pytest.mark.browser

MIN_FPS, MAX_P95_MS = perf_bounds("fake")
"""The bars asserted on the fake pipeline (the acceptance bar with SAFEAR_QUIET_MACHINE=1, console_live.py)."""


def _hide_scene_notices(page, *, panel: bool = True):
    """Hide viser's notifications (e.g. "Software WebGL rendering detected" on this GPU-less machine) and,
    with ``panel``, its control panel inside the 3D iframe; returns the iframe's frame."""
    frame = next(f for f in page.frames if "/viser/" in f.url)
    rules = ".mantine-Notifications-root, [class*='Notification']" + (", [class*='ControlPanel']" if panel else "")
    frame.add_style_tag(content=rules + " { display: none !important; }")
    return frame


def _scene_pixels(page) -> tuple[int, float]:
    """(coloured pixels, std) of viser's WebGL canvas alone: its notifications and panel hidden first, so
    only what WebGL drew counts (the instruments, the vessel cloud and mesh, the frustum)."""
    frame = _hide_scene_notices(page)
    png = frame.locator("canvas").first.screenshot()
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    coloured = int(np.count_nonzero((hsv[..., 1] > 100) & (hsv[..., 2] > 80)))
    return coloured, float(img.std())


def _open_operator(browser, url, path="/"):
    page = browser.new_page(viewport={"width": 1600, "height": 1000})
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url + path)
    wait_js(page, "window.safearStats && window.safearStats.video.sides.left && window.safearStats.video.sides.left.frames > 5")
    return page, errors


def _report(label, snap, bounds=(MIN_FPS, MAX_P95_MS)):
    lat = snap["latency"]
    bar = "acceptance bar" if QUIET_MACHINE else "loaded-machine floor"
    print(f"\n[{label}] display {snap['window_fps']:.1f} fps; capture-to-display p50 {lat['p50']:.0f} ms, "
          f"p95 {lat['p95']:.0f} ms, max {lat['max']:.0f} ms over {lat['n']} images; longest gap "
          f"{snap.get('max_gap_ms', 0):.0f} ms; console, simulator and browsers used {snap.get('cpu_cores', 0):.2f} cores; "
          f"{load_text()} (asserting {bar}: >= {bounds[0]:g} fps, p95 <= {bounds[1]:g} ms)")


def _capacity(label, snap, frames: int) -> None:
    """Print where the CPU went in the window: the console process (loop, pipeline, server, viser) and the
    simulator's process per pipeline frame, and the browsers (decode, draw, composite, the software-rendered
    3D view) in cores; and the frame rate that would allow if nothing else ran: (cores - browser cores) /
    (console + simulator CPU per frame). An estimate for a loaded machine (it assumes the work spreads over
    the cores; CPU time under contention is if anything inflated), not a measurement."""
    if frames <= 0:
        print(f"\n[{label}] no pipeline frames in the window")
        return
    server_ms = snap["cpu_server_s"] * 1e3 / frames
    sim_ms = snap["cpu_sim_s"] * 1e3 / frames
    cores = os.cpu_count() or 1
    free = max(cores - snap["cpu_browser_cores"], 0.0)
    print(f"\n[{label}] {frames} pipeline frames in {snap['window_s']:.1f} s; console process {server_ms:.0f} + "
          f"simulator process {sim_ms:.0f} CPU-ms per frame, browsers {snap['cpu_browser_cores']:.2f} cores -> about "
          f"{free * 1e3 / max(server_ms + sim_ms, 1e-6):.1f} fps on {cores} idle cores (estimate)")


def test_operator_console_end_to_end(browser, fake_console):
    page, errors = _open_operator(browser, fake_console.url)

    # frames arrive with increasing sequence numbers and finite latency
    snap = measure([page], 4.0)[0]
    _report("operator, 1 client, fake pipeline", snap)
    left = snap["video"]["sides"]["left"]
    assert left["frames"] > 10 and snap["video"]["seqErrors"] == 0
    assert snap["window_fps"] >= MIN_FPS
    assert math.isfinite(snap["latency"]["p95"]) and 0 <= snap["latency"]["p50"] <= snap["latency"]["p95"] <= MAX_P95_MS
    wait_js(page, "!window.safearStats.stale.left && !window.safearStats.stale.right "
                  "&& window.safearStats.gauges.psm1.mm !== null && window.safearStats.gauges.psm2.mm !== null", 5.0)
    g = page.evaluate("window.safearStats.gauges")
    assert 0 < g["psm1"]["mm"] < 60 and 0 < g["psm2"]["mm"] < 60
    # while the video flows, gauges and panels are updated in the frames that draw it (paint.js)
    runs = page.evaluate("window.safearStats.paintRuns")
    assert runs["video"] > 50 and runs["video"] > 3 * runs["timer"], runs

    # the calibration in use: simulator truth, so no measured errors
    wait_js(page, "document.getElementById('c-source').textContent !== '–'", 5.0)
    assert page.locator("#c-source").inner_text() == "simulator truth"
    assert page.locator("#c-cam").inner_text() == "not measured"

    # the 3D scene: this machine has no GPU, so Chromium renders WebGL in software and the page starts with
    # the 3D view paused (it would take the CPU the overlay needs); "Show 3D view" loads it. Then viser's
    # WebGL canvas inside the iframe (another site: its own renderer process) draws the instruments and vessel.
    assert page.evaluate("window.safearStats.softwareWebgl") is True
    assert page.evaluate("window.safearStats.scene") == "paused"
    assert page.evaluate("document.getElementById('scene')") is None
    page.locator("#scene-show").click()
    assert page.evaluate("window.safearStats.scene") == "live"
    assert "fixedDpr=0.5" in page.evaluate("document.getElementById('scene').src")
    assert page.evaluate("new URL(document.getElementById('scene').src).hostname") == "localhost"
    page.frame_locator("#scene").locator("canvas").first.wait_for(timeout=20000)
    deadline = time.time() + 20
    while True:
        coloured, std = _scene_pixels(page)
        if coloured > 500 or time.time() > deadline:
            break
        time.sleep(0.5)
    print(f"\n[3D canvas] {coloured} coloured pixels, std {std:.1f}")
    assert coloured > 500 and std > 5, f"3D canvas looks blank ({coloured} coloured pixels, std {std:.1f})"

    # start / stop a session from the page; the server's state follows
    page.fill("#subject", "E2E01")
    page.select_option("#modality", "ar")
    page.fill("#round", "3")
    page.click("#btn-start")
    wait_js(page, "window.safearStats.telemetry.session !== null")
    active = fake_console.state()["session"]["active"]
    assert active["subject_id"] == "E2E01" and active["modality"] == "ar" and active["round"] == 3
    page.click("#btn-reregister")
    deadline = time.time() + 5
    while fake_console.state()["engine"]["reregister_requests"] < 1 and time.time() < deadline:
        time.sleep(0.05)
    assert fake_console.state()["engine"]["reregister_requests"] == 1
    assert fake_console.made["pipelines"][-1].global_requests == 1
    page.wait_for_timeout(300)
    page.screenshot(path=str(ARTIFACTS / "console_test.png"))
    page.click("#btn-stop")
    wait_js(page, "window.safearStats.telemetry.session === null")
    assert fake_console.state()["session"]["active"] is None

    # pause: no new frames -> NO DATA on the gauges and over both eyes (the page decides, within stale_ms)
    page.click("#btn-pause")
    within_s = STALE_MS / 1000 + 1.0  # stale_ms + the page's 50 ms tick, with room for a loaded machine
    wait_js(page, "window.safearStats.gauges.psm1.mm === null && window.safearStats.gauges.psm2.mm === null", within_s, 0.02)
    wait_js(page, "window.safearStats.stale.left && window.safearStats.stale.right", within_s)
    assert fake_console.state()["engine"]["state"] == "paused"
    assert page.locator("#gauge-psm1").get_attribute("data-state") == "nodata"
    assert "NO DATA" in page.locator("#gauge-psm2 .gauge-value").inner_text()
    page.click("#btn-pause")  # now "Resume"
    wait_js(page, "window.safearStats.gauges.psm1.mm !== null")
    assert fake_console.state()["engine"]["state"] == "running"
    assert not errors, errors
    page.close()


def _open(browser, url, path):
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.goto(url + path)
    wait_js(page, "window.safearStats && window.safearStats.video.sides.left && window.safearStats.video.sides.left.frames > 5")
    return page


def test_four_clients_keep_frame_rate_and_closing_one_does_not_disturb(browser, fake_console):
    # An operator console with the 3D scene, a second operator console, the surgeon's stereo viewer and a
    # second monitor. Only one page renders the 3D scene: four software-rendered WebGL views would measure
    # this CPU-only machine's rasteriser, not the console.
    paths = ["/?scene=on", "/?scene=off", "/surgeon?eyes=stereo", "/surgeon"]
    pages = [_open(browser, fake_console.url, p) for p in paths]
    snaps = measure(pages, 4.0)
    for path, s in zip(paths, snaps):
        _report(f"4 clients: {path}", s)
    for s in snaps:
        assert s["window_fps"] >= MIN_FPS and s["latency"]["p95"] <= MAX_P95_MS and s["video"]["seqErrors"] == 0
    assert fake_console.state()["clients"]["video"] == 4

    # close the second operator console halfway through a measurement: the others draw on without a gap
    rest, rest_paths = [pages[0], *pages[2:]], [paths[0], *paths[2:]]
    snaps = measure(rest, 4.0, during=pages[1].close)
    for path, s in zip(rest_paths, snaps):
        _report(f"closing one of 4 mid-window: {path}", s)
    for s in snaps:
        assert s["window_fps"] >= MIN_FPS and s["latency"]["p95"] <= MAX_P95_MS
        assert s["video"]["connected"] and s["video"]["connects"] == 1 and s["video"]["seqErrors"] == 0
        assert s["max_gap_ms"] < (250.0 if QUIET_MACHINE else 1500.0)
    deadline = time.time() + 5
    while fake_console.state()["clients"]["video"] != 3 and time.time() < deadline:
        time.sleep(0.05)
    assert fake_console.state()["clients"]["video"] == 3
    for p in rest:
        p.close()


def test_operator_shows_errors_of_the_calibration_in_use(browser, cfg, browser_static, tmp_path):
    """Issue 5: the console shows the calibration errors (E_cam, E_hand-hand, E_hand-eye) and when each was
    measured, as read from the calibration file."""
    from console_fakes import fake_factories

    from pipeline.geometry.calibration import StereoCalibration

    src_f, pipe_f, _ = fake_factories()
    truth = src_f("fake", cfg).calibration
    path = tmp_path / "calibration.json"
    dataclasses.replace(
        truth, source="safear calibrate all", errors={"e_cam_px": 0.4137, "e_hand_hand_mm": 0.826, "e_hand_eye_px": 1.2894},
        measured_at={"camera": "2026-12-01T09:30:00", "hand_hand": "2026-12-01T09:41:00"},
    ).save(path)
    measured = StereoCalibration.load(path)

    def source_factory(spec, c):
        src = src_f(spec, c)
        src.calibration = measured
        return src

    console = LiveConsole(cfg.updated({"camera": {"calibration": str(path)}}), port=free_port(),
                          static_dir=browser_static, source_factory=source_factory, pipeline_factory=pipe_f,
                          viser_on=False).start()
    page = browser.new_page(viewport={"width": 1600, "height": 1000})
    try:
        page.goto(console.url + "/")
        wait_js(page, "document.getElementById('c-cam').textContent.startsWith('0.41')", 10.0)
        assert page.locator("#c-source").inner_text().split("\n") == ["safear calibrate all", "calibration.json"]
        assert page.locator("#c-source small").get_attribute("title") == str(path)
        # the page shows local time; no time zone in the stamps above, so local time it is
        assert page.locator("#c-cam").inner_text().split("\n") == ["0.41 px", "measured 2026-12-01 09:30"]
        assert page.locator("#c-hh").inner_text().split("\n") == ["0.83 mm", "measured 2026-12-01 09:41"]
        assert page.locator("#c-he").inner_text().split("\n") == ["1.29 px", "measured: time unknown"]
        assert page.evaluate("window.safearStats.telemetry.calibration.errors.e_hand_eye_px") == 1.2894
        page.locator("#card-calibration").screenshot(path=str(ARTIFACTS / "calibration_card_test.png"))
    finally:
        page.close()
        console.stop()


def test_login_flow_on_an_exposed_console(browser, console_cfg, browser_static):
    """As on an exposed host (--host 0.0.0.0): the page sends the browser to /login (issue 16: viewing needs a
    credential too); a wrong token is refused; the viewer's token shows the console but Pause answers 403;
    /login#token=<operator token> (what `safear serve` prints) logs in at once and actions work; a request
    without a credential is still refused."""
    import httpx
    from console_fakes import fake_factories

    from server.auth import AuthPolicy

    src_f, pipe_f, _ = fake_factories()
    console = LiveConsole(console_cfg, port=free_port(), static_dir=browser_static, source_factory=src_f,
                          pipeline_factory=pipe_f, viser_on=False,
                          auth=AuthPolicy(token="tok-e2e-123", loopback=False, viewer_token="tok-e2e-viewer")).start()
    page = browser.new_page(viewport={"width": 1600, "height": 1000})
    try:
        page.goto(console.url + "/")
        page.wait_for_url("**/login?next=*", timeout=10000)
        page.fill("#token", "wrong")
        page.click("#btn-login")
        page.wait_for_function("document.getElementById('login-status').textContent.includes('wrong token')", timeout=5000)
        page.fill("#token", "tok-e2e-viewer")
        page.click("#btn-login")
        wait_js(page, "window.safearStats && window.safearStats.video.sides.left && window.safearStats.video.sides.left.frames > 3")
        assert "/login" not in page.url
        page.click("#btn-pause")
        page.wait_for_function("document.getElementById('toast').textContent.includes('not enough')", timeout=5000)
        assert console.state()["engine"]["paused"] is False
        cookies = {c["name"]: c for c in page.context.cookies()}
        assert cookies["safear_session"]["httpOnly"] and cookies["safear_session"]["sameSite"] == "Strict"
        assert page.evaluate("document.cookie") == ""  # the page's scripts cannot read the session
        page.close()

        # the URL that `safear serve` prints: /login#token=... logs in and removes the token from the address bar
        page = browser.new_page()
        page.goto(console.url + "/login#token=tok-e2e-123")
        wait_js(page, "window.safearStats && !location.href.includes('token')", 10.0)
        page.wait_for_function("document.getElementById('btn-pause').textContent === 'Pause'", timeout=5000)
        page.click("#btn-pause")
        deadline = time.time() + 5
        while not console.state()["engine"]["paused"] and time.time() < deadline:
            time.sleep(0.05)
        assert console.state()["engine"]["paused"] is True
        assert not page.locator("#card-token").is_visible()
        # and a request without a credential is still refused
        assert httpx.post(console.url + "/api/pause", timeout=5).status_code == 401
    finally:
        page.close()
        console.stop()


def test_gauges_show_no_data_when_frames_arrive_but_are_too_old(browser, cfg, browser_static):
    """Frames keep coming, but each is older than server.stale_ms by the time it is shown (a pipeline that
    takes 300 ms > 200 ms): the page shows NO DATA on the gauges and over the images, not stale numbers."""
    from console_fakes import fake_factories

    assert cfg.server.stale_ms == 200
    src_f, pipe_f, _ = fake_factories(delay_s=0.3)
    console = LiveConsole(cfg, port=free_port(), static_dir=browser_static, source_factory=src_f,
                          pipeline_factory=pipe_f, viser_on=False).start()
    page = browser.new_page(viewport={"width": 1600, "height": 1000})
    try:
        page.goto(console.url + "/")
        wait_js(page, "window.safearStats && window.safearStats.telemetry.frames > 3 "
                      "&& window.safearStats.video.sides.left && window.safearStats.video.sides.left.frames > 3", 15.0)
        n0 = page.evaluate("window.safearStats.telemetry.frames")
        readings = []
        for _ in range(20):  # 1 s, sampled every 50 ms like the page's own safety tick
            readings.append(page.evaluate("[window.safearStats.gauges.psm1, window.safearStats.gauges.psm2, "
                                          "window.safearStats.stale, window.safearStats.telemetry.distancesMm]"))
            page.wait_for_timeout(50)
        assert page.evaluate("window.safearStats.telemetry.frames") > n0  # frames did arrive
        for psm1, psm2, stale, dist in readings:
            assert psm1["mm"] is None and psm2["mm"] is None and psm1["reason"].startswith("stale"), (psm1, psm2)
            assert stale == {"left": True, "right": True}
            assert dist is None or dist["psm1"] is not None  # the server did send a distance; the page held it back
        assert "NO DATA" in page.locator("#gauge-psm1 .gauge-value").inner_text()
    finally:
        page.close()
        console.stop()


def test_surgeon_view_control_modality_and_stereo(browser, fake_console):
    page = browser.new_page(viewport={"width": 1280, "height": 720})
    page.goto(fake_console.url + "/surgeon")
    wait_js(page, "window.safearStats && window.safearStats.video.sides.left && window.safearStats.video.sides.left.frames > 5")
    snap = measure([page], 2.0)[0]
    _report("surgeon mono (AR)", snap)
    assert snap["video"]["sides"]["left"]["plain"] is False and snap["gauges"]["psm2"]["mm"] is not None
    # A fresh reading: the page's dial steps aside for the dial burnt into the image (the same frame's value)...
    dial = page.locator("#eye-left .hud.left .gauge")
    assert dial.get_attribute("data-state") == "image" and not dial.is_visible()
    page.screenshot(path=str(ARTIFACTS / "surgeon_test.png"))
    # ...and covers it with NO DATA once the frames stop (pause), within stale_ms and the 50 ms check.
    import httpx

    assert httpx.post(fake_console.url + "/api/pause", timeout=5).status_code == 200
    wait_js(page, "window.safearStats.gauges.psm2.mm === null && window.safearStats.stale.left",
            STALE_MS / 1000 + 1.0, 0.02)
    assert dial.get_attribute("data-state") == "nodata" and dial.is_visible()
    assert "NO DATA" in dial.locator(".dial-value").text_content()
    assert httpx.post(fake_console.url + "/api/resume", timeout=5).status_code == 200
    wait_js(page, "window.safearStats.gauges.psm2.mm !== null && !window.safearStats.stale.left")
    assert dial.get_attribute("data-state") == "image"

    import httpx

    r = httpx.post(fake_console.url + "/api/session/start",
                   json={"subject_id": "S9", "modality": "control", "round": 1}, timeout=5)
    assert r.status_code == 200
    wait_js(page, "window.safearStats.video.sides.left.plain === true && window.safearStats.gauges.hidden === true")
    assert not page.locator("#eye-left .hud.left .gauge").is_visible()
    assert page.evaluate("window.safearStats.gauges.psm1.mm") is None
    assert page.locator("#footer").inner_text().startswith("CONTROL")
    # distances are still computed and handed on (the operator and the logger get them)
    dist = wait_js(page, "window.safearStats.telemetry.distancesMm")
    assert dist["psm1"] is not None and 0 < dist["psm1"] < 60 and dist["psm2"] is not None
    assert fake_console.state()["session"]["active"]["modality"] == "control"
    page.screenshot(path=str(ARTIFACTS / "surgeon_control_test.png"))
    httpx.post(fake_console.url + "/api/session/stop", timeout=5)
    wait_js(page, "window.safearStats.video.sides.left.plain === false && window.safearStats.gauges.hidden === false")

    page.keyboard.press("s")  # side-by-side stereo
    wait_js(page, "window.safearStats.video.sides.right && window.safearStats.video.sides.right.frames > 5")
    snap = measure([page], 2.0)[0]
    _report("surgeon stereo (AR)", snap)
    assert snap["window_fps"] >= MIN_FPS
    wait_js(page, "!window.safearStats.stale.left && !window.safearStats.stale.right", 5.0)
    page.close()


@pytest.mark.slow
def test_page_survives_server_restart(browser, console_cfg, browser_static):
    cfg = console_cfg
    from console_fakes import fake_factories

    port = free_port()
    src_f, pipe_f, _ = fake_factories()
    console = LiveConsole(cfg, port=port, static_dir=browser_static, source_factory=src_f, pipeline_factory=pipe_f).start()
    page, errors = _open_operator(browser, console.url, "/?scene=on")
    before = page.evaluate("window.safearStats.video.connects")
    console.stop()
    wait_js(page, "!window.safearStats.video.connected", 5.0)
    wait_js(page, "window.safearStats.gauges.psm1.mm === null && window.safearStats.stale.left", STALE_MS / 1000 + 1.0)
    time.sleep(1.0)
    src_f, pipe_f, _ = fake_factories()
    console = LiveConsole(cfg, port=port, static_dir=browser_static, source_factory=src_f, pipeline_factory=pipe_f).start()
    t_up = time.time()
    try:
        wait_js(page, f"window.safearStats.video.connects > {before} && window.safearStats.telemetry.connected", 15.0)
        t_reconnected = time.time() - t_up
        page.evaluate("window.safearStats.reset()")
        wait_js(page, "window.safearStats.video.sides.left.frames > 10 && window.safearStats.gauges.psm1.mm !== null", 10.0)
        assert page.evaluate("window.safearStats.video.seqErrors") == 0
        # the 3D view reconnects too (viser's client, through the /viser proxy to the new viser server)
        deadline = time.time() + 20
        while console.state()["clients"]["viser"] < 1 and time.time() < deadline:
            time.sleep(0.2)
        print(f"\n[restart] page reconnected {t_reconnected:.1f} s after the server was back; 3D view "
              f"{'reconnected' if console.state()['clients']['viser'] else 'NOT reconnected'}; {load_text()}")
        assert console.state()["clients"]["viser"] >= 1 and page.evaluate("window.safearStats.sceneReloads") >= 1
        assert not errors, errors
    finally:
        page.close()
        console.stop()


@pytest.mark.slow
def test_real_pipeline_console(browser, console_cfg, browser_static):
    """The acceptance measurement: the real pipeline on the simulated source, 1 and then 4 browser clients.
    Prints FPS and capture-to-display latency (and the load average); saves console.png (default page),
    console_3d.png (3D view forced on) and surgeon.png.
    Asserts the acceptance bar with SAFEAR_QUIET_MACHINE=1, else only that frames keep coming in order."""
    try:
        from pipeline.runner import build_pipeline  # noqa: F401
        from pipeline.sources.sim import SimSource  # noqa: F401
    except ImportError as exc:
        pytest.skip(f"real pipeline not available: {exc}")
    min_fps, max_p95 = perf_bounds("real")
    # On a loaded machine the real pipeline's frames are routinely ~1 s old when shown, so the page (rightly)
    # shows NO DATA; there the screenshots are taken with a 3 s stale_ms to show the live console.
    run_cfg = console_cfg if QUIET_MACHINE else console_cfg.updated({"server": {"stale_ms": 3000}})
    console = LiveConsole(run_cfg, port=free_port(), static_dir=browser_static, source="sim").start()
    pages = []
    try:
        deadline = time.time() + 180  # the first frame runs global registration
        while console.state()["engine"]["frames"] < 5:
            assert time.time() < deadline, f"no frames from the real pipeline: {console.state()['engine']}"
            time.sleep(0.5)
        # one operator console without the 3D view: on this GPU-less machine the software-rendered 3D view
        # costs the browser most of a core (viser renders continuously while the scene updates)
        plain = _open(browser, console.url, "/?scene=off")
        try:
            wait_js(plain, "window.safearStats.video.sides.left.frames > 10", 60)
            frames0 = console.state()["engine"]["frames"]
            snap = measure([plain], 6.0)[0]
            _capacity("real pipeline, 1 client without 3D", snap, console.state()["engine"]["frames"] - frames0)
            _report("real pipeline, 1 client (operator, ?scene=off)", snap, (min_fps, max_p95))
            assert snap["video"]["seqErrors"] == 0
            assert snap["window_fps"] >= min_fps and snap["latency"]["p95"] <= max_p95
        finally:
            plain.close()

        # the default operator console: on this GPU-less machine its 3D view starts paused (software WebGL
        # would take 1.5 of the 2 cores); measured first as the default page, then with the 3D view forced on
        # (printed for the record, not asserted: that measures Chromium's software rasteriser)
        pages.append(_open(browser, console.url, "/"))
        page = pages[0]
        assert page.evaluate("window.safearStats.scene") == "paused"
        wait_js(page, "window.safearStats.video.sides.left.frames > 10", 60)
        frames0 = console.state()["engine"]["frames"]
        snap = measure([page], 8.0)[0]
        engine = console.state()["engine"]
        print(f"\n[real pipeline] pipeline {engine['fps']:.1f} fps, process {engine['process_ms']} ms, "
              f"sim fetch {engine['fetch_ms']} ms, dropped {engine['dropped']}; {load_text()}")
        _capacity("real pipeline, 1 client", snap, engine["frames"] - frames0)
        _report("real pipeline, 1 client (operator, default page: 3D paused)", snap, (min_fps, max_p95))
        page.screenshot(path=str(ARTIFACTS / "console.png"))
        assert snap["video"]["seqErrors"] == 0 and math.isfinite(snap["latency"]["p95"])
        assert snap["window_fps"] >= min_fps and snap["latency"]["p95"] <= max_p95

        forced = _open(browser, console.url, "/?scene=on")
        try:
            wait_js(forced, "window.safearStats.video.sides.left.frames > 10", 60)
            forced.frame_locator("#scene").locator("canvas").first.wait_for(timeout=20000)
            snap3d = measure([forced], 6.0)[0]
            _report("real pipeline, 1 client (operator with the 3D view forced on, software WebGL; not asserted)",
                    snap3d, (min_fps, max_p95))
            _hide_scene_notices(forced, panel=False)
            forced.wait_for_timeout(500)
            forced.screenshot(path=str(ARTIFACTS / "console_3d.png"))
            assert snap3d["video"]["seqErrors"] == 0
        finally:
            forced.close()

        paths = ("/", "/?scene=off", "/surgeon?eyes=stereo", "/surgeon")
        for path in paths[1:]:
            pages.append(_open(browser, console.url, path))
        frames0 = console.state()["engine"]["frames"]
        snaps = measure(pages, 8.0)
        engine = console.state()["engine"]
        _capacity("real pipeline, 4 clients", snaps[0], engine["frames"] - frames0)
        print(f"\n[real pipeline, 4 clients] pipeline {engine['fps']:.1f} fps, process {engine['process_ms']} ms, "
              f"sim fetch {engine['fetch_ms']} ms; {load_text()}")
        for path, s in zip(paths, snaps):
            _report(f"real pipeline, 4 clients: {path}", s, (min_fps, max_p95))
        pages[3].screenshot(path=str(ARTIFACTS / "surgeon.png"))
        for s in snaps:
            assert s["video"]["seqErrors"] == 0
            assert s["window_fps"] >= min_fps and s["latency"]["p95"] <= max_p95

        # close the second operator console halfway through a measurement: the other three draw on
        closing = pages.pop(1)
        snaps = measure(pages, 6.0, during=closing.close)
        for path, s in zip((paths[0], *paths[2:]), snaps):
            _report(f"real pipeline, closing one of 4 mid-window: {path}", s, (min_fps, max_p95))
        for s in snaps:
            assert s["video"]["seqErrors"] == 0 and s["video"]["connects"] == 1
            assert s["window_fps"] >= min_fps and s["latency"]["p95"] <= max_p95
    finally:
        for p in pages:
            p.close()
        console.stop()
