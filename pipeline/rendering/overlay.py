"""Stage 7 - AR rendering: the registered model projected into both rectified images, and the gauges.

Projection (paper Eq. 3-4, on the rectified pair the pipeline works in): a model point p (preop) lands at
``K @ (T_rect_lcam @ T_lcam_ecm @ T_ecm_preop @ p)`` in the left image and, since rectified cameras differ
by a pure x translation of the baseline b, at the same point shifted by ``-b`` along x in the right one
(u_right = u_left - f b / z). Rectified images have no distortion, so the pinhole ``K`` is exact.

The model is drawn as filled, flat-shaded triangles through a small vectorised scan-line rasteriser (numpy:
each triangle split at its middle vertex into two trapezoids, each row's span between two edge crossings,
pixel centres on edges included; the nearest 1/z wins where front faces overlap), blended with ``cfg.alpha``
and coloured by the smaller of the two instruments' distances, with a darker one-pixel outline. Front-facing
triangles only (the model's winding is made outward by ``PreopModel``). The fragments only scatter their face
colour and coverage into per-eye scratch images; the blend, the outline (coverage minus its 3x3 erosion) and
the masked copies run in OpenCV on the model's bounding box. The rotated model is computed once for both
eyes (rectified eyes differ by a translation).

Cost on the simulator (7320 faces, ~3460 front-facing and ~30 400 pixels per eye, 640x360), CPU time of the
whole rendering stage for both eyes incl. the gauges, measured interleaved with the former per-fragment code
(scripts/render_seg_ab.py, 2026-12-18, the shared 2-core machine at load 6.5): 10.7 -> 7.9 ms, 0.74x (0.73x
at load 14; docs/run.md, "Where the time goes"); the pixels are identical (tests/rendering/test_raster_reference.py
pins them to the former code).
"""

from __future__ import annotations

from concurrent.futures import Executor

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict

from pipeline.geometry.calibration import RectifiedStereo
from pipeline.geometry.transforms import transform_points
from pipeline.registration.preop import PreopModel
from pipeline.rendering.contact_badge import draw_contact_badge
from pipeline.rendering.gauges import GaugePainter, distance_colour
from pipeline.rendering.tool_overlay import ToolOverlay
from pipeline.types import InstrumentDistance, Status, uncalibrated_arms

_FONT = cv2.FONT_HERSHEY_SIMPLEX
_CHANNEL = np.array([0, 256, 512], np.int32)
"""Offsets of the B, G, R tables in a flat per-channel lookup table (``OverlayRenderer._outline_lut``)."""
UNCALIBRATED_BGR = (0, 140, 255)
"""Colour of the UNCALIBRATED tag under a gauge whose distance rests on a missing calibration part."""
UNCALIBRATED_TEXT = "UNCALIBRATED"


class OverlayConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    alpha: float = 0.45
    """Opacity of the model over the video."""
    model_bgr: tuple[int, int, int] = (60, 200, 60)
    warn_m: float = 0.01
    """Model turns pink when the smaller distance is under this (paper: 1 cm)."""
    warn_bgr: tuple[int, int, int] = (203, 102, 255)
    danger_m: float = 0.005
    """Model turns red under this (paper: 0.5 cm)."""
    danger_bgr: tuple[int, int, int] = (0, 0, 255)
    gauge_scale_m: float = 0.06
    """Gauge full scale: the safe area (SA), 6 cm."""
    risk_m: float = 0.03
    """Risk area (RA) mark on the gauge, 3 cm."""
    stale_after_s: float = 0.2
    stale_bgr: tuple[int, int, int] = (150, 150, 150)
    """Model colour while the frame is stale (its distances cannot be trusted)."""
    gauge_width_frac: float = 0.22
    """Gauge panel width as a fraction of the image width."""
    tools: bool = True
    """Draw each arm's instrument model (shaft, wrist, jaws) as thin outlines, its nearest part marked
    (pipeline/rendering/tool_overlay.py; about 1 ms a frame for both eyes, docs/instruments.md)."""


