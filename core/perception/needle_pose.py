"""Needle pose from the colour-coded needle grasper (paper 001 §II-E.1, eq. 9–10, 14–15, Fig. 5).

Per stereo frame: segment the two green and two blue 4 mm² grasper markers (and the yellow
needle tip), triangulate their contour centroids, fit the grasper plane with the normal toward
the camera (eq. 14), and build the grasper frame Gr: origin on the first green marker, x along
the green–green line, z the plane normal, y = z × x. The needle-centre frame is
``T_C_NC = T_C_Gr · T_Gr_NC`` (eq. 8) with ``T_Gr_NC`` registered from the needle tip at the grasp
(:func:`core.geometry.registration.register_needle_to_grasper`). A constant-velocity Kalman
filter (eq. 15) smooths the origins of NC and Gr and carries them through marker occlusion; the
orientation is a ten-sample moving average (the paper averages the plane normal over ten
samples; we average the whole rotation, chordal mean).

Fig. 5's numbers are not readable in the extracted text, so the grasper CAD below is ours, sized
as the paper's extracting-arm grasper (9.9 × 10.0 × 7.0 mm) holding a CTX needle (48 mm half
circle, d_c = 30.6 mm). Which green marker is the origin is fixed by chirality: the blue markers
lie on the +y side of Gr. Units: m, rad, s.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.geometry.camera import StereoCameraModel
from core.geometry.fit import Plane, fit_plane_toward_camera
from core.geometry.se3 import make_T
from core.perception.stereo_markers import BLUE, GREEN, YELLOW, stereo_points, to_hsv

CTX_RADIUS = 0.048 / np.pi  # m: CTX needle, 48 mm arc on a half circle → d_c = 30.6 mm


@dataclass(frozen=True, kw_only=True)
class GrasperGeometry:
    """Our CAD of the needle grasper (Fig. 5), in the grasper frame Gr (m).

    Marker centres lie on the top face (z = 0, facing the camera); markers are ``marker_side``
    squares (2 mm → 4 mm²). The needle lies in the plane z = −d_z; its centre is
    ``[d_x, 0, −d_z]`` (eq. 10a), so the needle passes through the slot at x = d_x + r_n.
    """

    green: np.ndarray = field(default_factory=lambda: np.array([[0.0, 0.0, 0.0], [0.006, 0.0, 0.0]]))
    blue: np.ndarray = field(default_factory=lambda: np.array([[0.0, 0.005, 0.0], [0.006, 0.005, 0.0]]))
    marker_side: float = 0.002
    body_min: np.ndarray = field(default_factory=lambda: np.array([-0.0025, -0.0025, -0.007]))
    body_max: np.ndarray = field(default_factory=lambda: np.array([0.0074, 0.0075, 0.0]))
    needle_radius: float = CTX_RADIUS
    d_z: float = 0.0035
    slot_x: float = 0.00245

    @property
    def d_x(self) -> float:
        """x offset of the needle centre in Gr (m); negative: the needle arcs away from the body."""
        return self.slot_x - self.needle_radius


@dataclass(frozen=True, kw_only=True)
class GrasperMeasurement:
    """One frame's grasper frame from the four markers, and the needle tip when it was seen."""

    T_C_Gr: np.ndarray
    plane: Plane
    markers_C: np.ndarray  # 4×3: green origin, green x, blue, blue (m)
    p_C_NT: np.ndarray | None  # needle tip (m), None when not seen


@dataclass(frozen=True, kw_only=True)
class KalmanState:
    """State ν = [p_NC, v_NC, p_Gr, v_Gr] (12, m and m/s) and its covariance (eq. 15)."""

    nu: np.ndarray
    P: np.ndarray


@dataclass(frozen=True, kw_only=True)
class TrackerConfig:
    dt: float = 1.0 / 30.0  # s, camera period (30 Hz)
    accel_sigma: float = 0.05  # m/s², white-noise acceleration of the process noise w_k
    meas_sigma: float = 0.15e-3  # m, measurement noise v_k of a triangulated origin
    window: int = 10  # samples of the orientation moving average


@dataclass(frozen=True, kw_only=True)
class TrackerState:
    kf: KalmanState | None = None
    rotations: tuple = ()  # last ``window`` measured R_C_Gr


@dataclass(frozen=True, kw_only=True)
class NeedlePose:
    """Filtered needle-centre and grasper frames in the camera frame."""

    T_C_NC: np.ndarray
    T_C_Gr: np.ndarray
    measured: bool  # the markers were seen in this frame (False: prediction only)


