"""Acceptance of issue 19 in real headless Chromium: label 5 in-vivo frames on the label page with the assisted
fill driven by synthetic strokes from the reference masks, fine-tune, switch the live segmenter.

Printed: the live segmenter's Dice on the other 15 frames before / after (agreement with the paper group's UNet
masks, not ground truth), the console's frame rate during the fine-tune vs without (same run), the time from
"Fine-tune" to "Use these weights" done, and seconds of interaction per frame with the assisted fill vs the
brush alone on the same frames (strokes replayed with real pointer events at ``POINTER_SPEED_PX_S``, plus
``PER_STROKE_S`` of aiming per stroke; both measured by the page from the first stroke).
"""

from __future__ import annotations

import base64
import os
import statistics
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "labels"))  # label_fakes

from console_live import ARTIFACTS, QUIET_MACHINE, LiveConsole, free_port, load_text, wait_js  # noqa: E402

INVIVO = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "dvrk-invivo"
LABELLED = (0, 4, 8, 12, 16)
"""Indices (time order) of the 5 frames labelled; the other 15 are scored."""


def _dice(a: np.ndarray, b: np.ndarray) -> float:
    s = int(a.sum()) + int(b.sum())
    return 1.0 if s == 0 else 2.0 * int((a & b).sum()) / s


def _live_dice(console, frames) -> float:
    seg = console.app.state.labels.switch.current().segmenter
    return float(np.mean([_dice(seg(img), ref) for _, img, ref in frames]))


def _replay(page, strokes, *, speed: float, per_stroke: float) -> None:
    """Draw ``strokes`` on the page's overlay canvas with real pointer events at ``speed`` image px/s."""
    box = page.eval_on_selector("#overlay", "c => { const r = c.getBoundingClientRect(); return [r.left, r.top, r.width, r.height, c.width, c.height]; }")
    left, top, cw, ch, iw, ih = box
    sx, sy = cw / iw, ch / ih
    for s in strokes:
        pts = np.asarray(s.points, float)
        time.sleep(per_stroke)
        page.mouse.move(left + pts[0, 0] * sx, top + pts[0, 1] * sy)
        page.mouse.down()
        t_next = time.perf_counter()
        for a, b in zip(pts[:-1], pts[1:]):
            # One driver call per segment (Playwright interpolates ``steps`` moves, one per ~10 px); then wait
            # until the segment's time at the labeller's speed has passed (a loaded machine may be behind it).
            page.mouse.move(left + b[0] * sx, top + b[1] * sy, steps=max(1, int(np.linalg.norm(b - a) / 10)))
            t_next += np.linalg.norm(b - a) / speed
            delay = t_next - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        page.mouse.up()


def _page_mask(page) -> np.ndarray:
    b64 = page.evaluate("safearLabel.maskPng()")
    return cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_GRAYSCALE) > 0


def _fps_samples(loop, seconds: float, stop: threading.Event | None = None) -> list[float]:
    out = []
    end = time.time() + seconds
    while time.time() < end and not (stop is not None and stop.is_set()):
        time.sleep(0.5)
        out.append(loop.fps())
    return out


