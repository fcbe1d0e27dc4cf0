"""The page's distance -> beep mapping (web/js/sound.js ``beepPlan``, ``contactLevel``), run in Node when it is
installed (no npm packages needed)."""

from __future__ import annotations

import json
import shutil
import subprocess

import pytest

from server.build_web import WEB_DIR

NODE = shutil.which("node")
pytestmark = pytest.mark.skipif(NODE is None, reason="node is not installed")


def run_sound(body: str) -> object:
    script = (f'const s = await import("{(WEB_DIR / "js" / "sound.js").as_uri()}");\n'
              f"const out = (() => {{ {body} }})();\nconsole.log(JSON.stringify(out));\n")
    proc = subprocess.run([NODE, "--input-type=module", "-e", script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_beep_rate_and_pitch_rise_as_distance_falls():
    out = run_sound("return [40, 30, 29.9, 17.5, 5, 4.9].map((mm) => s.beepPlan(mm, 'clear'));")
    far, edge, start, mid, at_danger, under = out
    assert far["mode"] == "silent" and edge["mode"] == "silent"  # beyond the 30 mm risk area: quiet
    assert start["mode"] == "beep" and start["periodMs"] == pytest.approx(1000 - 0.1 / 25 * 880, abs=1e-6)
    # linear between (30 mm, 1000 ms) and (5 mm, 120 ms): 17.5 mm is half way
    assert mid["periodMs"] == pytest.approx(560) and mid["freqHz"] == pytest.approx((440 + 1320) / 2)
    assert at_danger["periodMs"] == pytest.approx(120) and at_danger["freqHz"] == pytest.approx(1320)
    assert under == {"mode": "continuous", "periodMs": 0, "freqHz": 1320, "why": "danger"}
    periods = [p["periodMs"] for p in (start, mid, at_danger)]
    assert periods == sorted(periods, reverse=True)


def test_no_data_is_silent_and_labelled_warning_is_urgent():
    out = run_sound("""return {
      none: s.beepPlan(null, 'clear'), nan: s.beepPlan(NaN, 'clear'), nd: s.beepPlan(10, 'no_data'),
      warn: s.beepPlan(25, 'warning'), control: s.beepPlan(3, 'control'),
      lv: [s.contactLevel({psm1: {contact: {level: 'warning'}}}, 'psm1', {mm: 12}),
           s.contactLevel({psm1: {contact: {level: 'warning'}}}, 'psm1', {mm: null}),
           s.contactLevel({psm1: {}}, 'psm1', {mm: 12})],
    };""")
    for k in ("none", "nan", "nd"):
        assert out[k] == {"mode": "silent", "periodMs": None, "freqHz": None, "why": "no data"}
    assert out["warn"] == {"mode": "beep", "periodMs": 120, "freqHz": 1320, "why": "warning"}
    assert out["control"]["mode"] == "silent" and out["control"]["why"] == "control"
    # a warning is sounded only while the gauge shows a value; a stale reading is NO DATA whatever came before
    assert out["lv"] == ["warning", "no_data", "clear"]