def measure_grasper(left: np.ndarray, right: np.ndarray, camera: StereoCameraModel,
                    geometry: GrasperGeometry = GrasperGeometry(), subpixel: bool = True) -> GrasperMeasurement | None:
    """Markers → ``T_C_Gr`` (eq. 14 and the Gr construction); None unless 2 green + 2 blue pair up.

    ``subpixel`` refines each contour centre to its coverage-weighted centroid
    (:func:`core.perception.stereo_markers.coverage_centroid`); False keeps the plain contour
    centroid of the paper.
    """
    hl, hr = to_hsv(left), to_hsv(right)
    rgb = (left, right) if subpixel else None
    g = stereo_points(hl, hr, camera, GREEN, rgb=rgb)
    b = stereo_points(hl, hr, camera, BLUE, rgb=rgb)
    if len(g.points) != 2 or len(b.points) != 2:
        return None
    tip = stereo_points(hl, hr, camera, YELLOW, rgb=rgb)
    return grasper_frame(g.points, b.points, tip.points[0] if len(tip.points) else None, geometry)


def grasper_frame(green_C: np.ndarray, blue_C: np.ndarray, p_C_NT: np.ndarray | None = None,
                  geometry: GrasperGeometry = GrasperGeometry()) -> GrasperMeasurement:
    """``T_C_Gr`` from the two green and two blue marker positions (camera frame, m).

    z: eq. 14 over the four markers (toward the camera). The green markers are projected onto
    that plane; the origin is the green marker for which the blue markers lie on +y, x points
    to the other green marker, y = z × x.
    """
    green_C, blue_C = np.asarray(green_C, dtype=float).reshape(2, 3), np.asarray(blue_C, dtype=float).reshape(2, 3)
    plane = fit_plane_toward_camera(np.vstack([green_C, blue_C]))
    z = plane.z
    on_plane = green_C - np.outer(green_C @ z - plane.d, z)
    o, other = on_plane
    x = other - o
    x -= (x @ z) * z
    n = np.linalg.norm(x)
    if n < 0.25 * np.linalg.norm(geometry.green[1] - geometry.green[0]):
        raise ValueError("green markers too close together to define the grasper x axis")
    x /= n
    y = np.cross(z, x)
    if (blue_C.mean(axis=0) - o) @ y < 0:  # wrong green marker taken as the origin
        o, other, x, y = other, o, -x, -y
        green_C = green_C[::-1]
    T = make_T(np.column_stack([x, y, z]), o)
    tip = None if p_C_NT is None else np.asarray(p_C_NT, dtype=float).reshape(3)
    return GrasperMeasurement(T_C_Gr=T, plane=plane, markers_C=np.vstack([green_C, blue_C]), p_C_NT=tip)


# --- constant-velocity Kalman filter, eq. 15 -------------------------------------------------

def _F(dt: float) -> np.ndarray:
    block = np.block([[np.eye(3), dt * np.eye(3)], [np.zeros((3, 3)), np.eye(3)]])
    return np.kron(np.eye(2), block)


_H = np.zeros((6, 12))
_H[0:3, 0:3] = np.eye(3)
_H[3:6, 6:9] = np.eye(3)


def kalman_init(y: np.ndarray, cfg: TrackerConfig = TrackerConfig()) -> KalmanState:
    """ν₀ = [y_NC, 0, y_Gr, 0] with measurement-sized position and 10 mm/s velocity uncertainty."""
    y = np.asarray(y, dtype=float).reshape(6)
    nu = np.zeros(12)
    nu[0:3], nu[6:9] = y[0:3], y[3:6]
    P = np.diag(np.tile(np.r_[np.full(3, cfg.meas_sigma ** 2), np.full(3, 0.01 ** 2)], 2))
    return KalmanState(nu=nu, P=P)


def kalman_predict(state: KalmanState, cfg: TrackerConfig = TrackerConfig()) -> KalmanState:
    """ν_{k+1} = F ν_k + w_k (eq. 15), w_k from white-noise acceleration of σ = accel_sigma."""
    dt, q = cfg.dt, cfg.accel_sigma ** 2
    F = _F(dt)
    Qb = q * np.block([[dt ** 4 / 4 * np.eye(3), dt ** 3 / 2 * np.eye(3)], [dt ** 3 / 2 * np.eye(3), dt ** 2 * np.eye(3)]])
    return KalmanState(nu=F @ state.nu, P=F @ state.P @ F.T + np.kron(np.eye(2), Qb))


