"""Reference implementations the overlay renderer is pinned against (tests only).

``rasterize_fragments`` is the scan-line rasteriser ``pipeline/rendering/overlay.py`` used before its
trapezoid rewrite, unchanged: every (triangle, row) pair tests all three edges (masked ufuncs over per-pair
copies of per-triangle values), then a z-buffer over every fragment. ``draw_model`` is the renderer's former
per-fragment blend (gather the pixels under the fragments, ``cv2.addWeighted`` with the face colours, scatter
back; the outline as the covered mask minus its 3x3 erosion). The renderer must give the same pixels.
"""

from __future__ import annotations

import cv2
import numpy as np


def rasterize_fragments(
    uv: np.ndarray, depth: np.ndarray, faces: np.ndarray, size: tuple[int, int], *, near_m: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    """The reference: the renderer's rasteriser before its trapezoid rewrite, kept verbatim.

    Each triangle is cut into pixel rows; each row's covered span [ceil(x_left), floor(x_right)] comes from
    the row's crossings of the three edges, so only covered pixel centres become fragments. 1/z is affine in
    screen space, so each fragment's 1/z is exact; the nearest fragment per pixel wins (np.maximum.at).

    Args:
        uv: (V, 2) px, depth: (V,) m (camera z) of the vertices; faces: (F, 3) int (already culled as wanted).
        size: (width, height) px.
    Returns:
        pix (M,) int64 flat pixel indices (v * width + u) and face (M,) int32 indices into ``faces``: the
        nearest triangle covering each covered pixel centre (pixel centres at integer coordinates, edges
        inclusive; a pixel appears more than once only where equally near triangles tie). Triangles with a
        vertex nearer than ``near_m`` or with zero screen area are skipped.
    """
    w, h = size
    empty = (np.empty(0, np.int64), np.empty(0, np.int32))
    if len(faces) == 0:
        return empty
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
        return empty
    x, y, z = ([c.take(idx) for c in cols] for cols in (x, y, z))
    area = area.take(idx)
    r0 = np.clip(ymin.take(idx), 0, h - 1).astype(np.int64)
    r1 = np.clip(ymax.take(idx), 0, h - 1).astype(np.int64)
    # Plane of 1/z over the screen: iz(x, y) = A x + B y + C.
    iz = [1.0 / c for c in z]
    inv = 1.0 / area
    a0, b0 = (y[1] - y[2]) * inv, (x[2] - x[1]) * inv
    a1, b1 = (y[2] - y[0]) * inv, (x[0] - x[2]) * inv
    c0 = (x[1] * y[2] - x[2] * y[1]) * inv
    c1 = (x[2] * y[0] - x[0] * y[2]) * inv
    A = a0 * iz[0] + a1 * iz[1] - (a0 + a1) * iz[2]
    B = b0 * iz[0] + b1 * iz[1] - (b0 + b1) * iz[2]
    C = c0 * iz[0] + c1 * iz[1] + (1.0 - c0 - c1) * iz[2]

    # (triangle, row) pairs. Per-pair copies of per-triangle values come from np.repeat (a sequential copy)
    # rather than fancy indexing with the pair's triangle index: same values, a fraction of the time.
    nrows = r1 - r0 + 1
    n_pairs = int(nrows.sum())
    first = np.cumsum(nrows) - nrows                              # each triangle's first pair
    row = (np.repeat(r0 - first, nrows) + np.arange(n_pairs)).astype(np.float64)
    xl = np.full(n_pairs, np.inf)
    xr = np.full(n_pairs, -np.inf)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        # Edge i -> j; a row crosses it when it lies between the ends' y (a horizontal edge never counts).
        ya, yb, xa, xb = y[i], y[j], x[i], x[j]
        lo = np.repeat(np.where(yb != ya, np.minimum(ya, yb), np.inf), nrows)
        hi = np.repeat(np.maximum(ya, yb), nrows)
        hit = (row >= lo) & (row <= hi)
        dy = yb - ya
        xc = row - np.repeat(ya, nrows)
        xc *= np.repeat(xb - xa, nrows)
        xc /= np.repeat(np.where(dy != 0.0, dy, 1.0), nrows)
        xc += np.repeat(xa, nrows)
        np.minimum(xl, xc, out=xl, where=hit)
        np.maximum(xr, xc, out=xr, where=hit)
    with np.errstate(invalid="ignore"):
        c_start = np.clip(np.ceil(xl), 0, w)
        c_end = np.clip(np.floor(xr), -1, w - 1)
    count = np.where(np.isfinite(xl) & np.isfinite(xr), c_end - c_start + 1, 0).clip(0).astype(np.int64)
    tri = np.repeat(np.arange(len(idx)), nrows)
    keep = count > 0
    tri, row, c_start, count = tri[keep], row[keep], c_start[keep], count[keep]
    if len(tri) == 0:
        return empty
    pix_start = row.astype(np.int64) * w + c_start.astype(np.int64)
    slope = A.take(tri)
    iz_start = slope * c_start + B.take(tri) * row + C.take(tri)
    # Fragments.
    m = int(count.sum())
    span_first = np.cumsum(count) - count
    off = np.arange(m) - np.repeat(span_first, count)
    pix = np.repeat(pix_start, count) + off
    izf = np.repeat(iz_start, count) + np.repeat(slope, count) * off
    # Z-buffer: most pixels hold one fragment (front faces of a surface rarely overlap); only pixels covered
    # more than once need the (slower) unbuffered maximum.
    hits = np.bincount(pix, minlength=h * w)
    multi = hits[pix] > 1
    win = ~multi
    if multi.any():
        m_pix, m_iz = pix[multi], izf[multi]
        zbuf = np.zeros(h * w)
        np.maximum.at(zbuf, m_pix, m_iz)
        win[multi] = m_iz >= zbuf[m_pix]
    return pix[win], idx[np.repeat(tri, count)[win]].astype(np.int32)


def face_image(uv: np.ndarray, depth: np.ndarray, faces: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(height, width) int32 face index per pixel, -1 where none; where fragments tie, the later one (the
    sequential scatter's last write, as the former renderer drew)."""
    w, h = size
    out = np.full(h * w, -1, np.int32)
    pix, face = rasterize_fragments(uv, depth, faces, size)
    out[pix] = face
    return out.reshape(h, w)


def draw_model(renderer, image: np.ndarray, T_cam_preop: np.ndarray, colour: tuple[int, int, int]) -> None:
    """The former ``OverlayRenderer._draw_model``: blends ``renderer.model`` into ``image`` in place."""
    R, t = T_cam_preop[:3, :3], T_cam_preop[:3, 3]
    model, K = renderer.model, renderer.K
    verts = model.vertices @ R.T + t
    cents = renderer._centroids @ R.T + t
    facing = np.einsum("ij,ij->i", renderer._normals @ R.T, cents)
    front = np.flatnonzero(facing < 0)
    z = verts[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = np.where(z > 0, z, np.nan)
        uv = np.stack([K[0, 0] * verts[:, 0] / zs + K[0, 1] * verts[:, 1] / zs + K[0, 2],
                       K[1, 1] * verts[:, 1] / zs + K[1, 2]], axis=1)
    pix, local = rasterize_fragments(uv, z, model.faces[front], renderer.size)
    cf = cents[front]
    dist = np.sqrt(np.einsum("ij,ij->i", cf, cf))
    shade = 0.3 + 0.7 * np.clip(-facing[front] / np.where(dist > 0, dist, 1.0), 0.0, 1.0)
    if len(pix) == 0:
        return
    w = renderer.size[0]
    a = float(renderer.cfg.alpha)
    px = image.reshape(-1).view(np.dtype((np.void, 3)))
    base = np.asarray(colour, np.float32)
    col = (base[None, :] * (shade.astype(np.float32) * a)[:, None] + 0.5).astype(np.uint8)
    under = px.take(pix).view(np.uint8).reshape(-1, 3)
    blended = cv2.addWeighted(under, 1.0 - a, col.take(local, axis=0), 1.0, 0.0)
    px[pix] = np.ascontiguousarray(blended).reshape(-1).view(px.dtype)
    rows, cols = np.divmod(pix, w)
    r0, c0 = rows.min() - 1, cols.min() - 1
    mask = np.zeros((rows.max() - r0 + 2, cols.max() - c0 + 2), np.uint8)
    mask[rows - r0, cols - c0] = 1
    edge = mask > cv2.erode(mask, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    er, ec = np.nonzero(edge)
    e = (er + r0) * w + (ec + c0)
    on = px.take(e).view(np.uint8).reshape(-1, 3)
    px[e] = (on.astype(np.float32) * 0.5 + base * 0.35).astype(np.uint8).reshape(-1).view(px.dtype)
