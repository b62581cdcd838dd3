"""The plan's drawing on the live left image, from its view primitives (``core.tasks.view``).

Every primitive becomes pixels of the left image: those given in pixels (``uv``) as they are,
those given only in the camera frame (``xyz_cam``) projected with the frame's camera model
(points behind the camera are dropped); a frame becomes its origin and the tips of its three
axes; a mask becomes a PNG the page loads from ``mask_url(id)``. Nothing here knows a gesture:
the page draws ``primitives`` by type, names the marks by their labels, and lists ``figures``
with their units. ``points`` maps each point's id to its pixel (a convenience for scripts).
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np


def _uv(a: Any) -> list[float] | None:
    try:
        u, v = float(a[0]), float(a[1])
    except (TypeError, ValueError, IndexError):
        return None
    return [round(u, 3), round(v, 3)] if math.isfinite(u) and math.isfinite(v) else None


def _project(camera: Any, xyz: Any) -> list[list[float]] | None:
    """N×3 camera-frame points → N pixels, or None when there is no camera or one is behind it."""
    if camera is None or xyz is None:
        return None
    P = np.asarray(xyz, dtype=float).reshape(-1, 3)
    if not np.isfinite(P).all() or (P[:, 2] <= 1e-6).any():
        return None
    return [[round(float(u), 3), round(float(v), 3)] for u, v in camera.project(P)]


def _pixels(p: dict, camera: Any) -> list[list[float]] | None:
    if p.get("uv") is not None:
        uv = np.asarray(p["uv"], dtype=float).reshape(-1, 2)
        return [_uv(x) for x in uv] if np.isfinite(uv).all() else None
    return _project(camera, p.get("xyz_cam"))


def plan_overlay(view: Any, camera: Any = None, mask_url: Callable[[str], str] | None = None) -> dict:
    """``view``: a ``PlanView`` or its ``to_json()``; ``camera``: the left camera model (for 3D
    primitives and the image size). Returns ``{"size", "primitives", "points", "figures"}``."""
    j = view.to_json() if hasattr(view, "to_json") else dict(view or {})
    out: dict[str, Any] = {"primitives": [], "points": {}, "figures": list(j.get("figures") or [])}
    if camera is not None:
        out["size"] = [int(camera.width), int(camera.height)]
    for p in j.get("primitives") or []:
        t, base = p.get("type"), {"type": p.get("type"), "id": p.get("id"), "label": p.get("label", ""),
                                  "color": p.get("color")}
        if t == "point":
            px = _pixels(p, camera)
            if px:
                out["primitives"].append({**base, "uv": px[0], "marker": p.get("marker", "dot"),
                                          "edit": p.get("edit")})
                out["points"][p["id"]] = px[0]
        elif t in ("polyline", "arrow"):
            px = _pixels(p, camera)
            if px and len(px) >= 2:
                extra = {"closed": bool(p.get("closed")), "dashed": bool(p.get("dashed"))} if t == "polyline" else {}
                out["primitives"].append({**base, "uv": px, **extra})
        elif t == "frame":
            T = np.asarray(p.get("T_cam"), dtype=float)
            s = float(p.get("size_m", 0.005))
            px = _project(camera, [T[:3, 3]] + [T[:3, 3] + s * T[:3, k] for k in range(3)])
            if px:
                out["primitives"].append({**base, "origin": px[0], "axes": px[1:]})
        elif t == "mask" and mask_url is not None:
            out["primitives"].append({**base, "url": mask_url(p["id"])})
    return out


def mask_png(mask: np.ndarray, color_rgba: Any) -> bytes | None:
    """A translucent RGBA PNG of a boolean mask (``color_rgba`` where it is set, clear elsewhere)."""
    import cv2

    m = np.asarray(mask, dtype=bool)
    rgba = np.zeros(m.shape + (4,), np.uint8)
    rgba[m] = tuple(int(c) for c in color_rgba)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    return buf.tobytes() if ok else None
