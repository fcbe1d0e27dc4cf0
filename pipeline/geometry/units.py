"""One rule for every length a user types or a file holds: SafeAR works in metres, and a length outside the range
that is plausible for it is refused with a message that names it and asks whether it was given in millimetres.

Why a range and not just "positive": the most common unit slip is millimetres typed where metres are meant
(``--square 10`` for a 10 mm square, a hand-eye translation of 45 for 45 mm). Accepted, it gives results 1000x
off with exit code 0 (a 10 m square calibrates a stereo baseline of metres). Every length therefore comes with
the range a real set-up can have, and ``check_length_m`` is the only place that judges it, so the command-line
options, the calibration data files and the ``--hand-eye`` / ``--hand-hand`` override files say the same thing.
"""

from __future__ import annotations

import math

WORKSPACE_M = 2.0
"""Largest plausible distance, m, of any dVRK position or calibration translation from the frame it is given in
(instrument tips and RCMs in the ECM frame, the hand-eye and hand-hand translations): the robot's whole reach
is under a metre; 2 m leaves room for any set-up and is still 1000x below the same numbers read as mm."""

SQUARE_RANGE_M = (0.0002, 0.2)
"""Plausible chessboard square sides, m: 0.2 mm (micro-printed boards for endoscopes) to 20 cm."""


class UnitError(ValueError):
    """A length outside the range plausible for it (probably given in another unit); the message names it."""


def check_length_m(value: float, *, name: str, lo_m: float = 0.0, hi_m: float = WORKSPACE_M) -> float:
    """``value`` (m) if it is finite and within [lo_m, hi_m], else a ``UnitError`` that says why.

    Args:
        value: the length, m (a coordinate's magnitude, a square side, a translation's norm).
        name: what it is, as the user knows it ("--square", "hand-eye file F: translation"); starts the message.
        lo_m, hi_m: the plausible range, m, inclusive.
    Returns:
        ``float(value)``.
    Raises:
        UnitError: NaN/infinite, or outside the range; above it the message asks "is it in millimetres?"
            and gives the value converted from mm.
    """
    v = float(value)
    if not math.isfinite(v):
        raise UnitError(f"{name} is {v}; expected a length in metres")
    if v > hi_m:
        raise UnitError(
            f"{name} is {v:g} m, more than the plausible {hi_m:g} m: lengths are in metres "
            f"(is it in millimetres? {v:g} mm = {v / 1000:g} m)"
        )
    if v < lo_m:
        raise UnitError(f"{name} is {v:g} m, less than the plausible {lo_m:g} m: lengths are in metres")
    return v