def _log(t0: float, what: str) -> None:
    print(f"  [{time.time() - t0:6.1f} s] {what}", flush=True)


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_label_finetune_switch_in_the_browser(browser, console_cfg, browser_static, tmp_path):
    if not (INVIVO / "left").is_dir():
        pytest.skip(f"in-vivo data not found at {INVIVO} (../shared/data/dvrk-invivo)")
    from label_fakes import invivo_factories, invivo_frames
    from pipeline.tools.label.strokes import PER_STROKE_S, POINTER_SPEED_PX_S, assisted_strokes, brush_strokes

    frames = invivo_frames(INVIVO)
    assert len(frames) == 20
    labelled = [frames[i] for i in LABELLED]
    scored = [f for i, f in enumerate(frames) if i not in LABELLED]
    cfg = console_cfg.updated({
        "labels": {"root": str(tmp_path / "labels"), "models": str(tmp_path / "models"), "epochs": 8,
                   "patches_per_epoch": 64, "batch": 16},
        "segmentation": {"method": "unet", "unet_weights": ""},
    })
    src_f, pipe_f, made = invivo_factories(frames, fps=15.0)
    console = LiveConsole(cfg, port=free_port(), static_dir=browser_static, source="frames:dvrk-invivo",
                          source_factory=src_f, pipeline_factory=pipe_f, viser_on=False).start()
    try:
        deadline = time.time() + 30
        while console.loop.latest is None and time.time() < deadline:
            time.sleep(0.1)
        dice_before = _live_dice(console, scored)
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.goto(f"{console.url}/label.html")
        wait_js(page, "window.safearLabel && window.safearLabel.ready")
        time.sleep(2.0)  # the pool sees every frame (20 frames at 15 fps)

        def pool_id(frame_no: int) -> str:
            sug = page.evaluate("safearLabel.api('GET', '/api/labels/suggest?n=24')")
            ids = {s["frame_id"]: s["pool"] for s in sug["suggestions"]}
            assert frame_no in ids, (frame_no, sorted(ids))
            return ids[frame_no]

        brush_s, brush_dice, assist_s, assist_dice = [], [], [], []
        t0 = time.time()
        for n, img, ref in labelled:
            _log(t0, f"frame {n}: brush alone")
            # Brush alone (not saved): cover the reference mask with brush rows.
            page.evaluate(f"safearLabel.captureFromPool('{pool_id(n)}')")
            wait_js(page, f"safearLabel.state.capture && safearLabel.state.capture.frame_id === {n}")
            bs = brush_strokes(ref)
            page.keyboard.press("b")
            page.evaluate(f"safearLabel.setBrush({bs[0].radius if bs else 4})")
            _replay(page, bs, speed=POINTER_SPEED_PX_S, per_stroke=PER_STROKE_S)
            brush_s.append(page.evaluate("(performance.now() - safearLabel.state.interaction.start) / 1000"))
            brush_dice.append(_dice(_page_mask(page), ref))
            _log(t0, f"frame {n}: brush {brush_s[-1]:.1f} s, Dice {brush_dice[-1]:.3f}; assisted fill")
            # Assisted fill on the same frame, saved.
            page.evaluate(f"safearLabel.captureFromPool('{pool_id(n)}')")
            wait_js(page, f"safearLabel.state.capture && safearLabel.state.capture.frame_id === {n} && "
                          "safearLabel.state.interaction.start === null")
            strokes, reach = assisted_strokes(ref)
            page.keyboard.press("g")
            page.evaluate(f"safearLabel.setBrush({max(1, round(strokes[0].radius))}); safearLabel.setReach({round(reach)})")
            before = page.evaluate("safearLabel.stats.assistCalls")
            _replay(page, strokes, speed=POINTER_SPEED_PX_S, per_stroke=PER_STROKE_S)
            wait_js(page, f"safearLabel.stats.assistCalls >= {before + len(strokes)} && safearLabel.state.busy === 0",
                    timeout_s=60)
            errors = page.evaluate("safearLabel.stats.errors")
            assert not errors, errors
            saved = page.evaluate("safearLabel.stats.saved.length")
            page.keyboard.press("s")
            wait_js(page, f"safearLabel.stats.saved.length > {saved}", timeout_s=30)
            rec = page.evaluate("safearLabel.stats.saved[safearLabel.stats.saved.length - 1]")
            assist_s.append(rec["interaction_s"])
            key = rec["key"]
            _, stored = console.app.state.labels.store.read(key)
            assist_dice.append(_dice(stored, ref))
            _log(t0, f"frame {n}: assisted {assist_s[-1]:.1f} s, Dice {assist_dice[-1]:.3f}, saved {key}")
        assert len(console.app.state.labels.store) == 5
        gc_ms = page.evaluate("safearLabel.stats.assistMs")
        page.screenshot(path=str(ARTIFACTS / "label_page.png"))

        # The console's frame rate without and during the fine-tune (same run, same page open).
        fps_without = _fps_samples(console.loop, 10.0)
        t_train = time.time()
        page.click("#train")
        wait_js(page, "safearLabel.training && safearLabel.training.state === 'running'", timeout_s=60)
        done = threading.Event()
        samples: list[float] = []
        sampler = threading.Thread(target=lambda: samples.extend(_fps_samples(console.loop, 900, done)))
        sampler.start()
        try:
            wait_js(page, "safearLabel.training && safearLabel.training.state !== 'running'", timeout_s=900, step_s=1.0)
        finally:
            done.set()
            sampler.join()
        train = page.evaluate("safearLabel.training")
        assert train["state"] == "ready", train
        model_id = train["id"]
        wait_js(page, f"document.querySelector('[data-use=\"{model_id}\"]')", timeout_s=20)
        page.click(f"[data-use=\"{model_id}\"]")
        wait_js(page, f"safearLabel.inUse && safearLabel.inUse.name === '{model_id}'", timeout_s=60)
        t_use = time.time() - t_train
        frames_before = console.loop.latest.seq
        time.sleep(1.0)
        assert console.loop.latest.seq > frames_before  # the loop kept running through the swap
        dice_after = _live_dice(console, scored)
        prog = train["progress"] or {}
        f_wo, f_tr = statistics.median(fps_without), statistics.median(samples) if samples else 0.0
        page.screenshot(path=str(ARTIFACTS / "label_page_after.png"))
        print(
            f"\nissue 19 acceptance ({load_text()}):"
            f"\n  live segmenter Dice on the other 15 in-vivo frames (agreement with the paper's UNet masks): "
            f"before {dice_before:.3f} (unet_sim.pt), after {dice_after:.3f} ({model_id}: {prog.get('steps')} steps, "
            f"best val Dice {prog.get('best_val_dice')})"
            f"\n  console fps: without training {f_wo:.1f}, during training {f_tr:.1f} "
            f"({100 * f_tr / max(f_wo, 1e-6):.0f} %)"
            f"\n  Fine-tune -> Use these weights done: {t_use:.1f} s (training {train.get('elapsed_s')} s)"
            f"\n  interaction per frame: assisted {np.mean(assist_s):.1f} s (Dice {np.mean(assist_dice):.3f}), "
            f"brush alone {np.mean(brush_s):.1f} s (Dice {np.mean(brush_dice):.3f}); GrabCut median "
            f"{statistics.median(gc_ms):.0f} ms"
        )
        assert dice_after > dice_before + 0.05
        assert np.mean(assist_s) < np.mean(brush_s)
        assert t_use < 600
        assert f_tr >= (0.8 if QUIET_MACHINE else 0.4) * f_wo
    finally:
        console.stop()
        console.app.state.labels.close()


