"""Numba kernels of the silhouette test (private: call them through
:mod:`workers.tracker.silhouette`, which validates shapes, dtypes and units).

Pixel convention (OpenCV's): pixel ``(x, y)`` is centred on the image coordinates
``(x, y)``; a pixel is set when its centre lies inside a triangle (edges included) or
inside a square. Coordinates are floats at the silhouette's own (reduced) scale. A
``window`` (4,) int64 ``x_lo, x_hi, y_lo, y_hi`` (inclusive, within the image) limits the
triangle kernels to the pixels a limb's poses can reach.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


# ``inline="always"``: inlined at numba's IR level the helpers let LLVM see through the
# returned tuple; called, they made the kernels 1.6 times slower (measured, 24k faces).
@njit(cache=True, inline="always")
def _triangle(pixels: np.ndarray, faces: np.ndarray, f: int, window: np.ndarray,
              one_sided: bool) -> tuple[bool, float, float, float, float, float, float, float,
                                        int, int, int, int]:
    """Face ``f``'s corners, 1 / signed area and pixel box in the window (first: draw it?).

    Not drawn: a zero or NaN area, a corner not finite, a back face when ``one_sided``, a
    box without a pixel centre in the window.
    """
    a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
    x0, y0 = pixels[a, 0], pixels[a, 1]
    x1, y1 = pixels[b, 0], pixels[b, 1]
    x2, y2 = pixels[c, 0], pixels[c, 1]
    area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
    # The area test first: with one side drawn it turns half the faces away.
    if not (area > 0.0 or (not one_sided and area < 0.0)) or not (
            math.isfinite(x0 + y0) and math.isfinite(x1 + y1) and math.isfinite(x2 + y2)):
        return False, x0, y0, x1, y1, x2, y2, 0.0, 0, -1, 0, -1
    lo_x = max(math.ceil(min(x0, min(x1, x2))), window[0])
    hi_x = min(math.floor(max(x0, max(x1, x2))), window[1])
    lo_y = max(math.ceil(min(y0, min(y1, y2))), window[2])
    hi_y = min(math.floor(max(y0, max(y1, y2))), window[3])
    if lo_x > hi_x or lo_y > hi_y:
        return False, x0, y0, x1, y1, x2, y2, 0.0, 0, -1, 0, -1
    return True, x0, y0, x1, y1, x2, y2, 1.0 / area, lo_x, hi_x, lo_y, hi_y


@njit(cache=True, inline="always")
def _covers(x0: float, y0: float, x1: float, y1: float, x2: float, y2: float, inv: float,
            x: float, y: float) -> bool:
    """Whether (x, y) lies in the triangle (edges included): its barycentric weights."""
    # The sign of the area drops out through ``inv``.
    w0 = ((x1 - x) * (y2 - y) - (x2 - x) * (y1 - y)) * inv
    w1 = ((x2 - x) * (y0 - y) - (x0 - x) * (y2 - y)) * inv
    return w0 >= 0.0 and w1 >= 0.0 and w0 + w1 <= 1.0


@njit(cache=True)
def fill_triangles(pixels: np.ndarray, faces: np.ndarray, out: np.ndarray,
                   one_sided: bool, window: np.ndarray) -> None:
    """Set ``out`` (H, W) bool where a pixel centre lies in a triangle of ``faces``.

    ``pixels`` (V, 2) float64 image coordinates (NaN for points behind the camera: such a
    triangle is skipped), ``faces`` (F, 3) int64 indices into ``pixels``. With
    ``one_sided`` only the triangles of positive signed area (one winding in the image)
    are drawn: of a closed, consistently wound mesh that is the same silhouette (every
    ray that enters the surface leaves it again) for half the work.
    """
    for f in range(faces.shape[0]):
        draw, x0, y0, x1, y1, x2, y2, inv, lo_x, hi_x, lo_y, hi_y = _triangle(
            pixels, faces, f, window, one_sided)
        if not draw:
            continue
        for y in range(lo_y, hi_y + 1):
            for x in range(lo_x, hi_x + 1):
                if _covers(x0, y0, x1, y1, x2, y2, inv, x, y):
                    out[y, x] = True


@njit(cache=True)
def fill_squares(centres: np.ndarray, half_sizes: np.ndarray, out: np.ndarray) -> None:
    """Set ``out`` (H, W) bool where a pixel centre lies in an axis-aligned square.

    ``centres`` (N, 2) float64 image coordinates (non-finite: skipped), ``half_sizes`` (N,)
    float64 half edges in pixels.
    """
    height, width = out.shape
    for i in range(centres.shape[0]):
        cx, cy, r = centres[i, 0], centres[i, 1], half_sizes[i]
        if not math.isfinite(cx + cy + r):
            continue
        lo_x = max(math.ceil(cx - r), 0)
        hi_x = min(math.floor(cx + r), width - 1)
        lo_y = max(math.ceil(cy - r), 0)
        hi_y = min(math.floor(cy + r), height - 1)
        for y in range(lo_y, hi_y + 1):
            for x in range(lo_x, hi_x + 1):
                out[y, x] = True


@njit(cache=True)
def count_mismatch(image: np.ndarray, silhouette: np.ndarray, window: np.ndarray) -> int:
    """Pixels of the window where two (H, W) bool images differ."""
    count = 0
    for y in range(window[2], window[3] + 1):
        for x in range(window[0], window[1] + 1):
            if image[y, x] != silhouette[y, x]:
                count += 1
    return count


@njit(cache=True)
def mismatch_change(base: np.ndarray, pixels: np.ndarray, faces: np.ndarray,
                    silhouette: np.ndarray, visited: np.ndarray, stack: np.ndarray,
                    one_sided: bool, window: np.ndarray) -> int:
    """How the window's mismatch of ``base`` against ``silhouette`` changes with ``faces``.

    Each pixel the faces cover that ``base`` does not: -1 inside the silhouette, +1
    outside. Work goes with the faces' pixels, not the image's. ``visited`` (H, W) bool
    must be all False and is left so; ``stack`` (H * W,) int64 is scratch.
    """
    width = base.shape[1]
    change = 0
    top = 0
    for f in range(faces.shape[0]):
        draw, x0, y0, x1, y1, x2, y2, inv, lo_x, hi_x, lo_y, hi_y = _triangle(
            pixels, faces, f, window, one_sided)
        if not draw:
            continue
        for y in range(lo_y, hi_y + 1):
            for x in range(lo_x, hi_x + 1):
                if visited[y, x] or not _covers(x0, y0, x1, y1, x2, y2, inv, x, y):
                    continue
                visited[y, x] = True
                stack[top] = y * width + x
                top += 1
                if not base[y, x]:
                    change += -1 if silhouette[y, x] else 1
    for k in range(top):
        visited[stack[k] // width, stack[k] % width] = False
    return change


@njit(cache=True)
def project_points(points: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
                   matrix: np.ndarray, dist8: np.ndarray, scale: float, pixels: np.ndarray,
                   depth: np.ndarray) -> None:
    """Pinhole projection with OpenCV's distortion (``Camera.project``) at a scale.

    ``points`` (N, 3) world metres; ``rotation`` (3, 3) and ``translation`` (3,) world to
    camera; ``matrix`` (3, 3) intrinsics; ``dist8`` (8,) ``k1 k2 p1 p2 k3 k4 k5 k6``.
    Writes ``pixels`` (N, 2): ``(u + 0.5) * scale - 0.5`` (NaN behind the camera) and
    ``depth`` (N,): the camera z, metres.
    """
    k1, k2, p1, p2 = dist8[0], dist8[1], dist8[2], dist8[3]
    k3, k4, k5, k6 = dist8[4], dist8[5], dist8[6], dist8[7]
    for i in range(points.shape[0]):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        xc = rotation[0, 0] * px + rotation[0, 1] * py + rotation[0, 2] * pz + translation[0]
        yc = rotation[1, 0] * px + rotation[1, 1] * py + rotation[1, 2] * pz + translation[1]
        zc = rotation[2, 0] * px + rotation[2, 1] * py + rotation[2, 2] * pz + translation[2]
        depth[i] = zc
        if not zc > 0.0:
            pixels[i, 0] = np.nan
            pixels[i, 1] = np.nan
            continue
        x = xc / zc
        y = yc / zc
        r2 = x * x + y * y
        radial = (1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1.0 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        u = matrix[0, 0] * xd + matrix[0, 1] * yd + matrix[0, 2]
        v = matrix[1, 1] * yd + matrix[1, 2]
        pixels[i, 0] = (u + 0.5) * scale - 0.5
        pixels[i, 1] = (v + 0.5) * scale - 0.5