def project_points(points_ecm: np.ndarray, T_rect_ecm: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of ecm points into a rectified (distortion-free) camera.

    Args:
        points_ecm: (N, 3) m, ecm. T_rect_ecm: (4, 4) ecm -> rectified camera. K: (3, 3) rectified intrinsics.
    Returns:
        uv (N, 2) float64 px (u right, v down; pixel centres at integers) and depth (N,) m, the camera z.
        Points at z <= 0 (behind the camera) get uv = NaN.
    """
    p = transform_points(np.asarray(T_rect_ecm, np.float64), np.asarray(points_ecm, np.float64).reshape(-1, 3))
    z = p[:, 2]
    safe = np.where(z > 0, z, np.nan)
    uv = np.stack([K[0, 0] * p[:, 0] / safe + K[0, 1] * p[:, 1] / safe + K[0, 2], K[1, 1] * p[:, 1] / safe + K[1, 2]], axis=1)
    return uv, z


def model_colour(
    psm1: InstrumentDistance, psm2: InstrumentDistance, cfg: OverlayConfig, *, stale: bool = False
) -> tuple[int, int, int]:
    """Colour of the model (BGR): by the smaller known distance (danger / warning / model colour);
    cfg.stale_bgr when stale; cfg.model_bgr when neither distance is known."""
    if stale:
        return tuple(int(c) for c in cfg.stale_bgr)
    known = [d.distance_m for d in (psm1, psm2) if d is not None and d.known]
    return distance_colour(min(known) if known else float("nan"), cfg)


def rasterize(
    uv: np.ndarray, depth: np.ndarray, faces: np.ndarray, size: tuple[int, int], *, near_m: float = 1e-3
) -> np.ndarray:
    """Z-buffered face-index image of projected triangles; see ``rasterize_fragments``.

    Returns:
        (height, width) int32: index into ``faces`` of the nearest triangle covering each pixel centre, -1
        where none.
    """
    w, h = size
    out = np.full(h * w, -1, np.int32)
    pix, face = rasterize_fragments(uv, depth, faces, size, near_m=near_m)
    out[pix] = face
    return out.reshape(h, w)


def rasterize_fragments(
    uv: np.ndarray, depth: np.ndarray, faces: np.ndarray, size: tuple[int, int], *, near_m: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    """The visible fragments of projected triangles (vectorised scan-line rasteriser with a z-buffer).

    Each triangle is cut into pixel rows; each row's covered span [ceil(x_left), floor(x_right)] comes from
    the row's crossings of the three edges, so only covered pixel centres become fragments. 1/z is affine in
    screen space, so each fragment's 1/z is exact; the nearest fragment per pixel wins.

    Args:
        uv: (V, 2) px, depth: (V,) m (camera z) of the vertices; faces: (F, 3) int (already culled as wanted).
        size: (width, height) px.
    Returns:
        pix (M,) int64 flat pixel indices (v * width + u), each at most once, and face (M,) int32 indices into
        ``faces``: the nearest triangle covering each covered pixel centre (pixel centres at integer
        coordinates, edges inclusive; where equally near triangles tie, the later one in ``faces``). Triangles
        with a vertex nearer than ``near_m`` or with zero screen area are skipped.
    """
    spans = _raster_spans(uv, depth, faces, size, near_m=near_m)
    if spans is None:
        return np.empty(0, np.int64), np.empty(0, np.int32)
    return spans.pix, spans.face


class _Spans:
    """The rasteriser's output, by row span and by fragment (see ``_raster_spans``)."""

    __slots__ = ("pix", "face", "rows", "cols")

    def __init__(self, pix: np.ndarray, face: np.ndarray, rows: tuple[int, int], cols: tuple[int, int]) -> None:
        self.pix, self.face = pix, face
        self.rows, self.cols = rows, cols      # inclusive pixel bounds of all fragments: (first, last)


class RasterScratch:
    """Buffers of the rasteriser for one image size, kept by a caller between frames (one per thread):
    ``owner`` (h * w,) int32 pixel buffer (content irrelevant), ``iota`` / ``iota32`` (h * w,) 0, 1, 2, ...
    (fragment numbers; None when ``iota`` is False, for a one-off call). Allocated once, they cost no page
    faults per frame."""

    __slots__ = ("size", "owner", "iota", "iota32")

    def __init__(self, size: tuple[int, int], *, iota: bool = True) -> None:
        w, h = size
        self.size = (int(w), int(h))
        self.owner = np.empty(h * w, np.int32)
        self.iota = np.arange(h * w, dtype=np.int64) if iota else None
        self.iota32 = self.iota.astype(np.int32) if iota else None


_ROW_BLOCK = 4
"""Trapezoids are rasterised in blocks of equal row count (4, 8, 16, ... rows, padded): the row arithmetic is
then plain 2-D broadcasting, with no per-row copies of per-trapezoid values."""


def _raster_spans(
    uv: np.ndarray, depth: np.ndarray, faces: np.ndarray, size: tuple[int, int], *, near_m: float = 1e-3,
    scratch: RasterScratch | None = None,
) -> _Spans | None:
    """``rasterize_fragments`` with the fragments' bounding box; None when no fragment is visible.

    ``scratch``: buffers of this size the caller keeps between calls (``RasterScratch``); None allocates them
    (fresh buffers cost their page faults on every call).

    The fragments are exactly those of the reference rasteriser this one replaced (kept as
    tests/rendering/reference_raster.py; the tests compare both): each row's span ends are the same crossings,
    computed by the same floating-point operations, and the same 1/z decides which fragment is nearest. What
    changed is the work: each triangle becomes two trapezoids (rows above its middle vertex, and the rest), so
    a row computes two edge crossings instead of testing three edges with masked ufuncs; trapezoids are laid
    out in (rows, trapezoids) blocks of 4, 8, 16, ... rows (2-D broadcasting, no per-row copies of
    per-trapezoid values); spans become fragments with one ``np.repeat``; and the 1/z plane and the z-buffer
    are computed only for pixels that more than one fragment covers (found by scattering fragment numbers into
    ``scratch`` and reading them back), which front faces of a surface rarely share (none on the simulator).
    Ties in 1/z go to the later triangle in ``faces``, as the reference's sequential scatter left them.
    """
    w, h = size
    if len(faces) == 0:
        return None
    faces = np.asarray(faces)
    # Per-vertex columns (x[k], y[k], z[k]: vertex k of every triangle) rather than (F, 3) arrays: gathers and
    # arithmetic on contiguous columns cost a fraction of the strided 2-D ones; same values.
    ux, uy, dz = (np.ascontiguousarray(c, np.float64) for c in (uv[:, 0], uv[:, 1], depth))
    fk = [np.ascontiguousarray(faces[:, k]) for k in range(3)]
    x = [ux.take(f) for f in fk]                               # 3 x (F,) px
    y = [uy.take(f) for f in fk]
    z = [dz.take(f) for f in fk]
    x0, x1, x2 = x
    y0, y1, y2 = y
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    ymin = np.ceil(np.minimum(np.minimum(y0, y1), y2))
    ymax = np.floor(np.maximum(np.maximum(y0, y1), y2))
    with np.errstate(invalid="ignore"):
        ok = (
            (z[0] > near_m) & (z[1] > near_m) & (z[2] > near_m) & np.isfinite(area)
            & (np.abs(area) > 1e-12) & (ymax >= 0) & (ymin <= h - 1)
            & (np.maximum(np.maximum(x0, x1), x2) >= 0) & (np.minimum(np.minimum(x0, x1), x2) <= w - 1)
        )
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return None
    r0 = np.clip(ymin.take(idx), 0, h - 1).astype(np.int64)
    r1 = np.clip(ymax.take(idx), 0, h - 1).astype(np.int64)
    nrows = r1 - r0 + 1
    has_rows = nrows > 0                         # a triangle between two pixel rows covers no pixel centre
    if not has_rows.all():
        idx, r0, nrows = idx[has_rows], r0[has_rows], nrows[has_rows]
        if len(idx) == 0:
            return None
    x, y, z = ([c.take(idx) for c in cols] for cols in (x, y, z))
    r1 = r0 + nrows - 1
    # Each triangle as two trapezoids: the rows above its middle vertex (y < y_mid) and the rest. A row of
    # the upper one crosses exactly the long edge (top -> bottom vertex) and the upper short edge, a row of
    # the lower one the long edge and the lower short edge, and the row through the middle vertex, when it is
    # a pixel row, the upper short edge as well; a horizontal edge is crossed by none. That is the set of
    # edges whose y range holds the row, over which the span's ends are the min and max crossing, so no
    # per-row test of all three edges is needed. Each crossing uses its edge's own orientation (i -> j of the
    # face), ``(row - y_i) * (x_j - x_i) / (y_j - y_i) + x_i``, so every span is bit for bit what testing
    # every edge gives (tests/rendering/reference_raster.py).
    yy = np.stack(y)                                             # (3, T)
    top = np.argmin(yy, axis=0)
    bot = 2 - np.argmax(yy[::-1], axis=0)                        # the last maximum: top != bot unless flat
    mid = 3 - top - bot
    tt = np.arange(len(idx))
    y_mid = yy.ravel().take(mid * len(idx) + tt)
    # Edge k (vertex k -> k + 1) misses vertex k + 2: the edge missing vertex v is v + 1.
    e_long, e_up, e_low = (mid + 1) % 3, (bot + 1) % 3, (top + 1) % 3
    # Edge k runs from vertex k to vertex k + 1: (3, T) start y, dx, dy (1 where horizontal), start x.
    xx = np.stack(x)
    edx = np.stack([xx[1] - xx[0], xx[2] - xx[1], xx[0] - xx[2]])
    edy = np.stack([yy[1] - yy[0], yy[2] - yy[1], yy[0] - yy[2]])
    flat = edy == 0.0
    n_tri = len(idx)
    params = [v.ravel() for v in (yy, edx, np.where(flat, 1.0, edy), xx)]
    flat = flat.ravel()

    def edge_params(e: np.ndarray, t: np.ndarray) -> list[np.ndarray]:
        """(ya, dx, dy, xa) of edge e[i] of triangle t[i]."""
        at = e * n_tri + t
        return [p.take(at) for p in params]

    mid_row = np.ceil(y_mid).astype(np.int64)                    # first pixel row at or below y_mid
    up_n = np.clip(np.minimum(r1, mid_row - 1) - r0 + 1, 0, None)
    low_r0 = np.maximum(r0, mid_row)
    low_n = np.clip(r1 - low_r0 + 1, 0, None)
    # The lower short edge, when horizontal (y_mid = y_bot), is crossed by no row: the long edge stands in
    # for it (a duplicate crossing changes neither min nor max).
    e_low2 = np.where(flat.take(e_low * n_tri + tt), e_long, e_low)
    # The row through the middle vertex also crosses the upper short edge (unless that edge is horizontal).
    on_mid = (low_r0.astype(np.float64) == y_mid) & ~flat.take(e_up * n_tri + tt) & (low_n > 0)
    n_up = n_tri
    trap_tri = np.concatenate([tt, tt])
    trap_r0 = np.concatenate([r0, low_r0])
    trap_n = np.concatenate([up_n, low_n])
    e1 = np.concatenate([e_long, e_long])
    e2 = np.concatenate([e_up, e_low2])
    live = np.flatnonzero(trap_n > 0)
    trap_tri, trap_r0, trap_n, e1, e2 = (v.take(live) for v in (trap_tri, trap_r0, trap_n, e1, e2))
    trap_mid = np.flatnonzero(on_mid.take(trap_tri) & (live >= n_up))   # lower trapezoids with that extra row
    P1, P2 = edge_params(e1, trap_tri), edge_params(e2, trap_tri)
    trap_r0f = trap_r0.astype(np.float64)

    # Blocks of trapezoids by row count (<= 4, 5-8, 9-16, ...), each laid out as (rows, trapezoids): the
    # trapezoid axis is the long, contiguous one numpy's loops run over.
    block = np.maximum(np.ceil(np.log2(trap_n / _ROW_BLOCK)), 0).astype(np.int64)
    blocks = np.flatnonzero(np.bincount(block))
    parts = []                                   # per block: span tri, row, c_start, count
    for b in blocks:
        sel = np.flatnonzero(block == b) if len(blocks) > 1 else None       # None: all trapezoids
        R = _ROW_BLOCK << int(b)
        k = np.arange(R, dtype=np.float64)

        def pick(v: np.ndarray) -> np.ndarray:
            return v if sel is None else v.take(sel)

        row = pick(trap_r0f)[None, :] + k[:, None]                          # (R, T) float64 pixel rows
        crossings = []
        for ya, dx, dy, xa in (P1, P2):
            xc = row - pick(ya)
            xc *= pick(dx)
            xc /= pick(dy)
            xc += pick(xa)
            crossings.append(xc)
        xl = np.minimum(crossings[0], crossings[1])
        xr = np.maximum(crossings[0], crossings[1], out=crossings[1])
        extra = trap_mid if sel is None else np.flatnonzero(np.isin(sel, trap_mid))
        if len(extra):
            g = extra if sel is None else sel.take(extra)
            tri_e = trap_tri.take(g)
            ya, dx, dy, xa = edge_params(e_up.take(tri_e), tri_e)
            xc = row[0].take(extra) - ya
            xc *= dx
            xc /= dy
            xc += xa
            xl[0, extra] = np.minimum(xl[0].take(extra), xc)
            xr[0, extra] = np.maximum(xr[0].take(extra), xc)
        # Span [clip(ceil(xl), 0, w), clip(floor(xr), -1, w - 1)], in place; rows past the end are padding.
        c_start = np.ceil(xl, out=xl)
        np.maximum(c_start, 0, out=c_start)
        np.minimum(c_start, w, out=c_start)
        count = np.floor(xr, out=xr)
        np.maximum(count, -1, out=count)
        np.minimum(count, w - 1, out=count)
        count -= c_start
        count += 1
        count *= k[:, None] < pick(trap_n)[None, :]
        keep = np.flatnonzero(count.ravel() > 0)
        t_local = keep % row.shape[1]
        parts.append((trap_tri.take(t_local if sel is None else sel.take(t_local)), row.ravel().take(keep),
                      c_start.ravel().take(keep), count.ravel().take(keep).astype(np.int64)))
    tri, row, c_start, count = (np.concatenate(c) if len(parts) > 1 else c[0] for c in zip(*parts))
    if len(tri) == 0:
        return None
    row_i = row.astype(np.int64)
    col_i = c_start.astype(np.int64)
    pix_start = row_i * w + col_i
    # Fragments: pixel = fragment number + (span's first pixel - span's first fragment number).
    m = int(count.sum())
    span_first = np.cumsum(count) - count
    if scratch is None or scratch.size != (w, h):
        scratch = RasterScratch((w, h), iota=False)
    iota = scratch.iota is not None and m <= h * w      # overlapping fronts can make more fragments than pixels
    pix = np.repeat(pix_start - span_first, count)
    pix += scratch.iota[:m] if iota else np.arange(m, dtype=np.int64)
    face_of_span = idx.take(tri).astype(np.int32)
    face = np.repeat(face_of_span, count)
    rows = (int(row_i.min()), int(row_i.max()))
    cols = (int(col_i.min()), int((col_i + count - 1).max()))
    # Pixels covered more than once: scatter fragment numbers, read them back; a pixel whose number differs
    # from one of its fragments' holds several. Front faces of a surface rarely overlap (none on the
    # simulator's vessel), so the z-buffer runs on that handful only.
    owner = scratch.owner
    frag = scratch.iota32[:m] if iota else np.arange(m, dtype=np.int32)
    owner[pix] = frag
    lost = owner.take(pix) != frag
    if lost.any():
        flag = np.zeros(h * w, bool)
        flag[pix[lost]] = True
        multi = np.flatnonzero(flag.take(pix))
        span = np.repeat(np.arange(len(tri)), count).take(multi)
        off = multi - span_first.take(span)
        A, B, C = _inverse_depth_plane(*([c.take(tri.take(span)) for c in vc] for vc in (x, y, z)))
        slope = A
        iz_start = slope * c_start.take(span) + B * row.take(span) + C
        m_pix, m_iz, m_face = pix.take(multi), iz_start + slope * off, face.take(multi)
        zbuf = np.zeros(h * w)
        np.maximum.at(zbuf, m_pix, m_iz)
        near = m_iz >= zbuf.take(m_pix)
        # Equally near: the later triangle in ``faces`` wins (the one a sequential draw would leave on top).
        fbuf = np.full(h * w, -1, np.int64)
        np.maximum.at(fbuf, m_pix[near], m_face[near])
        lose = multi[~(near & (m_face == fbuf.take(m_pix)))]
        keep_f = np.ones(m, bool)
        keep_f[lose] = False
        pix, face = pix[keep_f], face[keep_f]
    return _Spans(pix, face, rows, cols)


def _inverse_depth_plane(x: list[np.ndarray], y: list[np.ndarray], z: list[np.ndarray]
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Plane of 1/z over the screen, iz(u, v) = A u + B v + C, of triangles given by vertex columns (3 x (T,)
    px, px, m): exact, since 1/z is affine in screen space under a pinhole projection."""
    area = (x[1] - x[0]) * (y[2] - y[0]) - (x[2] - x[0]) * (y[1] - y[0])
    iz = [1.0 / c for c in z]
    inv = 1.0 / area
    a0, b0 = (y[1] - y[2]) * inv, (x[2] - x[1]) * inv
    a1, b1 = (y[2] - y[0]) * inv, (x[0] - x[2]) * inv
    c0 = (x[1] * y[2] - x[2] * y[1]) * inv
    c1 = (x[2] * y[0] - x[0] * y[2]) * inv
    A = a0 * iz[0] + a1 * iz[1] - (a0 + a1) * iz[2]
    B = b0 * iz[0] + b1 * iz[1] - (b0 + b1) * iz[2]
    C = c0 * iz[0] + c1 * iz[1] + (1.0 - c0 - c1) * iz[2]
    return A, B, C


class OverlayRenderer:
    """Draws the AR overlay on the rectified pair; built once per camera and model.

    Args:
        rectified: the rectified stereo geometry at the working size (K, baseline, T_rect_lcam).
        T_lcam_ecm: (4, 4) hand-eye transform (ecm -> unrectified left camera).
        model: the pre-op model (None: never drawn; a "NO PRE-OP MODEL" banner shows).
        cfg: OverlayConfig.

    Each eye draws through its own scratch images (allocated here), so the two eyes may be drawn at once on
    two threads; one renderer must not draw two frames at once (the pipeline's finish stage is sequential).
    """

    def __init__(
        self, rectified: RectifiedStereo, T_lcam_ecm: np.ndarray, model: PreopModel | None, cfg: OverlayConfig | None = None
    ) -> None:
        self.cfg = cfg if cfg is not None else OverlayConfig()
        self.rect = rectified
        self.K = np.asarray(rectified.K, np.float64)
        self.size = (int(rectified.size[0]), int(rectified.size[1]))
        self.T_rect_ecm = np.asarray(rectified.T_rect_lcam, np.float64) @ np.asarray(T_lcam_ecm, np.float64)
        self.T_rrect_lrect = rectified.T_rect_rcam_rect_lcam
        self.model = model
        if model is not None:
            tri = model.vertices[model.faces]
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            nn = np.linalg.norm(n, axis=1, keepdims=True)
            self._normals = np.divide(n, nn, out=np.zeros_like(n), where=nn > 0)
            self._centroids = tri.mean(axis=1)
        w, h = self.size
        # Per-eye scratch images, allocated once (the eyes may be drawn on two threads at once): the
        # rasteriser's pixel buffer, the model's colour layer and its coverage mask.
        self._luts: dict[tuple[int, int, int], np.ndarray] = {}
        self._spans_cache: dict[str, tuple[bytes, _Spans | None, np.ndarray]] = {}
        """Per eye: (pose bytes, fragments, shade) of the last model drawn (``_draw_model``)."""
        self._scratch = {eye: (RasterScratch((w, h)), np.empty((h, w, 4), np.uint8), np.zeros((h, w), np.uint8))
                         for eye in ("left", "right")}
        gw = max(60, int(round(self.cfg.gauge_width_frac * self.size[0])))
        self._gauge_left = GaugePainter(gw, "L PSM2", self.cfg)
        self._gauge_right = GaugePainter(gw, "R PSM1", self.cfg)
        self._margin = max(4, self.size[0] // 100)
        self.tool_overlay = ToolOverlay(self.K, self.size, self.T_rect_ecm, self.T_rrect_lrect, self.cfg, keep_out=[
            (x, y, w, h + self.uncalibrated_rect(side)[3] + max(12, h // 5) + 4)  # gauge, UNCALIBRATED, contact strip
            for side in ("left", "right") for x, y, w, h in [self.gauge_rect(side)]])

    # ------------------------------------------------------------------ layout
    def gauge_rect(self, side: str) -> tuple[int, int, int, int]:
        """(x, y, w, h) px of the gauge panel: side "left" (PSM2) or "right" (PSM1)."""
        w, h = self._gauge_left.geometry.size
        m = self._margin
        x = m if side == "left" else self.size[0] - w - m
        return x, m, w, h

    def gauge_painter(self, side: str) -> GaugePainter:
        return self._gauge_left if side == "left" else self._gauge_right

    def uncalibrated_rect(self, side: str) -> tuple[int, int, int, int]:
        """(x, y, w, h) px of the UNCALIBRATED tag drawn right under the gauge panel of ``side``."""
        x, y, w, h = self.gauge_rect(side)
        return x, y + h, w, max(10, int(round(0.16 * h)))

    def _draw_uncalibrated(self, image: np.ndarray, side: str) -> None:
        """The tag under a gauge whose distance rests on a missing calibration part: an orange strip with
        UNCALIBRATED in dark letters (the gauge above still shows its value, or NO DATA when refused)."""
        x, y, w, h = self.uncalibrated_rect(side)
        H, W = image.shape[:2]
        if y + h > H or x + w > W:
            return
        cv2.rectangle(image, (x, y), (x + w - 1, y + h - 1), UNCALIBRATED_BGR, -1)
        fs = 0.8 * h / 22.0
        th = max(1, int(round(h / 14.0)))
        (tw, tht), _ = cv2.getTextSize(UNCALIBRATED_TEXT, _FONT, fs, th)
        scale = min(1.0, (w - 6) / max(tw, 1))
        fs *= scale
        (tw, tht), _ = cv2.getTextSize(UNCALIBRATED_TEXT, _FONT, fs, th)
        cv2.putText(image, UNCALIBRATED_TEXT, (x + (w - tw) // 2, y + (h + tht) // 2), _FONT, fs, (20, 20, 20), th,
                    cv2.LINE_AA)

    # ------------------------------------------------------------------ model
    def T_rect_preop(self, T_ecm_preop: np.ndarray, eye: str = "left") -> np.ndarray:
        """(4, 4) preop -> rectified camera of ``eye`` ("left" or "right")."""
        T = self.T_rect_ecm @ np.asarray(T_ecm_preop, np.float64)
        return self.T_rrect_lrect @ T if eye == "right" else T

    def face_image(self, T_ecm_preop: np.ndarray, eye: str = "left") -> np.ndarray:
        """(h, w) int32 index of the visible model face at each pixel of ``eye``, -1 where the model is absent."""
        w, h = self.size
        out = np.full(h * w, -1, np.int32)
        if self.model is not None:
            pix, face, _ = self._fragments(self.T_rect_preop(T_ecm_preop, eye))
            out[pix] = face
        return out.reshape(h, w)

    def _fragments(self, T_cam_preop: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Visible model fragments in one camera: flat pixel indices, model face indices, per-fragment shade."""
        spans, front, shade = self._face_spans(T_cam_preop)
        if spans is None:
            return np.empty(0, np.int64), np.empty(0, np.int32), np.empty(0)
        return spans.pix, front[spans.face].astype(np.int32), shade[spans.face]

    def _rotated(self, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The model's vertices (V, 3), face centroids (F, 3) and face normals (F, 3) rotated by R (3, 3)."""
        return self.model.vertices @ R.T, self._centroids @ R.T, self._normals @ R.T

    def _face_spans(self, T_cam_preop: np.ndarray, scratch: RasterScratch | None = None,
                    rotated: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                    ) -> tuple[_Spans | None, np.ndarray, np.ndarray]:
        """The front faces' fragments (``_Spans``; ``face`` indexes the front faces), the front faces' model
        indices (Ff,) and their shade (Ff,). ``rotated``: ``_rotated`` of this pose's rotation, when known."""
        R, t = T_cam_preop[:3, :3], T_cam_preop[:3, 3]
        v_rot, c_rot, n_rot = rotated if rotated is not None else self._rotated(R)
        verts = v_rot + t
        cents = c_rot + t
        facing = np.einsum("ij,ij->i", n_rot, cents)                # < 0: the face looks at the camera
        front = np.flatnonzero(facing < 0)
        z = verts[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            zs = np.where(z > 0, z, np.nan)
            uv = np.stack([self.K[0, 0] * verts[:, 0] / zs + self.K[0, 1] * verts[:, 1] / zs + self.K[0, 2],
                           self.K[1, 1] * verts[:, 1] / zs + self.K[1, 2]], axis=1)
        spans = _raster_spans(uv, z, self.model.faces[front], self.size, scratch=scratch)
        cf = cents[front]
        dist = np.sqrt(np.einsum("ij,ij->i", cf, cf))
        cos = np.clip(-facing[front] / np.where(dist > 0, dist, 1.0), 0.0, 1.0)
        return spans, front, 0.3 + 0.7 * cos                        # head-light Lambert + ambient, per face

    def _draw_model(self, image: np.ndarray, T_cam_preop: np.ndarray, colour: tuple[int, int, int],
                    eye: str = "left", rotated: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> None:
        """Blend the model into ``image`` (h, w, 3) uint8 BGR, in place, with a darker outline.

        Per pixel the same arithmetic as a per-fragment blend: ``addWeighted(under, 1 - alpha, colour_face,
        1, 0)`` with ``colour_face = uint8(colour * shade * alpha + 0.5)``, and on the outline (covered pixels
        with an uncovered 8-neighbour or the image border) ``uint8(float32(blended) * 0.5 + colour * 0.35)``.
        It runs in OpenCV on the fragments' bounding box: the fragments only scatter their face colour into a
        colour layer and 255 into a coverage mask; blend, outline (erosion) and the masked copies are C loops.
        """
        owner, layer, mask = self._scratch[eye]
        # The fragments depend on the pose alone. ``safear serve`` presents every camera frame against the newest
        # perception's registration, so consecutive frames often share a pose (measured: about 1 frame in 4 on this
        # CPU); they reuse the last rasterisation of that eye (4.7 of the presenter's 12 ms a frame, both eyes).
        key = np.ascontiguousarray(T_cam_preop, np.float64).tobytes()
        cached = self._spans_cache.get(eye)
        if cached is not None and cached[0] == key:
            spans, shade = cached[1], cached[2]
        else:
            self._spans_cache.pop(eye, None)
            spans, _, shade = self._face_spans(T_cam_preop, owner, rotated)
            self._spans_cache[eye] = (key, spans, shade)
        if spans is None:
            return
        a = float(self.cfg.alpha)
        base = np.asarray(colour, np.float32)
        col = np.zeros((len(shade), 4), np.uint8)          # BGR + a pad byte: one uint32 per pixel to scatter
        col[:, :3] = (base[None, :] * (shade.astype(np.float32) * a)[:, None] + 0.5).astype(np.uint8)
        (r0, r1), (c0, c1) = spans.rows, spans.cols
        box = (slice(r0, r1 + 1), slice(c0, c1 + 1))
        mask[box] = 0
        mask.reshape(-1)[spans.pix] = 255
        layer.reshape(-1).view(np.uint32)[spans.pix] = col.reshape(-1).view(np.uint32).take(spans.face)
        roi, m_roi = image[box], mask[box]
        blended = cv2.addWeighted(roi, 1.0 - a, cv2.cvtColor(layer[box], cv2.COLOR_BGRA2BGR), 1.0, 0.0)
        cv2.copyTo(blended, m_roi, roi)
        # The outline: covered pixels minus the covered pixels' 3x3 erosion; outside the image counts as
        # uncovered (an erosion of the box sees beyond it only 0s or the image border: the box holds every
        # covered pixel). A few thousand pixels: darkened by table lookup on their own.
        inner = cv2.erode(m_roi, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
        edge = cv2.findNonZero(cv2.subtract(m_roi, inner))                    # (E, 1, 2) x, y in the box
        if edge is None:
            return
        ex, ey = edge[:, 0, 0], edge[:, 0, 1]
        on = blended.reshape(-1, 3).take(ey * blended.shape[1] + ex, axis=0)  # (E, 3)
        image.reshape(-1, 3)[(ey + r0) * image.shape[1] + (ex + c0)] = self._outline_lut(colour).take(on + _CHANNEL)

    def _outline_lut(self, colour: tuple[int, int, int]) -> np.ndarray:
        """(3 * 256,) uint8 per-channel table, channel c's value v at c * 256 + v -> uint8(float32(v) * 0.5 +
        float32(colour[c]) * 0.35): the outline's darkening, exact in float32 for every byte value."""
        key = tuple(int(c) for c in colour)
        lut = self._luts.get(key)
        if lut is None:
            v = np.arange(256, dtype=np.float32)[:, None]
            lut = (v * 0.5 + np.asarray(key, np.float32)[None, :] * 0.35).astype(np.uint8).T.ravel()
            self._luts[key] = lut
        return lut

    # ------------------------------------------------------------------ banners
    def _banner(self, image: np.ndarray, text: str, *, y_frac: float, colour: tuple[int, int, int], big: bool) -> None:
        w, h = self.size
        fs = (0.9 if big else 0.6) * w / 640.0
        th = max(1, int(round((3 if big else 2) * w / 640.0)))
        (tw, tht), base = cv2.getTextSize(text, _FONT, fs, th)
        cy = int(round(y_frac * h))
        pad = max(4, tht // 2)
        x0 = 0 if big else max(0, (w - tw) // 2 - 2 * pad)
        x1 = w if big else min(w, (w + tw) // 2 + 2 * pad)
        y0, y1 = max(0, cy - tht // 2 - pad), min(h, cy + tht // 2 + pad + base)
        roi = image[y0:y1, x0:x1]
        roi[:] = (roi.astype(np.float32) * 0.35).astype(np.uint8)
        cv2.rectangle(image, (x0, y0), (x1 - 1, y1 - 1), colour, max(1, th - 1))
        cv2.putText(image, text, ((w - tw) // 2, cy + tht // 2), _FONT, fs, colour, th, cv2.LINE_AA)

    # ------------------------------------------------------------------ frame
    def __call__(
        self,
        rect_left: np.ndarray,
        rect_right: np.ndarray,
        *,
        T_ecm_preop: np.ndarray | None,
        psm1: InstrumentDistance,
        psm2: InstrumentDistance,
        stale: bool = False,
        status: Status = Status.OK,
        show_model: bool = True,
        show_gauges: bool = True,
        executor: Executor | None = None,
        contact: tuple | None = None,
        tools: tuple | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Render one frame.

        Args:
            rect_left, rect_right: (h, w, 3) uint8 BGR rectified images at the working size (None: black).
            T_ecm_preop: (4, 4) registered model pose, None when unknown.
            psm1, psm2: the instruments' distances (PSM2 = left gauge, PSM1 = right gauge).
            stale: the frame's inputs are too old (also read from ``Status.STALE`` in ``status``).
            status: the frame's flags; ``TRACKING_LOST`` hides the model; ``HAND_EYE_UNCALIBRATED`` tags both
                gauges UNCALIBRATED, ``HAND_HAND_UNCALIBRATED`` PSM1's (the right one).
            executor: when given, the right eye is drawn on it while the calling thread draws the left (the
                rasteriser is numpy, which releases the GIL inside its array operations).
            contact: (PSM1, PSM2) ``ContactState`` (pipeline/distance/contact.py): a TTC / warning strip under
                each gauge (pipeline/rendering/contact_badge.py); None draws none.
            tools: (PSM1, PSM2) instrument models (``Capsules`` in ecm, None for an arm without fresh
                kinematics): outlines and the nearest part (pipeline/rendering/tool_overlay.py); not on stale frames.
        Returns:
            (left, right) new BGR uint8 images with the model, gauges and NO DATA marks.
        """
        w, h = self.size
        left = _copy_image(rect_left, (h, w))
        right = _copy_image(rect_right, (h, w))
        stale = bool(stale or (Status.STALE in status))
        lost = Status.TRACKING_LOST in status
        uncalibrated = uncalibrated_arms(status)
        pose_ok = T_ecm_preop is not None and np.all(np.isfinite(T_ecm_preop)) and not lost
        banner = None
        if self.model is None:
            banner = "NO PRE-OP MODEL"
        elif lost:
            banner = "TRACKING LOST"
        elif T_ecm_preop is None:
            banner = "NO REGISTRATION"

        draw_model = show_model and self.model is not None and pose_ok
        colour = model_colour(psm1, psm2, self.cfg, stale=stale) if draw_model else None
        poses = rotated = None
        if draw_model:
            poses = {eye: self.T_rect_preop(T_ecm_preop, eye) for eye in ("left", "right")}
            # Rectified eyes differ by a translation only: where the two rotations are the same numbers, the
            # rotated model is computed once (the same values each eye would compute).
            if np.array_equal(poses["left"][:3, :3], poses["right"][:3, :3]):
                rotated = self._rotated(poses["left"][:3, :3])

        def draw_eye(img: np.ndarray, eye: str) -> np.ndarray:
            if draw_model:
                self._draw_model(img, poses[eye], colour, eye, rotated)
            if tools is not None and self.cfg.tools and not stale:  # the instrument models (issue 20)
                self.tool_overlay.draw(img, eye, tools, (psm1, psm2), status)
            if show_gauges:
                for side, d in (("left", psm2), ("right", psm1)):
                    x, y, _, _ = self.gauge_rect(side)
                    value = d.distance_m if d is not None else float("nan")
                    self.gauge_painter(side).draw(img, (x, y), value, no_data=stale)
                    badge_rect = self.gauge_rect(side)
                    if uncalibrated["psm2" if side == "left" else "psm1"]:
                        self._draw_uncalibrated(img, side)
                        bx, by, bw, bh = badge_rect  # the contact strip goes below the UNCALIBRATED tag
                        badge_rect = (bx, by, bw, bh + self.uncalibrated_rect(side)[3])
                    if contact is not None:
                        draw_contact_badge(img, badge_rect, None if stale else
                                           contact[0 if side == "right" else 1], danger_m=self.cfg.danger_m)
            if banner is not None:
                self._banner(img, banner, y_frac=0.08, colour=(0, 200, 255), big=False)
            if stale:
                self._banner(img, "NO DATA - STALE", y_frac=0.5, colour=(0, 0, 255), big=True)
            return img

        if executor is None:
            return draw_eye(left, "left"), draw_eye(right, "right")
        pending = executor.submit(draw_eye, right, "right")
        draw_eye(left, "left")
        return left, pending.result()


def _copy_image(img: np.ndarray | None, shape_hw: tuple[int, int]) -> np.ndarray:
    """A contiguous (h, w, 3) uint8 copy; a missing or mis-sized image becomes black (or is resized)."""
    h, w = shape_hw
    if img is None:
        return np.zeros((h, w, 3), np.uint8)
    arr = np.asarray(img)
    if arr.ndim == 2:
        arr = cv2.cvtColor(arr.astype(np.uint8), cv2.COLOR_GRAY2BGR)
    if arr.shape[:2] != (h, w):
        arr = cv2.resize(arr, (w, h), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(arr, dtype=np.uint8).copy()
