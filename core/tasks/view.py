"""Plan views: how a plan describes itself as drawing primitives, so that the live image overlay,
the 3D view and the page draw any gesture's plan without knowing its names.

A plan's ``view()`` returns a :class:`PlanView` of frozen primitives — :class:`Point`,
:class:`Polyline`, :class:`Arrow`, :class:`Frame`, :class:`Mask` — and labelled :class:`Figure`\\ s
with their units (shown as given: "mm", "°", "%", "px"). Geometry is given in left-image pixels
``uv`` and/or in the left camera frame ``xyz_cam`` (metres, OpenCV axes); the server projects 3D
primitives into the image with the camera model and maps them to the world with ``T_world_cam``
for the 3D view; a primitive with pixels only is drawn on the image only. Colours are RGB 0–255
(masks RGBA). :meth:`PlanView.to_json` is what the page receives (masks without their pixels).

:func:`ray_pixel` turns a click in the 3D view (a ray) into the left-image pixel where the ray
meets the scene's measured depth, so a 3D click is the same input as a click on the image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Point", "Polyline", "Arrow", "Frame", "Mask", "Figure", "PlanView", "Primitive", "ray_pixel",
           "MARKERS"]

MARKERS = ("dot", "ring", "diamond", "cross")


def _color(c: Any, n: int = 3) -> tuple[int, ...]:
    t = tuple(int(x) for x in c)
    if len(t) != n or any(not 0 <= x <= 255 for x in t):
        raise ValueError(f"a colour is {n} integers in 0–255, got {c!r}")
    return t


def _coords(a: Any, dim: int, name: str, rows: int | None = None, min_rows: int = 1) -> np.ndarray | None:
    """``a`` as a read-only float array of shape (dim,) when rows is None, else (N, dim)."""
    if a is None:
        return None
    arr = np.array(a, dtype=float)
    if rows is None:
        if arr.shape != (dim,):
            raise ValueError(f"{name} must have shape ({dim},), got {arr.shape}")
    else:
        arr = arr.reshape(-1, dim) if arr.size % dim == 0 and arr.ndim <= 2 else arr
        if arr.ndim != 2 or arr.shape[1] != dim or (rows > 0 and arr.shape[0] != rows) or arr.shape[0] < min_rows:
            want = f"({rows}, {dim})" if rows > 0 else f"(N ≥ {min_rows}, {dim})"
            raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite")
    arr.setflags(write=False)
    return arr


def _lst(a: np.ndarray | None, digits: int = 6) -> list | None:
    return None if a is None else np.round(a, digits).tolist()


def _check_id(id: str, label: str) -> None:
    if not isinstance(id, str) or not id:
        raise ValueError("a primitive needs a non-empty id")
    if not isinstance(label, str):
        raise ValueError("a primitive's label is a string")


@dataclass(frozen=True, kw_only=True)
class Point:
    """A marked point: ``uv`` (pixels) and/or ``xyz_cam`` (m); ``marker`` one of :data:`MARKERS`;
    ``edit``: the plan-edit field a surgeon sets by dragging it (``{edit: [u, v]}``, see
    ``Supervisor.edit_plan``), None when it cannot be dragged."""

    id: str
    label: str
    uv: Any = None
    xyz_cam: Any = None
    color: tuple[int, int, int] = (255, 255, 255)
    marker: str = "dot"
    edit: str | None = None

    def __post_init__(self) -> None:
        _check_id(self.id, self.label)
        object.__setattr__(self, "uv", _coords(self.uv, 2, f"{self.id}.uv"))
        object.__setattr__(self, "xyz_cam", _coords(self.xyz_cam, 3, f"{self.id}.xyz_cam"))
        object.__setattr__(self, "color", _color(self.color))
        if self.uv is None and self.xyz_cam is None:
            raise ValueError(f"point {self.id!r} needs uv or xyz_cam")
        if self.marker not in MARKERS:
            raise ValueError(f"marker must be one of {MARKERS}, got {self.marker!r}")

    def to_json(self) -> dict:
        return {"type": "point", "id": self.id, "label": self.label, "color": list(self.color),
                "uv": _lst(self.uv, 3), "xyz_cam": _lst(self.xyz_cam), "marker": self.marker, "edit": self.edit}


@dataclass(frozen=True, kw_only=True)
class Polyline:
    """A line through N ≥ 2 points, in ``uv`` (N×2 pixels) and/or ``xyz_cam`` (N×3 m); ``closed``
    joins the last point to the first; ``dashed`` draws it dashed."""

    id: str
    label: str
    uv: Any = None
    xyz_cam: Any = None
    color: tuple[int, int, int] = (255, 255, 255)
    closed: bool = False
    dashed: bool = False

    def __post_init__(self) -> None:
        _check_id(self.id, self.label)
        object.__setattr__(self, "uv", _coords(self.uv, 2, f"{self.id}.uv", rows=0, min_rows=2))
        object.__setattr__(self, "xyz_cam", _coords(self.xyz_cam, 3, f"{self.id}.xyz_cam", rows=0, min_rows=2))
        object.__setattr__(self, "color", _color(self.color))
        if self.uv is None and self.xyz_cam is None:
            raise ValueError(f"polyline {self.id!r} needs uv or xyz_cam")

    def to_json(self) -> dict:
        return {"type": "polyline", "id": self.id, "label": self.label, "color": list(self.color),
                "uv": _lst(self.uv, 3), "xyz_cam": _lst(self.xyz_cam), "closed": bool(self.closed),
                "dashed": bool(self.dashed)}


@dataclass(frozen=True, kw_only=True)
class Arrow:
    """An arrow from its first to its second point: ``uv`` (2×2 pixels) and/or ``xyz_cam`` (2×3 m)."""

    id: str
    label: str
    uv: Any = None
    xyz_cam: Any = None
    color: tuple[int, int, int] = (255, 255, 255)

    def __post_init__(self) -> None:
        _check_id(self.id, self.label)
        object.__setattr__(self, "uv", _coords(self.uv, 2, f"{self.id}.uv", rows=2))
        object.__setattr__(self, "xyz_cam", _coords(self.xyz_cam, 3, f"{self.id}.xyz_cam", rows=2))
        object.__setattr__(self, "color", _color(self.color))
        if self.uv is None and self.xyz_cam is None:
            raise ValueError(f"arrow {self.id!r} needs uv or xyz_cam")

    def to_json(self) -> dict:
        return {"type": "arrow", "id": self.id, "label": self.label, "color": list(self.color),
                "uv": _lst(self.uv, 3), "xyz_cam": _lst(self.xyz_cam)}


@dataclass(frozen=True, kw_only=True)
class Frame:
    """A coordinate frame (e.g. a grasp pose): ``T_cam`` 4×4 in the left camera frame (m), axes drawn
    ``size_m`` long (x red, y green, z blue)."""

    id: str
    label: str
    T_cam: Any
    size_m: float = 0.005
    color: tuple[int, int, int] = (255, 255, 255)

    def __post_init__(self) -> None:
        _check_id(self.id, self.label)
        T = np.array(self.T_cam, dtype=float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"frame {self.id!r}: T_cam must be a finite 4×4 pose, got shape {T.shape}")
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError(f"frame {self.id!r}: T_cam's rotation is not a rotation")
        T.setflags(write=False)
        object.__setattr__(self, "T_cam", T)
        if not (math.isfinite(self.size_m) and self.size_m > 0):
            raise ValueError(f"frame {self.id!r}: size_m must be positive, got {self.size_m}")
        object.__setattr__(self, "color", _color(self.color))

    def to_json(self) -> dict:
        return {"type": "frame", "id": self.id, "label": self.label, "color": list(self.color),
                "T_cam": _lst(self.T_cam), "size_m": float(self.size_m)}


@dataclass(frozen=True, kw_only=True)
class Mask:
    """A region of the left image (``array``: H×W bool), drawn translucent in ``color_rgba``."""

    id: str
    label: str
    array: Any
    color_rgba: tuple[int, int, int, int] = (80, 200, 255, 110)

    def __post_init__(self) -> None:
        _check_id(self.id, self.label)
        a = np.asarray(self.array)
        if a.ndim != 2 or a.size == 0:
            raise ValueError(f"mask {self.id!r} must be a non-empty H×W array, got shape {a.shape}")
        a = a.astype(bool, copy=True)
        a.setflags(write=False)
        object.__setattr__(self, "array", a)
        object.__setattr__(self, "color_rgba", _color(self.color_rgba, 4))

    def to_json(self) -> dict:
        return {"type": "mask", "id": self.id, "label": self.label, "color": list(self.color_rgba),
                "shape": list(self.array.shape), "fraction": round(float(self.array.mean()), 6)}


Primitive = Point | Polyline | Arrow | Frame | Mask


@dataclass(frozen=True, kw_only=True)
class Figure:
    """A labelled number for the surgeon, in the unit it is shown in (``value`` None: not known)."""

    label: str
    value: float | None
    unit: str = ""
    digits: int = 1

    def __post_init__(self) -> None:
        if not isinstance(self.label, str) or not self.label:
            raise ValueError("a figure needs a label")
        if self.value is not None:
            v = float(self.value)
            object.__setattr__(self, "value", v if math.isfinite(v) else None)
        if not 0 <= int(self.digits) <= 9:
            raise ValueError("digits must be in 0–9")

    def to_json(self) -> dict:
        return {"label": self.label, "value": self.value, "unit": self.unit, "digits": int(self.digits)}


@dataclass(frozen=True, kw_only=True)
class PlanView:
    """A plan's drawing: primitives (unique ids) and figures."""

    primitives: tuple[Primitive, ...] = ()
    figures: tuple[Figure, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "primitives", tuple(self.primitives))
        object.__setattr__(self, "figures", tuple(self.figures))
        ids = [p.id for p in self.primitives]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"primitive ids must be unique; repeated: {', '.join(dup)}")
        for p in self.primitives:
            if not isinstance(p, (Point, Polyline, Arrow, Frame, Mask)):
                raise TypeError(f"not a view primitive: {type(p).__name__}")
        for f in self.figures:
            if not isinstance(f, Figure):
                raise TypeError(f"not a Figure: {type(f).__name__}")

    def get(self, id: str) -> Primitive | None:
        return next((p for p in self.primitives if p.id == id), None)

    def masks(self) -> list[Mask]:
        return [p for p in self.primitives if isinstance(p, Mask)]

    def to_json(self) -> dict:
        return {"primitives": [p.to_json() for p in self.primitives], "figures": [f.to_json() for f in self.figures]}