def test_label_page_tools_undo_redo_and_shortcuts(browser, console_cfg, browser_static, tmp_path):
    """The page's own tools on a console with fakes (a red band as the vessel, colour segmenter live): capture
    (Space), brush (B) / eraser (E) / polygon (P + Enter), brush size ([ ]), undo / redo (Ctrl+Z, Ctrl+Y,
    Ctrl+Shift+Z), the segmenter's mask (M), the assisted box (X), save (S) - the stored mask is the page's."""
    from label_fakes import seg_factories, vessel_truth

    cfg = console_cfg.updated({"labels": {"root": str(tmp_path / "labels"), "models": str(tmp_path / "models")},
                               "segmentation": {"method": "colour"}})
    src_f, pipe_f, _ = seg_factories()
    console = LiveConsole(cfg, port=free_port(), static_dir=browser_static, source="fake:15",
                          source_factory=src_f, pipeline_factory=pipe_f, viser_on=False).start()
    try:
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        page.goto(f"{console.url}/label.html")
        wait_js(page, "window.safearLabel && window.safearLabel.ready")
        page.keyboard.press(" ")
        wait_js(page, "safearLabel.state.capture !== null")
        cap = page.evaluate("safearLabel.state.capture")
        count = "safearLabel.state.mask.reduce((a, v) => a + v, 0)"
        left, top, cw, ch = page.eval_on_selector("#overlay", "c => { const r = c.getBoundingClientRect(); return [r.left, r.top, r.width, r.height]; }")
        sx, sy = cw / 640, ch / 360

        def drag(points):
            page.mouse.move(left + points[0][0] * sx, top + points[0][1] * sy)
            page.mouse.down()
            for x, y in points[1:]:
                page.mouse.move(left + x * sx, top + y * sy, steps=5)
            page.mouse.up()

        page.keyboard.press("b")
        for _ in range(4):
            page.keyboard.press("]")
        assert page.evaluate("safearLabel.state.brush") == 12
        drag([(100, 100), (300, 100)])
        brushed = page.evaluate(count)
        assert abs(brushed - (200 * 24 + np.pi * 144)) < 0.1 * brushed  # a 24 px wide stroke with round caps
        page.keyboard.press("Control+z")
        assert page.evaluate(count) == 0
        page.keyboard.press("Control+y")
        assert page.evaluate(count) == brushed
        page.keyboard.press("e")
        drag([(200, 80), (200, 120)])
        erased = page.evaluate(count)
        assert brushed - erased > 400
        page.keyboard.press("Control+z")
        page.keyboard.press("Control+Shift+z")
        assert page.evaluate(count) == erased
        page.keyboard.press("p")
        for x, y in ((400, 200), (500, 200), (500, 300), (400, 300)):
            page.mouse.click(left + x * sx, top + y * sy)
        page.keyboard.press("Enter")
        assert abs(page.evaluate(count) - erased - 100 * 100) < 600
        assert page.evaluate("safearLabel.state.capture.has_prior"), cap  # the capture carries its own mask
        before = page.evaluate(count)
        page.keyboard.press("m")  # the live segmenter's mask replaces it (undoable)
        try:
            wait_js(page, f"{count} !== {before}", timeout_s=30)
        except AssertionError as exc:  # say what the page said (e.g. "no segmenter mask for this frame")
            said = page.evaluate("document.querySelector('#msg').textContent")
            raise AssertionError(f"{exc}; page: {said!r}, errors {page.evaluate('safearLabel.stats.errors')}") from None
        page.evaluate("document.querySelector('#clear').click()")
        assert page.evaluate(count) == 0
        truth = vessel_truth(cap["frame_id"])
        ys, xs = np.nonzero(truth)
        page.keyboard.press("x")
        drag([(xs.min() - 15, 5), (xs.max() + 15, 355)])
        wait_js(page, "safearLabel.stats.assistCalls >= 1 && safearLabel.state.busy === 0", timeout_s=30)
        assert not page.evaluate("safearLabel.stats.errors")
        got = _page_mask(page)
        # A box around a diagonal band is mostly background (the fake's text and disc included): GrabCut still
        # finds much of the band (measured Dice 0.61); the strokes of the acceptance test do better.
        assert _dice(got, truth) > 0.4, _dice(got, truth)
        page.keyboard.press("s")
        wait_js(page, "safearLabel.stats.saved.length === 1")
        _, stored = console.app.state.labels.store.read(cap["key"])
        assert np.array_equal(stored, got)
        assert page.evaluate("document.querySelector('#m-count').textContent") in ("1", "0")
    finally:
        console.stop()
