"""The contact line under each gauge in the overlay: time to contact and the warning state.

A strip as wide as the gauge panel, just below it:
- warning: red strip, "WARNING TTC 0.4 s" ("WARNING < 0.5 cm" when the distance rule fired, "WARNING" while
  the hysteresis holds it);
- clear: dark strip, "TTC 1.8 s" while closing, "TTC -" otherwise;
- NO DATA (distance unknown or stale): grey strip, "TTC NO DATA" - never a number, never the clear look.
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.distance.contact import ContactState

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_RED = (0, 0, 255)
_GREY = (160, 160, 160)
_WHITE = (240, 240, 240)


def contact_text(state: ContactState | None, *, danger_m: float = 0.005) -> tuple[str, str]:
    """(text, kind) for a state; kind is "warning", "clear" or "no_data"."""
    if state is None or state.level == "no_data":
        return "TTC NO DATA", "no_data"
    ttc = "-" if state.ttc_s is None else f"{state.ttc_s:.1f} s" if state.ttc_s < 10 else "> 10 s"
    if state.level == "warning":
        if state.reason == "distance":
            return f"WARNING < {danger_m * 100:.1f} cm", "warning"
        if state.ttc_s is None:  # held on by the hysteresis
            return "WARNING", "warning"
        return f"WARNING TTC {ttc}", "warning"
    return f"TTC {ttc}", "clear"


def draw_contact_badge(
    image: np.ndarray, rect: tuple[int, int, int, int], state: ContactState | None, *, danger_m: float = 0.005
) -> None:
    """Draw the strip below the gauge panel ``rect`` = (x, y, w, h) px into ``image`` (BGR uint8, in place)."""
    x, y, w, h = rect
    H, W = image.shape[:2]
    text, kind = contact_text(state, danger_m=danger_m)
    sh = max(12, h // 5)
    y0, y1 = min(H, y + h + 2), min(H, y + h + 2 + sh)
    x0, x1 = max(0, x), min(W, x + w)
    if y1 <= y0 or x1 <= x0:
        return
    roi = image[y0:y1, x0:x1]
    if kind == "warning":
        roi[:] = (roi.astype(np.float32) * 0.3 + np.array(_RED, np.float32) * 0.7).astype(np.uint8)
        colour = _WHITE
    else:
        roi[:] = (roi.astype(np.float32) * 0.35).astype(np.uint8)
        colour = _GREY if kind == "no_data" else _WHITE
    fs = 0.4 * sh / 14.0
    (tw, th), _ = cv2.getTextSize(text, _FONT, fs, 1)
    if tw > (x1 - x0) - 6:  # fit the panel's width
        fs *= ((x1 - x0) - 6) / tw
        (tw, th), _ = cv2.getTextSize(text, _FONT, fs, 1)
    cv2.putText(image, text, (x0 + max(2, (x1 - x0 - tw) // 2), y0 + (sh + th) // 2), _FONT, fs, colour, 1,
                cv2.LINE_AA)
