"""Plane geometry on batches of points: point-in-polygon and wall crossings.

Pure numpy. Coordinates are a site's local frame in metres (x east, y north).
"""

from __future__ import annotations

import numpy as np

__all__ = ["points_in_polygon", "distance_to_polygon_m", "count_wall_crossings", "polygon_area_m2"]


def points_in_polygon(points_m: np.ndarray, polygon_m: np.ndarray) -> np.ndarray:
    """Which points lie inside a simple polygon (even-odd ray casting).

    Parameters
    ----------
    points_m : (n, 2) float
        Query points; rows with NaN are reported as outside.
    polygon_m : (v, 2) float, v >= 3
        Polygon vertices in order (open: the last vertex is not repeated).

    Returns
    -------
    inside : (n,) bool
    """
    points_m = np.atleast_2d(np.asarray(points_m, dtype=float))
    polygon_m = np.asarray(polygon_m, dtype=float)
    if polygon_m.ndim != 2 or polygon_m.shape[1] != 2 or polygon_m.shape[0] < 3:
        raise ValueError(f"Expected polygon_m of shape (v >= 3, 2), got {polygon_m.shape}")
    x = points_m[:, 0:1]
    y = points_m[:, 1:2]
    x1, y1 = polygon_m[:, 0], polygon_m[:, 1]
    x2, y2 = np.roll(x1, -1), np.roll(y1, -1)
    straddles = (y1 > y) != (y2 > y)  # (n, v): edge crosses the horizontal line through the point
    with np.errstate(divide="ignore", invalid="ignore"):
        x_cross = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
    crossings = np.count_nonzero(straddles & (x < x_cross), axis=1)
    return (crossings % 2 == 1) & np.isfinite(points_m).all(axis=1)


def distance_to_polygon_m(points_m: np.ndarray, polygon_m: np.ndarray) -> np.ndarray:
    """How far each point lies outside a simple polygon: 0 inside, else the distance to its
    nearest edge (m).

    Parameters
    ----------
    points_m : (n, 2) float
    polygon_m : (v, 2) float, v >= 3, open

    Returns
    -------
    distance_m : (n,) float; NaN for points with NaN
    """
    points_m = np.atleast_2d(np.asarray(points_m, dtype=float))
    polygon_m = np.asarray(polygon_m, dtype=float)
    a = polygon_m[None, :, :]  # (1, v, 2) edge starts
    b = np.roll(polygon_m, -1, axis=0)[None, :, :]
    p = points_m[:, None, :]  # (n, 1, 2)
    ab = b - a
    length2 = np.maximum((ab ** 2).sum(axis=2), 1e-18)
    t = np.clip(((p - a) * ab).sum(axis=2) / length2, 0.0, 1.0)  # (n, v): nearest point on each edge
    nearest = a + t[..., None] * ab
    distance = np.sqrt(((p - nearest) ** 2).sum(axis=2)).min(axis=1)
    distance = np.where(points_in_polygon(points_m, polygon_m), 0.0, distance)
    return np.where(np.isfinite(points_m).all(axis=1), distance, np.nan)


def count_wall_crossings(
    start_m: np.ndarray, end_m: np.ndarray, walls_m: np.ndarray
) -> np.ndarray:
    """How many wall segments each straight path crosses, and which.

    Parameters
    ----------
    start_m : (n, 2) float
        Path start points (for example tag positions).
    end_m : (m, 2) float
        Path end points (for example anchor positions); every start is paired with every end.
    walls_m : (w, 2, 2) float
        Wall segments as ``[[x_from, y_from], [x_to, y_to]]``.

    Returns
    -------
    crossed : (n, m, w) bool
        ``crossed[i, j, k]`` is True when the path start i -> end j properly intersects wall k.
        Sum over the last axis for the count.
    """
    start_m = np.atleast_2d(np.asarray(start_m, dtype=float))[:, None, None, :]
    end_m = np.atleast_2d(np.asarray(end_m, dtype=float))[None, :, None, :]
    walls_m = np.asarray(walls_m, dtype=float).reshape(-1, 2, 2)
    w_from = walls_m[None, None, :, 0, :]
    w_to = walls_m[None, None, :, 1, :]

    def cross(o, a, b):
        return (a[..., 0] - o[..., 0]) * (b[..., 1] - o[..., 1]) - (a[..., 1] - o[..., 1]) * (
            b[..., 0] - o[..., 0]
        )

    d1 = cross(w_from, w_to, start_m)
    d2 = cross(w_from, w_to, end_m)
    d3 = cross(start_m, end_m, w_from)
    d4 = cross(start_m, end_m, w_to)
    return (d1 * d2 < 0) & (d3 * d4 < 0)


def polygon_area_m2(polygon_m: np.ndarray) -> float:
    """Area of a simple polygon by the shoelace formula."""
    p = np.asarray(polygon_m, dtype=float)
    x, y = p[:, 0], p[:, 1]
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2.0)
