"""The instrument models in the overlay: each arm's capsules (shaft, wrist, jaws) as thin outlines in both eyes.

The gauges say how far the nearest instrument part is; this shows which part that is. Each arm's model is the
union of capsules the distance stage measured from (``pipeline/distance/instruments.py``: ``ToolDistancer
.capsules``, the cylinder RCM -> tip or a tool type's shaft + wrist + two jaws), projected into the rectified
eyes like the vessel model (pinhole ``K`` on ``T_rect_ecm``; the right eye through ``T_rrect_lrect``):

- a capsule's outline is the convex hull of its two end spheres' images (each a circle of radius f r / z about
  the projected end): its silhouette under the pinhole model to within the spheres' perspective ellipticity
  (under 1 px for an 8 mm shaft more than a few centimetres from the lens, off the image corners);
- the nearest part (the capsule the distance result's closest instrument point lies on) is drawn thicker, in
  the gauges' colour for that distance, with a dot at the closest instrument point and a line to the closest
  vessel point, i.e. the pair ``InstrumentDistance.point_on_instrument_ecm`` / ``point_on_vessel_ecm``;
- with the jaw opening unknown the swept jaws (every opening the distance assumed) are drawn as one outline,
  amber: the surgeon sees the region the gauge measures from, not a guessed opening.

Nothing is drawn for an arm without fresh kinematics (its capsules are None), on a frame whose inputs are
missing, corrupt or stale (the caller does not call), for an arm whose calibration part is missing (hand-eye:
both, hand-hand: PSM1; the outline would be drawn where the tool is not), and no nearest-part mark unless the
gauge shows that distance (``pipeline.types.gauge_shown``). Pure: arrays in, pixels drawn in place.
"""

from __future__ import annotations

from typing import Any, Sequence

import cv2
import numpy as np

from pipeline.rendering.gauges import distance_colour
from pipeline.types import InstrumentDistance, Status, gauge_shown, uncalibrated_arms

TOOL_BGR = (235, 225, 140)
"""Outline of the instrument model (light cyan: apart from the model's greens, pinks and reds)."""
SWEPT_BGR = (0, 190, 255)
"""Outline of the swept jaws when the opening is unknown (amber)."""
_CIRCLE = np.stack([np.cos(np.linspace(0, 2 * np.pi, 16, endpoint=False)),
                    np.sin(np.linspace(0, 2 * np.pi, 16, endpoint=False))], axis=1)
NEAR_M = 1e-3
"""Capsule ends nearer the camera than this (m) are not drawn (behind the lens or in it)."""