def ray_pixel(origin_cam: Any, direction_cam: Any, depth: np.ndarray, camera: Any, *,
              near: float = 0.005, far: float = 0.5, step: float = 2.5e-4) -> np.ndarray | None:
    """Where a ray meets the scene, as a left-image pixel (u, v), or None when it meets nothing.

    ``origin_cam``, ``direction_cam``: the ray in the left camera frame (m); ``depth``: H×W z-depth
    of the left image (m; NaN or ≤ 0 where unknown), e.g. ``Z = f·b/d`` from the measured
    disparity. The ray is sampled every ``step`` from ``near`` to ``far`` along it; the hit is where
    it first passes from in front of the depth at its pixel to behind it (linearly refined between
    the two samples); a ray that never does (it misses, or starts behind the surface) gives None.
    """
    o = np.asarray(origin_cam, dtype=float).reshape(3)
    d = np.asarray(direction_cam, dtype=float).reshape(3)
    n = float(np.linalg.norm(d))
    if not (np.isfinite(o).all() and np.isfinite(d).all()) or n < 1e-12:
        return None
    d = d / n
    depth = np.asarray(depth, dtype=float)
    h, w = depth.shape[:2]
    s = np.arange(near, far, step)
    P = o[None, :] + s[:, None] * d[None, :]
    front = P[:, 2] > 1e-6
    uv = np.full((len(s), 2), -1.0)
    uv[front] = camera.project(P[front])
    ui, vi = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    inside = front & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    Z = np.full(len(s), np.nan)
    Z[inside] = depth[vi[inside], ui[inside]]
    valid = inside & np.isfinite(Z) & (Z > 0)
    behind = valid & (P[:, 2] >= Z)
    front = valid & ~behind
    cross = np.flatnonzero(behind[1:] & front[:-1]) + 1      # in front of the surface, then behind it
    if cross.size == 0:
        return None
    i = int(cross[0])
    g0, g1 = Z[i - 1] - P[i - 1, 2], Z[i] - P[i, 2]             # > 0 in front of the surface, ≤ 0 behind
    a = g0 / (g0 - g1) if g0 != g1 else 1.0
    p = P[i - 1] + a * (P[i] - P[i - 1])
    return camera.project(p[None])[0]
