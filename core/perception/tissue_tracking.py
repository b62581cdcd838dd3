"""Tissue tracking for the needle path planner (paper 001 §II-E.2, Fig. 2–3).

The phantom carries nine red dots: five across the edge of the tissue closest to the camera
(two on each flank and one on the wound's crest) and two pairs across the wound, each pair a
desired entry/exit point I_d, O_d. The dots are triangulated (HSV + contour centroids + stereo
pairing, as for the grasper markers); the wound is segmented by colour and its contour found with
``cv2.findContours``. From them:

* **γ** — the tissue angle of Fig. 3, the interior angle of the tissue at the wound: the angle
  between the two edge lines through the dots of each flank (:func:`tissue_angle`). A crest
  (wound on a ridge, flanks falling away by (π − γ)/2) gives γ ≤ π; a valley gives 2π minus it.
* **flank planes** — the entry flank through its two edge dots and both I_d; the exit flank
  likewise (eq. 14 fit, normals toward the camera). The wound's direction is taken
  through the midpoints of the two pairs (each pair straddles the wound).
* **stitch frame S** — origin at the midpoint of I_d O_d; x from O_d toward I'_d (I_d with its
  component along the wound removed), matching eq. 1 where I_d sits at x = +l_io/2; y out of the
  tissue (toward the camera); z = x × y along the wound (from W_t to W_b).
* **E_i, E_o, w_w** — the paper takes the wound-contour points nearest the I_d O_d line. Here the
  contour is crossed on the surface in the stitch plane: along the entry flank from I_d toward
  the wound's centre line (and from O_d on the exit flank), the wound edge is where the image value falls halfway
  from tissue to wound, located to sub-pixel precision; the result is checked against the
  OpenCV contour. w_w = ‖E_i − E_o‖, b = ‖I_d − E_i‖, l_io = ‖I_d − O_d‖.

Units: m, rad; images H×W×3 uint8 RGB; points in the left camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from core.geometry.camera import StereoCameraModel
from core.geometry.fit import Plane, fit_plane_toward_camera
from core.geometry.se3 import make_T
from core.perception.stereo_markers import RED, WOUND, segment, stereo_points, to_hsv


@dataclass(frozen=True, kw_only=True)
class Stitch:
    """One desired stitch: its marked points, the wound edges between them and its frame S (m)."""

    I_d: np.ndarray
    O_d: np.ndarray
    E_i: np.ndarray
    E_o: np.ndarray
    w_w: float
    l_io: float
    b: float
    T_C_S: np.ndarray


@dataclass(frozen=True, kw_only=True)
class TissueGeometry:
    gamma: float  # rad
    edge_dots: np.ndarray  # 5×3, exit-side first, crest dot in the middle
    stitches: tuple[Stitch, ...]
    entry_plane: Plane
    exit_plane: Plane
    wound_contour_uv: np.ndarray  # N×2, left image


def track_tissue(left: np.ndarray, right: np.ndarray, camera: StereoCameraModel,
                 entry_side: str = "right", max_contour_px: float = 3.0) -> TissueGeometry:
    """γ, I_d, O_d, E_i, E_o, w_w and S from one stereo pair (see the module docstring).

    ``entry_side`` is the image side (left image) of the entry dots I_d. Raises ValueError when
    the nine dots or the wound are not found, or the dots cannot be grouped.
    """
    if entry_side not in ("left", "right"):
        raise ValueError(f"entry_side must be 'left' or 'right', got {entry_side!r}")
    hl, hr = to_hsv(left), to_hsv(right)
    red = stereo_points(hl, hr, camera, RED, rgb=(left, right))
    if len(red.points) != 9:
        raise ValueError(f"expected 9 red dots (5 on the edge, 2 entry/exit pairs), found {len(red.points)} in both images")
    contour = _wound_contour(segment(hl, WOUND))
    edge_idx, pairs_idx = _group_dots(red.uv_left, contour)
    sign = 1.0 if entry_side == "right" else -1.0

    edge_idx = edge_idx[np.argsort(sign * red.uv_left[edge_idx, 0])]  # exit side first
    edge = red.points[edge_idx]
    gamma = tissue_angle(edge)
    I_d, O_d = [], []
    for pair in pairs_idx:
        i_in = pair[np.argmax(sign * red.uv_left[pair, 0])]
        I_d.append(red.points[i_in])
        O_d.append(red.points[pair[pair != i_in][0]])
    I_d, O_d = np.array(I_d), np.array(O_d)
    entry_plane = fit_plane_toward_camera(np.vstack([edge[3:], I_d]))
    exit_plane = fit_plane_toward_camera(np.vstack([edge[:2], O_d]))
    crest = (I_d[1] + O_d[1]) / 2 - (I_d[0] + O_d[0]) / 2  # the wound runs through both pairs' midpoints
    value = hl[..., 2].astype(np.float32)
    stitches = []
    for Ii, Oo in zip(I_d, O_d):
        T_C_S = stitch_frame(Ii, Oo, entry_plane.z + exit_plane.z, crest)
        mid = T_C_S[:3, 3]
        E_i = _wound_edge(Ii, _onto(entry_plane, mid), value, camera, contour, max_contour_px)
        E_o = _wound_edge(Oo, _onto(exit_plane, mid), value, camera, contour, max_contour_px)
        stitches.append(Stitch(I_d=Ii, O_d=Oo, E_i=E_i, E_o=E_o, w_w=float(np.linalg.norm(E_i - E_o)),
                               l_io=float(np.linalg.norm(Ii - Oo)), b=float(np.linalg.norm(Ii - E_i)), T_C_S=T_C_S))
    return TissueGeometry(gamma=gamma, edge_dots=edge, stitches=tuple(stitches), entry_plane=entry_plane,
                          exit_plane=exit_plane, wound_contour_uv=contour)


def mark_points(tis: TissueGeometry) -> np.ndarray:
    """The nine marks of a tracked tissue (camera frame, m): the five edge dots, then I_d and O_d of
    each stitch."""
    return np.vstack([tis.edge_dots] + [np.stack([s.I_d, s.O_d]) for s in tis.stitches])


@dataclass(frozen=True, kw_only=True)
class MarkMotion:
    """How the tissue's marks moved since a reference: ``T`` (4×4, camera frame) maps the reference
    marks onto where they are now (Horn's fit of the matched ones); ``matched`` marks seen within the
    gate of their reference, ``rms`` their residual after the fit (m), ``left_out`` those dropped as
    mismeasured (a dot partly hidden by an instrument: its centroid moves with the instrument's edge)."""

    T: np.ndarray
    matched: np.ndarray          # indices into the reference
    rms: float
    left_out: int

    def moved(self, P: np.ndarray) -> np.ndarray:
        """How far (m) each point of ``P`` (N×3, carried with the tissue) moved."""
        P = np.atleast_2d(np.asarray(P, dtype=float))
        return np.linalg.norm(P @ self.T[:3, :3].T + self.T[:3, 3] - P, axis=1)


def track_marks(left: np.ndarray, right: np.ndarray, camera: StereoCameraModel, reference: np.ndarray, *,
                gate: float = 0.005, outlier: float = 0.0005, min_marks: int = 5,
                required: tuple[int, ...] = ()) -> MarkMotion:
    """The tissue's rigid motion from its red marks seen now against ``reference`` (N×3, e.g.
    :func:`mark_points` of an earlier :func:`track_tissue`), for a tissue whose marks are partly hidden
    (an instrument over a dot: :func:`track_tissue` needs all nine). The dots are triangulated as in
    :func:`track_tissue`, assigned one-to-one to the reference by distance (Hungarian, scipy) within
    ``gate`` (m), rigidly fitted (Horn, :func:`core.geometry.registration.absolute_orientation`); a
    mark whose residual exceeds ``outlier`` is dropped, the worst first, and the fit redone. ValueError
    when fewer than ``min_marks`` remain, or a ``required`` reference mark (the stitch's own I_d, O_d)
    is not among them: the tissue moved beyond the gate, or too much of it is hidden. Five by default:
    a slide of one edge-dot spacing (7 mm) across the wound puts four of the five edge dots within the
    gate of their neighbours' places (a fit of those alone would say the tissue did not move), never a
    fifth mark; after the registration the arms hide up to three of the nine (suture-hard seeds
    7 100 000…7 100 003, 7 000 002: 6–9 seen)."""
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist

    from core.geometry.registration import absolute_orientation

    ref = np.asarray(reference, dtype=float).reshape(-1, 3)
    red = stereo_points(to_hsv(left), to_hsv(right), camera, RED, rgb=(left, right))
    if len(red.points) == 0:
        raise ValueError("no red marks found in both images")
    D = cdist(ref, red.points)
    i, j = linear_sum_assignment(D)
    ok = D[i, j] <= gate
    i, j = i[ok], j[ok]
    dropped = 0
    while True:
        if len(i) < min_marks:
            raise ValueError(f"only {len(i)} of the {len(ref)} marks are seen within {gate * 1e3:.0f} mm of where they "
                             f"were (at least {min_marks} needed)")
        missing = sorted(set(required) - set(i.tolist()))
        if missing:
            raise ValueError(f"the stitch's marks {missing} are not seen within {gate * 1e3:.0f} mm of where they were")
        reg = absolute_orientation(ref[i], red.points[j])
        res = np.linalg.norm(ref[i] @ reg.T[:3, :3].T + reg.T[:3, 3] - red.points[j], axis=1)
        worst = int(np.argmax(res))
        if res[worst] <= outlier or len(i) <= min_marks:
            return MarkMotion(T=reg.T, matched=np.sort(i), rms=float(np.sqrt(np.mean(res ** 2))), left_out=dropped)
        i, j = np.delete(i, worst), np.delete(j, worst)
        dropped += 1


def carry_tissue(tis: TissueGeometry, T: np.ndarray, camera: StereoCameraModel) -> TissueGeometry:
    """``tis`` moved rigidly by ``T`` (4×4, camera frame; e.g. :class:`MarkMotion`'s): its marks, wound
    edges, stitch frames and flank planes, γ and the lengths unchanged; the wound contour (pixels, for
    display) shifted by the mean image motion of the marks. For re-planning on a tissue that slid while
    an instrument hides a mark (:func:`track_tissue` needs all nine)."""
    T = np.asarray(T, dtype=float)
    R, t = T[:3, :3], T[:3, 3]

    def pts(P):
        return np.asarray(P, dtype=float) @ R.T + t

    def plane(pl: Plane) -> Plane:
        z = R @ pl.z
        return Plane(z=z, d=float(pl.d + z @ t), rms_residual=pl.rms_residual)

    stitches = tuple(Stitch(I_d=pts(st.I_d), O_d=pts(st.O_d), E_i=pts(st.E_i), E_o=pts(st.E_o), w_w=st.w_w, l_io=st.l_io,
                            b=st.b, T_C_S=T @ st.T_C_S) for st in tis.stitches)
    before = mark_points(tis)
    duv = (camera.project(pts(before)) - camera.project(before)).mean(axis=0)
    return TissueGeometry(gamma=tis.gamma, edge_dots=pts(tis.edge_dots), stitches=stitches,
                          entry_plane=plane(tis.entry_plane), exit_plane=plane(tis.exit_plane),
                          wound_contour_uv=np.asarray(tis.wound_contour_uv, dtype=float) + duv)


def tissue_angle(edge_dots: np.ndarray) -> float:
    """γ from the five edge dots ordered across the wound (crest dot in the middle), rad.

    Each flank's edge line runs through its two dots (1–2 and 4–5); γ is the angle between the
    lines' directions away from the crest when the crest dot is nearer the camera than the outer
    dots (a ridge), else 2π minus it. The crest dot itself is left out of the lines: folded over
    the crest, its centroid lies inside the tissue (by ≈ 4r/3π · sin((π−γ)/2) for radius r) and
    would bias γ low by up to a degree.
    """
    P = np.asarray(edge_dots, dtype=float).reshape(5, 3)
    u_a = (P[0] - P[1]) / np.linalg.norm(P[0] - P[1])  # away from the crest, exit flank
    u_b = (P[4] - P[3]) / np.linalg.norm(P[4] - P[3])  # away from the crest, entry flank
    angle = float(np.arccos(np.clip(u_a @ u_b, -1.0, 1.0)))
    toward_camera = -P[2] / np.linalg.norm(P[2])
    ridge = (P[2] - (P[0] + P[4]) / 2) @ toward_camera >= 0
    return angle if ridge else 2 * np.pi - angle


def stitch_frame(I_d: np.ndarray, O_d: np.ndarray, up: np.ndarray, along: np.ndarray) -> np.ndarray:
    """``T_C_S``: origin mid I_d O_d, x from O_d toward I'_d, y toward ``up``, z = x × y."""
    along = along / np.linalg.norm(along)
    x = (I_d - O_d) - ((I_d - O_d) @ along) * along
    if np.linalg.norm(x) < 1e-6:
        raise ValueError("entry and exit points coincide across the wound")
    x /= np.linalg.norm(x)
    z = np.cross(x, up)
    z /= np.linalg.norm(z)
    return make_T(np.column_stack([x, np.cross(z, x), z]), (I_d + O_d) / 2)


def _wound_contour(mask: np.ndarray) -> np.ndarray:
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        raise ValueError("no wound found in the left image")
    c = max(contours, key=cv2.contourArea)
    if cv2.contourArea(c) < 50:
        raise ValueError("wound too small in the left image (< 50 px²)")
    return c.reshape(-1, 2).astype(float)


def _group_dots(uv: np.ndarray, contour: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
    """Split the nine dots into the five edge dots and two pairs by their position along the
    wound's principal axis (the edge lies beyond one end of the wound, each pair across it)."""
    c = contour.mean(axis=0)
    _, _, Vt = np.linalg.svd(contour - c)
    t = (uv - c) @ Vt[0]
    order = np.argsort(t)
    best = None
    for groups in ((order[:5], order[5:7], order[7:]), (order[4:], order[:2], order[2:4])):
        spread = sum(np.ptp(t[g]) for g in groups)
        if best is None or spread < best[0]:
            best = (spread, groups)
    spread, (edge, p1, p2) = best
    gaps = [abs(np.median(t[a]) - np.median(t[b])) for a, b in ((edge, p1), (edge, p2), (p1, p2))]
    if min(gaps) < 2 * max(np.ptp(t[g]) for g in (edge, p1, p2)):
        raise ValueError("cannot tell the edge dots from the entry/exit pairs along the wound")
    return edge, [p1, p2]


def _onto(plane: Plane, p: np.ndarray) -> np.ndarray:
    """Orthogonal projection of a point onto a plane."""
    return p - (p @ plane.z - plane.d) * plane.z


def _wound_edge(P0: np.ndarray, V: np.ndarray, value: np.ndarray, camera: StereoCameraModel,
                contour: np.ndarray, max_contour_px: float) -> np.ndarray:
    """Where the surface path P0 → V (on one flank, in the stitch plane) enters the wound.

    V is the stitch-frame origin projected onto the flank: on the wound's centre line."""
    L = np.linalg.norm(V - P0)
    tau = np.linspace(min(0.0015 / L, 0.4), 1.0, 400)
    P = P0 + np.outer(tau, V - P0)
    uv = camera.project(P).astype(np.float32)
    f = cv2.remap(value, uv[:, 0].copy(), uv[:, 1].copy(), cv2.INTER_LINEAR).reshape(-1)
    n = len(f) // 10
    tissue, wound = np.median(f[:n]), np.median(f[-n:])
    if tissue - wound < 30:
        raise ValueError("no wound edge between the entry/exit dot and the crest")
    level = (tissue + wound) / 2
    k = int(np.argmax(f < level))
    w = (f[k - 1] - level) / (f[k - 1] - f[k]) if k > 0 else 0.0
    E = P0 + (tau[k - 1] + w * (tau[k] - tau[k - 1])) * (V - P0) if k > 0 else P[0]
    d = np.min(np.linalg.norm(contour - camera.project(E)[0], axis=1))
    if d > max_contour_px:
        raise ValueError(f"wound edge {d:.1f} px off the wound contour")
    return E