def kalman_update(state: KalmanState, y: np.ndarray, cfg: TrackerConfig = TrackerConfig()) -> KalmanState:
    """Correct with y_k = H ν_k + v_k (eq. 15), y = [p_NC, p_Gr] (6, m)."""
    y = np.asarray(y, dtype=float).reshape(6)
    S = _H @ state.P @ _H.T + cfg.meas_sigma ** 2 * np.eye(6)
    K = np.linalg.solve(S, _H @ state.P).T
    nu = state.nu + K @ (y - _H @ state.nu)
    P = (np.eye(12) - K @ _H) @ state.P
    return KalmanState(nu=nu, P=(P + P.T) / 2)


def _mean_rotation(Rs) -> np.ndarray:
    U, _, Vt = np.linalg.svd(np.sum(Rs, axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def track(state: TrackerState, measurement: GrasperMeasurement | None, T_Gr_NC: np.ndarray,
          cfg: TrackerConfig = TrackerConfig()) -> tuple[TrackerState, NeedlePose]:
    """One camera period: predict, correct with the measured origins when the markers were
    seen, and return the filtered ``T_C_NC`` (orientation: moving average of R_C_Gr; kept
    through occlusion)."""
    T_Gr_NC = np.asarray(T_Gr_NC, dtype=float)
    rotations = state.rotations
    if measurement is None:
        if state.kf is None:
            raise ValueError("no grasper measurement yet: the needle pose is unknown")
        kf = kalman_predict(state.kf, cfg)
    else:
        T = measurement.T_C_Gr
        y = np.r_[(T @ T_Gr_NC)[:3, 3], T[:3, 3]]
        kf = kalman_init(y, cfg) if state.kf is None else kalman_update(kalman_predict(state.kf, cfg), y, cfg)
        rotations = (rotations + (T[:3, :3],))[-cfg.window:]
    R = _mean_rotation(rotations)
    T_C_Gr = make_T(R, kf.nu[6:9])
    T_C_NC = make_T(R @ T_Gr_NC[:3, :3], kf.nu[0:3])
    return TrackerState(kf=kf, rotations=rotations), NeedlePose(T_C_NC=T_C_NC, T_C_Gr=T_C_Gr, measured=measurement is not None)


# --- several graspers in one view (the two Raven arms) ---------------------------------------

def group_markers(green_C: np.ndarray, blue_C: np.ndarray, geometry: GrasperGeometry = GrasperGeometry(),
                  max_rms: float = 1.0e-3) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Split the green and blue marker points of several graspers (camera frame, m) into graspers.

    Each grasper's four markers are a rigid copy of the CAD rectangle (two green, two blue): every
    choice of two green and two blue points is fitted to the CAD points by absolute orientation
    (Horn), in both orders of each pair, and kept when the RMS residual is under ``max_rms``; the
    best fits are taken greedily, each point used once. Returns ``[(green 2×3, blue 2×3, rms)]``,
    best first.
    """
    from itertools import combinations

    from core.geometry.registration import absolute_orientation

    G, B = np.asarray(green_C, dtype=float).reshape(-1, 3), np.asarray(blue_C, dtype=float).reshape(-1, 3)
    cad = np.vstack([geometry.green, geometry.blue])
    d_g = float(np.linalg.norm(geometry.green[1] - geometry.green[0]))
    d_b = float(np.linalg.norm(geometry.blue[1] - geometry.blue[0]))
    span = float(np.max(np.linalg.norm(cad[:, None] - cad[None], axis=2)))
    tol = 3 * max_rms
    cands = []
    for gi in combinations(range(len(G)), 2):
        if abs(np.linalg.norm(G[gi[0]] - G[gi[1]]) - d_g) > tol:
            continue
        for bi in combinations(range(len(B)), 2):
            if abs(np.linalg.norm(B[bi[0]] - B[bi[1]]) - d_b) > tol:
                continue
            if np.linalg.norm(G[list(gi)].mean(axis=0) - B[list(bi)].mean(axis=0)) > span:
                continue
            best = None
            for go in (gi, gi[::-1]):
                for bo in (bi, bi[::-1]):
                    P = np.vstack([G[list(go)], B[list(bo)]])
                    try:
                        rms = absolute_orientation(cad, P).rms_residual
                    except ValueError:
                        continue
                    if best is None or rms < best[0]:
                        best = (rms, go, bo)
            if best is not None and best[0] <= max_rms:
                cands.append(best)
    cands.sort(key=lambda c: c[0])
    used_g: set[int] = set()
    used_b: set[int] = set()
    out = []
    for rms, go, bo in cands:
        if used_g.intersection(go) or used_b.intersection(bo):
            continue
        used_g.update(go)
        used_b.update(bo)
        out.append((G[list(go)], B[list(bo)], float(rms)))
    return out


def measure_graspers(left: np.ndarray, right: np.ndarray, camera: StereoCameraModel, predicted: dict,
                     geometry: GrasperGeometry = GrasperGeometry(), tip_for: str | None = None,
                     gate: float = 0.04, subpixel: bool = True) -> dict:
    """The grasper frame of every arm in ``predicted`` (name → predicted ``T_C_Gr``, e.g. from its
    kinematics and registration) seen in one stereo pair, ``None`` for an arm whose four markers
    are not seen within ``gate`` (m) of its prediction.

    The markers are grouped into graspers by :func:`group_markers` (several graspers may be in
    view) and each group goes to the nearest unclaimed prediction. The yellow needle tip is given
    to arm ``tip_for`` (the arm holding the needle): the yellow point nearest to that grasper's
    needle circle (radius ``needle_radius`` about ``[d_x, 0, −d_z]`` in its plane).
    """
    hl, hr = to_hsv(left), to_hsv(right)
    rgb = (left, right) if subpixel else None
    g = stereo_points(hl, hr, camera, GREEN, rgb=rgb).points
    b = stereo_points(hl, hr, camera, BLUE, rgb=rgb).points
    groups = [grasper_frame(gg, bb, None, geometry) for gg, bb, _ in group_markers(g, b, geometry)]
    out: dict = {name: None for name in predicted}
    y = stereo_points(hl, hr, camera, YELLOW, rgb=rgb).points if tip_for is not None else np.zeros((0, 3))

    def tip_offset(m: GrasperMeasurement) -> tuple[float, int]:
        """How far the nearest yellow point is off this grasper's needle circle (m), and which."""
        if not len(y):
            return np.inf, -1
        c = m.T_C_Gr[:3, :3] @ np.array([geometry.d_x, 0.0, -geometry.d_z]) + m.T_C_Gr[:3, 3]
        z = m.T_C_Gr[:3, 2]
        v = y - c
        off = np.abs(np.linalg.norm(v - np.outer(v @ z, z), axis=1) - geometry.needle_radius) + np.abs(v @ z)
        k = int(np.argmin(off))
        return float(off[k]), k

    offs = [tip_offset(m) for m in groups]
    taken: set[int] = set()
    if tip_for in out:                       # the group the needle tip belongs to is the holder's
        p = np.asarray(predicted[tip_for])[:3, 3]

        def nearest_is_holder(k: int) -> bool:
            """No other arm's prediction is nearer this group: with two graspers on the needle (the regrasp,
            the hand-off) and the holder's markers hidden, the other grasper's group is on the needle circle
            too and must not be taken for the holder's."""
            d = {name: float(np.linalg.norm(groups[k].T_C_Gr[:3, 3] - np.asarray(T)[:3, 3])) for name, T in predicted.items()}
            return min(d, key=d.get) == tip_for

        holding = sorted((float(np.linalg.norm(groups[k].T_C_Gr[:3, 3] - p)), k) for k, (o, _) in enumerate(offs)
                         if o < 0.004 and nearest_is_holder(k))
        if holding:                          # two graspers on the needle (a hand-off): the predicted one
            d, k = holding[0]
            if d <= gate:
                m = groups[k]
                out[tip_for] = GrasperMeasurement(T_C_Gr=m.T_C_Gr, plane=m.plane, markers_C=m.markers_C,
                                                  p_C_NT=y[offs[k][1]])
                taken.add(k)
    pairs = sorted(((float(np.linalg.norm(m.T_C_Gr[:3, 3] - np.asarray(T)[:3, 3])), name, k)
                    for name, T in predicted.items() for k, m in enumerate(groups)))
    for d, name, k in pairs:
        if d > gate or out[name] is not None or k in taken:
            continue
        out[name] = groups[k]
        taken.add(k)
    return out