class ToolOverlay:
    """Draws the arms' instrument models into rectified images; built once per camera.

    Args:
        K: (3, 3) rectified intrinsics at the working size. size: (width, height) px.
        T_rect_ecm: (4, 4) ecm -> rectified left camera. T_rrect_lrect: (4, 4) rectified left -> right camera.
        cfg: ``OverlayConfig`` (the distance colours).
        keep_out: regions left untouched (the gauges).
    """

    def __init__(self, K: np.ndarray, size: tuple[int, int], T_rect_ecm: np.ndarray, T_rrect_lrect: np.ndarray,
                 cfg: Any, *, keep_out: Sequence[tuple[int, int, int, int]] = ()) -> None:
        self.keep_out = [tuple(int(v) for v in r) for r in keep_out]
        """(x, y, w, h) px regions never drawn over (the gauge panels and the strips under them: a gauge reads
        the same whatever instrument passes behind it)."""
        self.K = np.asarray(K, np.float64)
        self.size = (int(size[0]), int(size[1]))
        self.cfg = cfg
        T = np.asarray(T_rect_ecm, np.float64)
        self.T_cam_ecm = {"left": T, "right": np.asarray(T_rrect_lrect, np.float64) @ T}
        self._thin = max(1, int(round(self.size[0] / 640)))
        self._memo: tuple | None = None

    # ------------------------------------------------------------------ geometry
    def project(self, points_ecm: np.ndarray, eye: str = "left") -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) px and (N,) camera z, m, of (N, 3) ecm points in ``eye``; uv NaN where z <= ``NEAR_M``."""
        T = self.T_cam_ecm[eye]
        p = np.asarray(points_ecm, np.float64).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            zs = np.where(z > NEAR_M, z, np.nan)
            uv = np.stack([self.K[0, 0] * p[:, 0] / zs + self.K[0, 1] * p[:, 1] / zs + self.K[0, 2],
                           self.K[1, 1] * p[:, 1] / zs + self.K[1, 2]], axis=1)
        return uv, z

    def outlines(self, caps: Any, eye: str = "left") -> list[np.ndarray | None]:
        """Per capsule, its outline polygon (M, 2) float px in ``eye``, None when it cannot be drawn (an end
        behind the near plane, non-finite pose)."""
        return self._outlines(caps.a, caps.b, caps.radius, eye)

    def _outlines(self, a: np.ndarray, b: np.ndarray, radius: np.ndarray, eye: str) -> list[np.ndarray | None]:
        k = len(radius)
        uv, z = self.project(np.concatenate([a, b]), eye)
        f = 0.5 * (self.K[0, 0] + self.K[1, 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            r = f * np.concatenate([radius, radius]) / z                             # (2K,) px
        circles = (uv[:, None, :] + r[:, None, None] * _CIRCLE[None]).astype(np.float32)  # (2K, 16, 2)
        ok = np.isfinite(circles.reshape(2, k, -1)).all(axis=(0, 2)).tolist()
        pairs = np.concatenate([circles[:k], circles[k:]], axis=1)                  # (K, 32, 2)
        return [cv2.convexHull(pairs[i]).reshape(-1, 2) if ok[i] else None for i in range(k)]

    @staticmethod
    def nearest_part(caps: Any, point_ecm: np.ndarray | None) -> int:
        """Index of the capsule whose surface the closest instrument point lies on (-1 when unknown)."""
        if point_ecm is None or len(caps) == 0:
            return -1
        p = np.asarray(point_ecm, np.float64).reshape(3)
        if not np.all(np.isfinite(p)):
            return -1
        ab = caps.b - caps.a                                                         # (K, 3)
        n2 = np.einsum("ij,ij->i", ab, ab)
        t = np.clip(np.einsum("ij,ij->i", p - caps.a, ab) / np.where(n2 > 0, n2, 1.0), 0.0, 1.0)
        gap = np.abs(np.linalg.norm(caps.a + t[:, None] * ab - p, axis=1) - caps.radius)
        return int(np.argmin(gap))

    # ------------------------------------------------------------------ drawing
    def _plan(self, tools: Sequence[Any], distances: Sequence[InstrumentDistance], status: int) -> tuple | None:
        """What to draw, the same for both eyes (computed once per frame: the two eyes' calls share it):
        the capsules' ends and radii stacked, each arm's outline groups with their colours and widths, and the
        closest pairs' points."""
        key = (id(tools), id(distances[0]), id(distances[1]), int(status))
        memo = self._memo
        if memo is not None and memo[0] == key and memo[1] is tools:
            return memo[2]
        uncalibrated = uncalibrated_arms(Status(int(status)))
        a, b, r, groups, pairs, colours = [], [], [], [], [], []
        first = 0
        for arm, caps, dist in zip(("psm1", "psm2"), tools, distances):
            if caps is None or len(caps) == 0 or uncalibrated[arm]:
                continue
            a.append(caps.a), b.append(caps.b), r.append(caps.radius)
            jaws = [first + i for i, part in enumerate(caps.parts) if part == "jaw"]
            swept = len(jaws) > 2
            shown = dist is not None and gauge_shown(dist.distance_m, status, arm)
            near = first + self.nearest_part(caps, dist.point_on_instrument_ecm) if shown else -1
            colour = distance_colour(float(dist.distance_m), self.cfg) if shown else None
            for members in [[first + i] for i in range(len(caps)) if not (swept and first + i in jaws)] + (
                    [jaws] if swept else []):
                if near in members:
                    groups.append((members, colour, 2 * self._thin, cv2.LINE_AA))
                else:
                    groups.append((members, SWEPT_BGR if len(members) > 1 else None, self._thin, cv2.LINE_8))
            if shown and dist.point_on_vessel_ecm is not None and near >= first:
                pairs += [dist.point_on_instrument_ecm, dist.point_on_vessel_ecm]
                colours.append(colour)
            first += len(caps)
        plan = None
        if first:
            pts = np.concatenate([np.concatenate(a), np.concatenate(b)] + ([np.stack(pairs)] if pairs else []))
            plan = (first, pts, np.concatenate(r), groups, colours)
        self._memo = (key, tools, plan)
        return plan

    def draw(self, image: np.ndarray, eye: str, tools: Sequence[Any], distances: Sequence[InstrumentDistance],
             status: Status | int = Status.OK) -> None:
        """Draw ``tools`` = (PSM1's capsules or None, PSM2's or None) into ``image`` (BGR, the ``eye`` view),
        marking the nearest part of each from ``distances`` = (PSM1, PSM2)."""
        plan = self._plan(tools, distances, int(status))
        if plan is None:
            return
        k, pts, radius, groups, colours = plan
        h, w = image.shape[:2]
        kept = [(y0, x0, image[y0:y0 + rh, x0:x0 + rw].copy()) for x0, y0, rw, rh in self.keep_out
                if 0 <= x0 < w and 0 <= y0 < h]
        # One projection per eye for everything (the cost is numpy's per-call overhead, not the arithmetic).
        uv, z = self.project(pts, eye)
        f = 0.5 * (self.K[0, 0] + self.K[1, 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            rpx = f * np.concatenate([radius, radius]) / z[:2 * k]
        circles = (uv[:2 * k, None, :] + rpx[:, None, None] * _CIRCLE[None]).astype(np.float32)  # (2K, 16, 2)
        ok = np.isfinite(circles.reshape(2, k, -1)).all(axis=(0, 2)).tolist()
        both = np.concatenate([circles[:k], circles[k:]], axis=1)                   # (K, 32, 2)
        shift = 4
        scale = float(1 << shift)
        plain: list[np.ndarray] = []
        for members, colour, thick, line in groups:
            good = [m for m in members if ok[m]]
            if not good:
                continue
            hull = cv2.convexHull(both[good].reshape(-1, 2)).reshape(-1, 2)
            poly = np.round(hull * scale).astype(np.int32)
            if colour is None:
                plain.append(poly)
            else:
                cv2.polylines(image, [poly], True, colour, thick, line, shift)
        if plain:  # one call for every plain outline; 8-connected: anti-aliasing cost 4x as much for 1 px lines
            cv2.polylines(image, plain, True, TOOL_BGR, self._thin, cv2.LINE_8, shift)
        pair_uv = uv[2 * k:]
        for j, colour in enumerate(colours):  # closest instrument point (dot) -> closest vessel point (white)
            p = pair_uv[2 * j:2 * j + 2]
            if not np.isfinite(p).all():
                continue
            q = np.round(p * scale).astype(np.int32).tolist()
            cv2.line(image, q[0], q[1], colour, self._thin, cv2.LINE_AA, shift)
            cv2.circle(image, q[0], (3 * self._thin) << shift, colour, -1, cv2.LINE_AA, shift)
            cv2.circle(image, q[1], (2 * self._thin) << shift, (255, 255, 255), -1, cv2.LINE_AA, shift)
        for y0, x0, roi in kept:
            image[y0:y0 + roi.shape[0], x0:x0 + roi.shape[1]] = roi
