"""Suture measurement from needle trajectories (paper 001 §IV-C, eq. 16–17, angles from eq. 1).

Inputs are the needle-centre and needle-tip trajectories (N × 3, any frame "ref", e.g. the camera
C), the pose ^ref T_S of the stitch frame, and the tissue geometry of
:class:`core.planning.needle_path.TissueGeometry` (whose conventions, Fig. 3, this module shares:
x_S toward the entry side, y_S out of the tissue, entry surface through I_d with inward direction
t_i = (−cos θ, sin θ), exit surface through O_d with t_o = (cos θ, sin θ), θ = (π − γ)/2).

In S:
    I_a  the first crossing of the tip into the entry-side surface (signed height n_i·(P − I_d)
         goes from > 0 to ≤ 0), interpolated by the quadratic through three samples (on the surface);
    O_a  the first crossing out of the exit-side surface after that;
    M    the deepest tip point between them (brute-force search over the samples, as the paper),
         refined by the lowest point of a circle fitted to the tip samples within ±``DEEPEST_WINDOW``
         of the lowest (least squares; of the needle's radius when the plan is given, else free):
         exact for a fixed-centre rotation, and with marker noise σ on the samples (4° apart) its x,
         s_n, scatters ≈ 2σ where a parabola through three samples scattered ≈ 8σ (the bottom of
         the arc is flat);
    d_h  = y_E − y_M (eq. 16: depth of M below the wound-edge midpoint (E_i + E_o)/2; signed so that
         a needle passing under the wound has d_h > 0);
    s_n  = x_M (eq. 17);
    e_in = t_i·(I_a − I_d), e_out = t_o·(O_a − O_d) (signed, positive toward the wound);
    β_in = π/2 + α2, α2 the angle from the outward entry surface (cos θ, −sin θ) to the radius
         C(t_entry) → I_a, positive downward; β_out likewise with α1 on the exit side (eq. 1,
         "using the measured positions of the needle center as well as the actual entry/exit
         points": the centre is interpolated at the crossing instant).
For a perfect fixed-centre rotation these reproduce Φ of eq. 1 exactly, so errors against the plan
are zero; for a centre offset δ they are Φ(r_n + δ) − Φ(r_n) ≈ ∂Φ/∂r_n δ (eq. 18).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.geometry.se3 import inv_T, transform_points
from core.planning.needle_path import NeedlePlan, SutureParameters, TissueGeometry


@dataclass(frozen=True, kw_only=True)
class SutureMeasurement:
    """The suture a needle trajectory actually made, in the stitch frame S (m, rad).

    ``t_entry``/``t_exit`` are fractional sample indices of the crossings; ``errors`` is
    measured − planned (same units as ``r_s``) when a plan was given.
    """

    r_s: SutureParameters
    entry: np.ndarray                # I_a in S
    exit: np.ndarray                 # O_a in S
    deepest: np.ndarray              # M in S
    entry_ref: np.ndarray            # I_a in the trajectories' frame
    exit_ref: np.ndarray             # O_a in the trajectories' frame
    centre_at_entry: np.ndarray      # needle centre in S at t_entry
    centre_at_exit: np.ndarray       # needle centre in S at t_exit
    t_entry: float
    t_exit: float
    out_of_plane_rms: float          # RMS of the tip's z_S between entry and exit (m)
    errors: SutureParameters | None = None


def _points(a, name: str) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] < 3:
        raise ValueError(f"{name} must be an N×3 array with N ≥ 3, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains non-finite values")
    return a


def _nodes(t: float, n: int) -> int:
    """First of the three samples used to interpolate at fractional index t."""
    k = int(np.floor(t))
    return int(np.clip(k if t - k >= 0.5 else k - 1, 0, n - 3))


def _at(X: np.ndarray, t: float) -> np.ndarray:
    """Quadratic (3-sample Lagrange) interpolation of the rows of X at fractional index t."""
    k = _nodes(t, len(X))
    u = t - (k + 1)
    return X[k] * u * (u - 1) / 2 - X[k + 1] * (u + 1) * (u - 1) + X[k + 2] * (u + 1) * u / 2


def _crossing(g: np.ndarray, down: bool, start: float = 0.0) -> float | None:
    """First fractional index > start where g crosses 0 downward (> 0 → ≤ 0) or upward (≤ 0 → > 0).

    The sample interval is found by sign change; the root by the quadratic through three samples
    (exact to third order for smooth trajectories), falling back to linear interpolation.
    """
    a, b = g[:-1], g[1:]
    hit = (a > 0) & (b <= 0) if down else (a <= 0) & (b > 0)
    for k in np.flatnonzero(hit):
        t = k + a[k] / (a[k] - b[k])
        if len(g) >= 3:
            j = _nodes(t, len(g))
            g0, g1, g2 = g[j:j + 3]
            A, B, Cq = (g0 - 2 * g1 + g2) / 2, (g2 - g0) / 2, g1        # g ≈ A u² + B u + C, u = t − (j+1)
            roots = np.roots([A, B, Cq]) if abs(A) > 1e-15 * max(abs(B), abs(Cq), 1e-300) else np.array([-Cq / B])
            roots = roots[np.isreal(roots)].real + j + 1
            roots = roots[(roots >= k) & (roots <= k + 1)]
            if roots.size:
                t = float(roots[np.argmin(np.abs(roots - t))])
        if t > start:
            return float(t)
    return None


#: samples on either side of the lowest one that the deepest point's circle is fitted to
DEEPEST_WINDOW = 4


def _lowest_on_circle(W: np.ndarray, radius: float | None) -> np.ndarray | None:
    """The lowest point (min y) of the circle fitted to the points ``W`` (n × 3 in S, their x and y):
    of ``radius`` (nonlinear least squares from the algebraic fit), or of any radius (Kåsa's fit);
    z is their mean. None where the fit is degenerate."""
    from scipy.optimize import least_squares

    xy = W[:, :2]
    A = np.column_stack([2 * xy, np.ones(len(xy))])
    try:
        (cx, cy, c), *_ = np.linalg.lstsq(A, (xy ** 2).sum(axis=1), rcond=None)
    except np.linalg.LinAlgError:
        return None
    R2 = c + cx * cx + cy * cy
    if not np.isfinite(R2) or R2 <= 0:
        return None
    R = float(np.sqrt(R2))
    centre = np.array([cx, cy])
    if radius is not None:
        fit = least_squares(lambda q: np.linalg.norm(xy - q, axis=1) - radius, centre, xtol=1e-15, ftol=1e-15,
                            gtol=1e-15)
        centre, R = fit.x, float(radius)
    if not np.all(np.isfinite(centre)):
        return None
    return np.array([centre[0], centre[1] - R, float(np.mean(W[:, 2]))])


def _deepest(P: np.ndarray, t0: float, t1: float, entry: np.ndarray, exit_: np.ndarray,
             radius: float | None = None) -> np.ndarray:
    """Lowest tip point (min y_S) on [t0, t1]: sample search, then the lowest point of a circle
    fitted to the samples within ±:data:`DEEPEST_WINDOW` of it (where there are five or more
    inside [t0, t1] and the fit lands within one window of the sample), else a parabola through
    the lowest sample and its neighbours."""
    ks = np.arange(int(np.ceil(t0)), int(np.floor(t1)) + 1)
    cands = [entry, exit_]
    if ks.size:
        k = int(ks[np.argmin(P[ks, 1])])
        M = P[k]
        win = ks[(ks >= k - DEEPEST_WINDOW) & (ks <= k + DEEPEST_WINDOW)]
        lowest = _lowest_on_circle(P[win], radius) if win.size >= 5 else None
        reach = np.linalg.norm(P[win[-1]] - P[win[0]]) if win.size >= 2 else 0.0
        if lowest is not None and np.linalg.norm(lowest[:2] - M[:2]) <= reach:
            cands.append(lowest)
            return min(cands, key=lambda p: p[1])
        if ks[0] < k < ks[-1]:
            ym, y0, yp = P[k - 1, 1], P[k, 1], P[k + 1, 1]
            den = ym - 2 * y0 + yp
            if den > 0:
                d = 0.5 * (ym - yp) / den                               # vertex offset in samples
                M = P[k] + d * (P[k + 1] - P[k - 1]) / 2 + d * d * (P[k + 1] - 2 * P[k] + P[k - 1]) / 2
        cands.append(M)
    return min(cands, key=lambda p: p[1])


def measure_suture(centre_traj, tip_traj, tissue: TissueGeometry, T_ref_S=None,
                   plan: NeedlePlan | SutureParameters | None = None) -> SutureMeasurement:
    """Actual I_a, O_a, M and r_s (eq. 16–17, eq. 1) from synchronous centre and tip samples.

    ``T_ref_S``: 4×4 pose of the stitch frame in the trajectories' frame (identity if None).
    Raises ValueError when the tip never enters the entry-side surface or never leaves through
    the exit-side surface.
    """
    C_ref = _points(centre_traj, "centre_traj")
    P_ref = _points(tip_traj, "tip_traj")
    if C_ref.shape != P_ref.shape:
        raise ValueError(f"centre_traj {C_ref.shape} and tip_traj {P_ref.shape} must have the same length")
    T_ref_S = np.eye(4) if T_ref_S is None else np.asarray(T_ref_S, dtype=float)
    if T_ref_S.shape != (4, 4):
        raise ValueError(f"T_ref_S must be 4×4, got {T_ref_S.shape}")
    T_S_ref = inv_T(T_ref_S)
    C, P = transform_points(T_S_ref, C_ref), transform_points(T_S_ref, P_ref)
    th = tissue.theta
    c, s = np.cos(th), np.sin(th)
    pts = tissue.points()
    I_d, O_d = pts["I_d"], pts["O_d"]
    n_i, n_o = np.array([s, c, 0.0]), np.array([-s, c, 0.0])
    t_i, t_o = np.array([-c, s, 0.0]), np.array([c, s, 0.0])

    t_entry = _crossing((P - I_d) @ n_i, down=True)
    if t_entry is None:
        raise ValueError("the tip trajectory never enters the entry-side tissue surface")
    t_exit = _crossing((P - O_d) @ n_o, down=False, start=t_entry)
    if t_exit is None:
        raise ValueError("the tip trajectory never leaves through the exit-side tissue surface after entering")
    I_a, O_a = _at(P, t_entry), _at(P, t_exit)
    C_in, C_out = _at(C, t_entry), _at(C, t_exit)

    u = (I_a - C_in)[:2]
    alpha2 = np.arctan2(-(n_i[:2] @ u), -(t_i[:2] @ u))          # from outward entry surface −t_i
    u = (O_a - C_out)[:2]
    alpha1 = np.arctan2(-(n_o[:2] @ u), -(t_o[:2] @ u))          # from outward exit surface −t_o
    radius = plan.path.radius if isinstance(plan, NeedlePlan) else None
    M = _deepest(P, t_entry, t_exit, I_a, O_a, radius)
    r_s = SutureParameters(beta_in=float(np.pi / 2 + alpha2), e_in=float(t_i @ (I_a - I_d)),
                           d_h=float(tissue.y_E - M[1]), s_n=float(M[0]),
                           beta_out=float(np.pi / 2 + alpha1), e_out=float(t_o @ (O_a - O_d)))
    inside = P[int(np.ceil(t_entry)):int(np.floor(t_exit)) + 1, 2]
    rms = float(np.sqrt(np.mean(inside ** 2))) if inside.size else 0.0
    errors = None
    if plan is not None:
        planned = plan.r_s if isinstance(plan, NeedlePlan) else plan
        errors = SutureParameters.from_array(r_s.as_array() - planned.as_array())
    return SutureMeasurement(r_s=r_s, entry=I_a, exit=O_a, deepest=M,
                             entry_ref=transform_points(T_ref_S, I_a), exit_ref=transform_points(T_ref_S, O_a),
                             centre_at_entry=C_in, centre_at_exit=C_out, t_entry=t_entry, t_exit=t_exit,
                             out_of_plane_rms=rms, errors=errors)


def fixed_centre_trajectory(plan: NeedlePlan, n: int = 721, centre_offset=(0.0, 0.0, 0.0),
                            margin: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Synthetic FCM trajectories in S: the tip rotating about ``plan``'s centre (+ an offset, m).

    The tip sweeps clockwise from ``margin`` rad before the planned entry to ``margin`` rad past the
    planned exit, n samples. Returns (centre_traj, tip_traj), each n × 3.
    """
    p = plan.path
    C0 = p.centre + np.asarray(centre_offset, dtype=float).reshape(3)
    phis = np.linspace(p.phi_entry + margin, p.phi_exit - margin, n)
    tip = C0 + p.radius * np.stack([np.cos(phis), np.sin(phis), np.zeros(n)], axis=1)
    return np.repeat(C0[None, :], n, axis=0), tip
