"""Polylines (N×D vertices, any D): arc length, resampling by arc length, self-crossings.

One home for what the thread's simulator, tracer and planner all do to a centreline."""

from __future__ import annotations

import numpy as np


def arc_length(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length at each vertex (same unit as the points), starting at 0."""
    P = np.asarray(points, dtype=float)
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])


def _interp(P: np.ndarray, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, s, P[:, k]) for k in range(P.shape[1])], axis=1)


def resample(points: np.ndarray, step: float, min_segments: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Vertices at equal arc-length spacing (≈ ``step``, at least ``min_segments`` segments) from the
    first vertex to the last, and their arc lengths. Repeated vertices are dropped first; a polyline
    of zero length gives its first vertex alone."""
    P = np.asarray(points, dtype=float)
    P = P[np.concatenate([[True], np.linalg.norm(np.diff(P, axis=0), axis=1) > 0])]
    s = arc_length(P)
    if s[-1] <= 0:
        return P[:1], s[:1]
    t = np.linspace(0.0, s[-1], max(int(round(s[-1] / step)), min_segments) + 1)
    return _interp(P, s, t), t


def resample_on_grid(points: np.ndarray, step: float, anchor: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Vertices every ``step`` on the arc-length grid through ``anchor`` (so ``anchor`` itself is a
    vertex when it lies on the polyline), both end points kept; and their arc lengths."""
    P = np.asarray(points, dtype=float)
    s = arc_length(P)
    t = np.arange(np.mod(anchor, step), s[-1], step)
    t = np.unique(np.concatenate([[0.0], t, [s[-1]]]))
    t = t[np.concatenate([[True], np.diff(t) > 1e-9 * step])]
    return _interp(P, s, t), t


def self_crossings(xy: np.ndarray) -> list[tuple[int, float, int, float]]:
    """Proper intersections between non-adjacent segments of a 2-D polyline: ``(i, ti, j, tj)`` with
    i < j, the crossing at ``xy[i] + ti·(xy[i+1] − xy[i]) = xy[j] + tj·(xy[j+1] − xy[j])``."""
    xy = np.asarray(xy, dtype=float)
    a, r = xy[:-1], np.diff(xy, axis=0)
    qp = a[None, :, :] - a[:, None, :]                       # [i, j] = a_j − a_i
    den = r[:, None, 0] * r[None, :, 1] - r[:, None, 1] * r[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (qp[..., 0] * r[None, :, 1] - qp[..., 1] * r[None, :, 0]) / den
        w = (qp[..., 0] * r[:, None, 1] - qp[..., 1] * r[:, None, 0]) / den
    i, j = np.nonzero(np.triu((np.abs(den) > 1e-15) & (t >= 0) & (t < 1) & (w >= 0) & (w < 1), k=2))
    return [(int(ii), float(t[ii, jj]), int(jj), float(w[ii, jj])) for ii, jj in zip(i, j)]
