"""Needle path planner for fixed-centre motion (FCM), paper 001 §II-B, eq. 1–3, Fig. 3, Table I.

The extracted eq. 1–3 are partly garbled; everything below is re-derived from the geometry of
Fig. 3 and checked term by term against the readable parts of eq. 1 (our Φ reproduces eq. 1
exactly where the bottom of the needle circle lies on the stitched arc).

Stitch frame S (paper §II-E.2)
    Origin at the midpoint of I_d O_d; x along O_d → I_d (the entry side is +x); y the tissue
    normal pointing *out of* the tissue, toward the needle centre; z = x × y, along the wound
    (the paper's W_t W_b direction, up to its sign). The needle moves in the S x–y plane.

Tissue model (Fig. 3), inputs ξ, γ, l_io, w_w, l_ins, h_ti
    Two straight tissue surfaces meet at the wound with tissue angle γ (γ = π: flat tissue);
    each is inclined by θ = (π − γ)/2, rising toward the wound (a ridge for γ < π, a valley for
    γ > π). I_d = (l_io/2, 0) and O_d = (−l_io/2, 0) are the desired entry and exit points; the
    wound edges E_i, E_o lie on the surfaces at distance b from I_d, O_d:
        E_i = I_d + b t_i,  t_i = (−cos θ, sin θ)   (unit vector along the entry surface, inward)
        E_o = O_d + b t_o,  t_o = ( cos θ, sin θ)
        b = (l_io − w_w) / (2 cos θ),  so |E_i E_o| = w_w and both edges are at y_E = b sin θ.
    n_i = (sin θ, cos θ), n_o = (−sin θ, cos θ) are the outward surface normals.

Needle, r_n = [s0, l0, d_c, a_n]
    A circular arc of diameter d_c (radius r = d_c/2) and shape a_n = arc length / (π d_c)
    (a_n = 1/2: half circle), centre C0 = (s0, l0). Under FCM the tip P runs along the circle,
    clockwise about +z (decreasing polar angle φ about C0), the rear end Q trailing by 2π a_n.

Derivation of Φ (eq. 1)
    Height of C0 above the entry / exit surface: h2 = n_i·(C0 − I_d) = l0 cos θ − sin θ (l_io/2 − s0),
    h1 = n_o·(C0 − O_d) = l0 cos θ − sin θ (l_io/2 + s0). The radius to the outer intersection of
    the circle with a surface makes the angle α with that surface, sin α = h/r, i.e.
        α_i = asin( (2 sin(γ/2) / d_c) (l0 − tan θ (l_io/2 + (−1)^(i+1) s0)) ),  i = 1 exit, 2 entry
    (sin(γ/2) = cos θ: the readable eq. 1). The tangent of the needle at the entry point is normal
    to the radius, so the entry angle between the tip's direction of motion and the surface, measured
    on the side away from the wound, is β_in = π/2 + α2 (> π/2 when C0 is above the surface);
    β_out = π/2 + α1 likewise at the exit.
    The actual entry point I_a is the outer intersection, at signed distance e_in from I_d along
    t_i (positive toward the wound): with F the foot of C0 on the surface,
        e_in = t_i·(C0 − I_d) − r cos α2 = cos θ (l_io/2 − s0) + l0 sin θ − r cos α2,
    which equals eq. 1's [−(d_c/2) cos(α2 + θ) + l_io/2 − s0] / cos θ; e_out likewise with s0 → −s0
    and α2 → α1. Polar angles: φ_I = −(θ + α2), φ_O = −π + θ + α1; the stitched (in-tissue) arc
    runs clockwise from φ_I to φ_O and subtends Δ = φ_I − φ_O = γ − α1 − α2. Its deepest point M
    is the bottom of the circle (s0, l0 − r) when −π/2 ∈ [φ_O, φ_I], otherwise the lower end of the
    arc. Suture depth is measured from the wound edges (eq. 16), symmetry is x_M (eq. 17):
        d_h = y_E − y_M  (= −d_c/2 + l0 − b sin θ in absolute value, eq. 1),   s_n = x_M (= s0).
    We keep e_in, e_out, s_n and d_h signed; the objective takes absolute values.

Constraints Υ(r_n) ≤ 0 (eq. 3, seven rows, all in metres)
    1 rear-end clearance   h_ti + y_top − Q_y,  Q = C0 + R(+2π a_n)(I_a − C0): when the tip touches
                           I_a, the rear end is h_ti above the tissue top y_top = max(y_E, 0)
                           (= b sin θ of eq. 3 for γ ≤ π; for a valley, γ > π, the height of I_d).
    2 grasp length         l_ins − l_g,  l_g = (π a_n d_c − (d_c/2) Δ)/2: with the needle straddling
                           the stitch, each instrument can hold at least l_ins of it.
    3 wound span           w_w − |I_a O_a|,  |I_a O_a| = d_c sin(Δ/2).
    4 depth below wound    y_M − y_E  (= −d_h): the needle passes under the wound edges.
    5 entry on tissue      e_in − b  (eq. 3's I_dI_a·I_dE_i/|I_dE_i|² − 1, times b): I_a not in the wound.
    6 exit on tissue       e_out − b.
    7 tip clearance        h_ti + y_top − P_y,  P = C0 + R(−2π a_n)(O_a − C0): when the rear end
                           leaves at O_a the tip is h_ti above the tissue ("P_y analogously").
    Φ is only defined where the circle reaches both surfaces (|h1|, |h2| ≤ r) and Δ > 0; outside
    that domain a point is infeasible.

Objective (eq. 2)
    J = Σ_k ξ_k |Φ_k(r_n) − r_s,k^des| / u_k,  r_s^des = [π/2, 0, l_io/2, 0, π/2, 0], with angle
    errors in rad and length errors in mm: u = [1 rad, 1 mm, 1 mm, 1 mm, 1 rad, 1 mm]. The paper
    does not state its units; this is our reading of its results (Table IV: with the published ξ
    the depth-prioritised plans give up 35–40° of entry angle for millimetres of depth, so angle
    errors must weigh little against millimetres). With degrees instead of radians the paper's
    deep-vs-point finding fails on about 1 % of our random configurations; with radians it held on
    all we tried (see the benchmark's ``preset_finding_failures``).

Optimiser
    The paper used brute force. Constraints 1, 4, 5 and 6 bound the centre to the box
    s0 ∈ [w_w/2 − r, r − w_w/2], l0 ∈ [y_top + h_ti − r, y_E + r] (Q_y ≤ l0 + r, y_M ≥ l0 − r, and
    I_a, O_a on the circle outside the wound), which therefore holds every feasible point. We
    evaluate J (vectorised) on a coarse 49 × 49 grid of that box (odd, so the symmetric line s0 = 0
    is on it), take the six best local minima of the grid as seeds and refine each by a vectorised
    pattern search (an 11 × 11 grid around the best point that moves without shrinking while its
    best point is on its border and otherwise shrinks to two of its steps, down to 0.1 µm). A
    pattern search can stall in a narrow curved valley of the ℓ1 objective (along a kink
    Φ_k = r_s,k^des) or in a narrow corner of the feasible set, so the two best results are then
    polished by SLSQP on the smooth epigraph form min ξ·t s.t. |Φ − r_s^des|/u ≤ t, Υ ≤ −1 nm,
    kept only when feasible and better. The grid's best point is one of the seeds and no stage
    accepts a worse or infeasible point, so the result is never worse than the coarse grid. If no
    grid point is feasible (a thin feasible sliver), a first phase runs the same search on the
    total violation Σ max(Υ, 0) from the least-violating grid points and seeds the objective
    search with the feasible points it reaches; only if that fails is the problem declared
    infeasible, with the constraints violated at the least-violating centre as the reason. The
    benchmark (``assent bench needle-planner``) compares the result with a 1001 × 1001
    brute-force grid. a_n enters only the constraints, so catalogue mode evaluates all needles
    of a catalogue in one broadcast pass.

Random configurations (tests, benchmark): :data:`CONFIGURATION_RANGES` — needle d_c 20–40 mm,
a_n ∈ {3/8, 1/2, 5/8}, γ 150–180°, l_io 0.3–0.65 d_c, w_w 0.15–0.45 l_io, h_ti 1–3 mm,
l_ins 2–5 mm, uniform; kept when a 201 × 201 brute-force grid finds a feasible centre.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy.optimize import minimize

#: names of the six suture parameters r_s, in the paper's order (Table I)
SUTURE_PARAMETER_NAMES = ("beta_in", "e_in", "d_h", "s_n", "beta_out", "e_out")
#: the unit each error is expressed in inside the objective (eq. 2): angles in rad, lengths in mm
OBJECTIVE_UNITS = np.array([1.0, 1e-3, 1e-3, 1e-3, 1.0, 1e-3])
#: names of the seven constraints Υ (eq. 3), in order
CONSTRAINT_NAMES = ("rear_end_clearance", "grasp_length", "wound_span", "depth_below_wound",
                    "entry_on_tissue", "exit_on_tissue", "tip_clearance")
_CONSTRAINT_TEXT = {
    "rear_end_clearance": "the needle's rear end is less than h_ti above the tissue when the tip enters",
    "grasp_length": "less than l_ins of needle is left outside the tissue for each instrument to grasp",
    "wound_span": "the needle's entry-exit chord is shorter than the wound width",
    "depth_below_wound": "the needle does not pass below the wound edges",
    "entry_on_tissue": "the entry point falls inside the wound",
    "exit_on_tissue": "the exit point falls inside the wound",
    "tip_clearance": "the needle tip is less than h_ti above the tissue when the rear end exits",
    "reach_entry": "the needle circle does not reach the entry-side surface",
    "reach_exit": "the needle circle does not reach the exit-side surface",
    "arc": "the needle circle does not pass under both surfaces",
}

#: surgeon presets of the paper (§IV): suture depth prioritised, entry/exit points prioritised
XI_DEEP = np.array([0.025, 0.025, 0.45, 0.45, 0.025, 0.025])
XI_POINT = np.array([0.033, 0.3, 0.033, 0.3, 0.033, 0.3])
XI_DEEP.flags.writeable = XI_POINT.flags.writeable = False


# --------------------------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class TissueGeometry:
    """Tissue around one stitch, in the stitch frame S (Fig. 3). SI units.

    gamma: tissue angle γ (rad), π for flat tissue; l_io: |I_d O_d| (m); w_w: wound width |E_i E_o|
    (m); h_ti: needle–tissue clearance (m); l_ins: shortest needle length an instrument can grasp (m).
    """

    gamma: float
    l_io: float
    w_w: float
    h_ti: float = 2e-3
    l_ins: float = 4e-3

    def __post_init__(self):
        for name in ("gamma", "l_io", "w_w", "h_ti", "l_ins"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise ValueError(f"TissueGeometry.{name} must be finite, got {v!r}")
        if not (np.pi / 2 < self.gamma < 3 * np.pi / 2):
            raise ValueError(f"tissue angle gamma must be in (90°, 270°), got {np.degrees(self.gamma):.1f}°")
        if self.l_io <= 0 or self.w_w <= 0:
            raise ValueError(f"l_io and w_w must be positive, got l_io={self.l_io}, w_w={self.w_w} m")
        if self.w_w >= self.l_io:
            raise ValueError(f"wound width w_w={self.w_w * 1e3:.2f} mm must be smaller than the "
                             f"entry-exit distance l_io={self.l_io * 1e3:.2f} mm (I_d, O_d lie outside the wound)")
        if self.h_ti < 0 or self.l_ins < 0:
            raise ValueError(f"h_ti and l_ins must be non-negative, got {self.h_ti}, {self.l_ins} m")

    @property
    def theta(self) -> float:
        """Surface inclination θ = (π − γ)/2 (rad)."""
        return (np.pi - self.gamma) / 2

    @property
    def b(self) -> float:
        """Distance I_d E_i = O_d E_o along the surface (m)."""
        return (self.l_io - self.w_w) / (2 * np.cos(self.theta))

    @property
    def y_E(self) -> float:
        """Height of the wound edges above I_d, O_d, b sin θ (m)."""
        return self.b * np.sin(self.theta)

    def points(self) -> dict[str, np.ndarray]:
        """I_d, O_d, E_i, E_o in S (3-vectors, m)."""
        c, s, h = np.cos(self.theta), np.sin(self.theta), self.l_io / 2
        I_d, O_d = np.array([h, 0.0, 0.0]), np.array([-h, 0.0, 0.0])
        return {"I_d": I_d, "O_d": O_d, "E_i": I_d + self.b * np.array([-c, s, 0.0]),
                "E_o": O_d + self.b * np.array([c, s, 0.0])}


@dataclass(frozen=True, kw_only=True)
class Needle:
    """A circular suture needle: diameter d_c (m) and shape a_n = arc length / (π d_c)."""

    d_c: float
    a_n: float = 0.5
    name: str = ""

    def __post_init__(self):
        if not (np.isfinite(self.d_c) and self.d_c > 0):
            raise ValueError(f"needle diameter d_c must be positive, got {self.d_c!r} m")
        if not (0 < self.a_n <= 1):
            raise ValueError(f"needle shape a_n must be in (0, 1], got {self.a_n!r}")

    @property
    def r(self) -> float:
        return self.d_c / 2

    @property
    def arc_length(self) -> float:
        """π a_n d_c (m)."""
        return np.pi * self.a_n * self.d_c

    @classmethod
    def from_arc_length(cls, arc_length: float, a_n: float, name: str = "") -> "Needle":
        """A needle given by its nominal (arc) length, as catalogues list them."""
        return cls(d_c=arc_length / (np.pi * a_n), a_n=a_n, name=name)


#: a CTX-type needle: half circle, 48 mm nominal length (d_c ≈ 30.6 mm)
CTX = Needle.from_arc_length(48e-3, 0.5, "CTX 1/2 48 mm")
#: default catalogue: 3/8, 1/2 and 5/8 circles of 20, 25, 30, 35 and 40 mm diameter
DEFAULT_CATALOGUE = tuple(
    Needle(d_c=d * 1e-3, a_n=a, name=f"{label} circle, {d} mm")
    for a, label in ((0.375, "3/8"), (0.5, "1/2"), (0.625, "5/8")) for d in (20, 25, 30, 35, 40))


def check_xi(xi) -> np.ndarray:
    """ξ as a float array of 6 non-negative weights, not all zero."""
    xi = np.array(xi, dtype=float)
    if xi.shape != (6,) or not np.all(np.isfinite(xi)) or np.any(xi < 0) or xi.sum() <= 0:
        raise ValueError(f"xi must be 6 finite non-negative weights, not all zero, got {xi!r}")
    return xi


# --------------------------------------------------------------------------------------------
# Φ and Υ, vectorised
# --------------------------------------------------------------------------------------------

def _evaluate(s0, l0, r, a_n, tissue: TissueGeometry) -> dict[str, np.ndarray]:
    """Φ (eq. 1), Υ (eq. 3) and the path geometry for broadcastable arrays s0, l0, r, a_n (SI)."""
    th = tissue.theta
    c, s = np.cos(th), np.sin(th)
    half, y_E, b = tissue.l_io / 2, tissue.y_E, tissue.b
    y_top = max(y_E, 0.0)
    s0, l0, r, a_n = (np.asarray(v, dtype=float) for v in (s0, l0, r, a_n))
    shape = np.broadcast_shapes(s0.shape, l0.shape, r.shape, a_n.shape)
    r_s, ups, domain = np.empty((6,) + shape), np.empty((7,) + shape), np.empty((3,) + shape)
    h2 = l0 * c - s * (half - s0)                       # height of C0 above the entry surface
    h1 = l0 * c - s * (half + s0)                       # ... above the exit surface
    a2 = np.arcsin(np.clip(h2 / r, -1, 1))
    a1 = np.arcsin(np.clip(h1 / r, -1, 1))
    e_in = c * (half - s0) + l0 * s - r * np.cos(a2)
    e_out = c * (half + s0) + l0 * s - r * np.cos(a1)
    phi_I, phi_O = -(th + a2), (th - np.pi) + a1
    delta = phi_I - phi_O                               # = γ − α1 − α2
    bottom = (phi_O <= -np.pi / 2) & (-np.pi / 2 <= phi_I)
    lower_is_I = e_in * s <= e_out * s                  # y_I = e_in sin θ, y_O = e_out sin θ
    x_M = np.where(bottom, s0, np.where(lower_is_I, half - e_in * c, e_out * c - half))
    y_M = np.where(bottom, l0 - r, np.where(lower_is_I, e_in, e_out) * s)
    two_pi_an = 2 * np.pi * a_n
    l_g = r * (two_pi_an - delta) / 2
    r_s[0], r_s[1], r_s[2], r_s[3], r_s[4], r_s[5] = np.pi / 2 + a2, e_in, y_E - y_M, x_M, np.pi / 2 + a1, e_out
    ups[0] = tissue.h_ti + y_top - l0 - r * np.sin(phi_I + two_pi_an)          # Q_y clearance
    ups[1] = tissue.l_ins - l_g
    ups[2] = tissue.w_w - 2 * r * np.sin(delta / 2)
    ups[3] = y_M - y_E
    ups[4] = e_in - b
    ups[5] = e_out - b
    ups[6] = tissue.h_ti + y_top - l0 - r * np.sin(phi_O - two_pi_an)          # P_y clearance
    domain[0], domain[1], domain[2] = np.abs(h2) - r, np.abs(h1) - r, -delta   # ≤ 0 inside Φ's domain
    return {"r_s": r_s, "upsilon": ups, "domain": domain, "phi_I": phi_I, "phi_O": phi_O,
            "x_M": x_M, "y_M": y_M, "delta": delta, "l_g": l_g}


def _cost(ev: dict, tissue: TissueGeometry, xi: np.ndarray) -> np.ndarray:
    """J (eq. 2) where feasible (Υ ≤ 0 inside the domain), +inf elsewhere."""
    des = np.array([np.pi / 2, 0.0, tissue.l_io / 2, 0.0, np.pi / 2, 0.0])
    shape = (6,) + (1,) * (ev["r_s"].ndim - 1)
    w = (xi / OBJECTIVE_UNITS).reshape(shape)
    J = np.sum(w * np.abs(ev["r_s"] - des.reshape(shape)), axis=0)
    ok = np.all(ev["upsilon"] <= 0, axis=0) & np.all(ev["domain"] < 0, axis=0)
    return np.where(ok, J, np.inf)


def suture_parameters(r_n, tissue: TissueGeometry) -> np.ndarray:
    """Φ(r_n) = [β_in (rad), e_in, d_h, s_n, β_out (rad), e_out (m)] for r_n = [s0, l0, d_c, a_n] (eq. 1)."""
    s0, l0, d_c, a_n = np.asarray(r_n, dtype=float)
    ev = _evaluate(s0, l0, d_c / 2, a_n, tissue)
    if np.any(ev["domain"] >= 0):
        raise ValueError("Φ is undefined here: the needle circle does not pass under both tissue surfaces")
    return ev["r_s"]


def constraints(r_n, tissue: TissueGeometry) -> np.ndarray:
    """Υ(r_n), the seven constraint values of eq. 3 (m); feasible where all are ≤ 0."""
    s0, l0, d_c, a_n = np.asarray(r_n, dtype=float)
    return _evaluate(s0, l0, d_c / 2, a_n, tissue)["upsilon"]


def objective(r_n, tissue: TissueGeometry, xi) -> float:
    """J(r_n) of eq. 2 (errors in rad and mm, weighted by ξ); +inf where a constraint is violated."""
    s0, l0, d_c, a_n = np.asarray(r_n, dtype=float)
    return float(_cost(_evaluate(s0, l0, d_c / 2, a_n, tissue), tissue, check_xi(xi)))


# --------------------------------------------------------------------------------------------
# outputs
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class SutureParameters:
    """r_s of eq. 1: angles in rad, lengths in m (e_in, e_out, s_n signed; d_h from the wound edges)."""

    beta_in: float
    e_in: float
    d_h: float
    s_n: float
    beta_out: float
    e_out: float

    @classmethod
    def from_array(cls, v) -> "SutureParameters":
        return cls(**dict(zip(SUTURE_PARAMETER_NAMES, (float(x) for x in np.asarray(v).reshape(6)))))

    def as_array(self) -> np.ndarray:
        return np.array([getattr(self, k) for k in SUTURE_PARAMETER_NAMES])

    def in_report_units(self) -> dict[str, float]:
        """Angles in degrees, lengths in millimetres (for display only)."""
        return {k: float(np.degrees(v) if k.startswith("beta") else v * 1e3)
                for k, v in zip(SUTURE_PARAMETER_NAMES, self.as_array())}


@dataclass(frozen=True, kw_only=True)
class NeedlePath:
    """The planned fixed-centre path in the stitch frame S (3-vectors, z = 0, metres).

    The tip moves clockwise about +z_S; ``phi_*`` are polar angles (rad) of the tip about the
    centre, measured from x_S toward y_S. ``tip_arc`` samples the stitched arc from entry to exit.
    """

    centre: np.ndarray
    entry: np.ndarray
    exit: np.ndarray
    deepest: np.ndarray
    tip_arc: np.ndarray
    rear_at_entry: np.ndarray        # Q when the tip touches I_a (constraint 1)
    tip_at_release: np.ndarray       # P when the rear end leaves at O_a (constraint 7)
    phi_entry: float
    phi_exit: float
    phi_handoff: float               # tip angle with l_g of needle out on each side
    radius: float
    arc_angle: float                 # 2π a_n

    def point(self, phi: float) -> np.ndarray:
        """The needle point at polar angle φ about the centre (S, m)."""
        return self.centre + self.radius * np.array([np.cos(phi), np.sin(phi), 0.0])

    def needle_points(self, phi_tip: float, n: int = 32) -> np.ndarray:
        """n×3 points of the needle body, tip first, when the tip is at polar angle ``phi_tip``."""
        phis = phi_tip + np.linspace(0.0, self.arc_angle, n)
        return self.centre + self.radius * np.stack([np.cos(phis), np.sin(phis), np.zeros(n)], axis=1)

    def T_S_NC(self, phi_tip: float) -> np.ndarray:
        """Pose of the needle-centre frame NC in S: x toward the tip, z = z_S (§II-E.1)."""
        c, s = np.cos(phi_tip), np.sin(phi_tip)
        T = np.eye(4)
        T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
        T[:3, 3] = self.centre
        return T


@dataclass(frozen=True, kw_only=True)
class NeedlePlan:
    """Optimal r_n = [s0, l0, d_c, a_n] for a tissue and surgeon weights ξ, with its path."""

    needle: Needle
    s0: float
    l0: float
    r_s: SutureParameters
    objective: float                 # J of eq. 2 (dimensionless; errors in rad and mm)
    upsilon: np.ndarray              # the seven constraint values Υ (m), all ≤ 0
    xi: np.ndarray
    tissue: TissueGeometry
    path: NeedlePath
    evaluations: int = 0             # objective evaluations the optimiser used

    @property
    def r_n(self) -> np.ndarray:
        return np.array([self.s0, self.l0, self.needle.d_c, self.needle.a_n])

    @property
    def feasible(self) -> bool:
        return True


@dataclass(frozen=True, kw_only=True)
class InfeasiblePlan:
    """No needle path satisfies Υ ≤ 0: why, and the closest the search came."""

    reason: str
    violated: tuple[str, ...]
    tissue: TissueGeometry
    needles: tuple[Needle, ...] = field(default=())

    @property
    def feasible(self) -> bool:
        return False


def _path(s0: float, l0: float, needle: Needle, tissue: TissueGeometry, ev: dict, n_arc: int = 64) -> NeedlePath:
    r = needle.r
    C0 = np.array([s0, l0, 0.0])
    pt = lambda phi: C0 + r * np.array([np.cos(phi), np.sin(phi), 0.0])  # noqa: E731
    phi_I, phi_O = float(ev["phi_I"]), float(ev["phi_O"])
    phis = np.linspace(phi_I, phi_O, n_arc)
    arc = C0 + r * np.stack([np.cos(phis), np.sin(phis), np.zeros(n_arc)], axis=1)
    return NeedlePath(centre=C0, entry=pt(phi_I), exit=pt(phi_O),
                      deepest=np.array([float(ev["x_M"]), float(ev["y_M"]), 0.0]), tip_arc=arc,
                      rear_at_entry=pt(phi_I + 2 * np.pi * needle.a_n),
                      tip_at_release=pt(phi_O - 2 * np.pi * needle.a_n),
                      phi_entry=phi_I, phi_exit=phi_O, phi_handoff=phi_O - float(ev["l_g"]) / r,
                      radius=r, arc_angle=2 * np.pi * needle.a_n)


def make_plan(s0: float, l0: float, needle: Needle, tissue: TissueGeometry, xi, evaluations: int = 0) -> NeedlePlan:
    """The plan at a given centre (s0, l0) (m); raises ValueError if that point is infeasible."""
    xi = check_xi(xi)
    ev = _evaluate(s0, l0, needle.r, needle.a_n, tissue)
    J = float(_cost(ev, tissue, xi))
    if not np.isfinite(J):
        raise ValueError(f"centre ({s0 * 1e3:.3f}, {l0 * 1e3:.3f}) mm is infeasible for {needle}")
    path = _path(s0, l0, needle, tissue, ev)
    for a in (path.centre, path.entry, path.exit, path.deepest, path.tip_arc, path.rear_at_entry,
              path.tip_at_release):
        a.flags.writeable = False
    ups = np.array(ev["upsilon"], dtype=float)
    ups.flags.writeable = False
    return NeedlePlan(needle=needle, s0=float(s0), l0=float(l0), r_s=SutureParameters.from_array(ev["r_s"]),
                      objective=J, upsilon=ups, xi=xi, tissue=tissue, path=path, evaluations=evaluations)


def through_points_centre(e_in: float, e_out: float, needle: Needle, tissue: TissueGeometry) -> tuple[float, float]:
    """The needle centre (s0, l0) whose circle passes through I_a = I_d + e_in t_i and
    O_a = O_d + e_out t_o (m; e signed along each surface from the desired point, positive toward
    the wound, as eq. 1's e_in, e_out): of the two centres at r from both, the one on the tissue's
    outer side of the chord (the stitched arc is the lower one). ValueError when the chord is longer
    than d_c."""
    th = tissue.theta
    c, s, h = np.cos(th), np.sin(th), tissue.l_io / 2
    I_a = np.array([h - e_in * c, e_in * s])
    O_a = np.array([-h + e_out * c, e_out * s])
    d = O_a - I_a
    L = float(np.linalg.norm(d))
    r = needle.r
    if not L < 2 * r:
        raise ValueError(f"entry and exit are {L * 1e3:.1f} mm apart: more than the needle diameter "
                         f"d_c = {needle.d_c * 1e3:.1f} mm, no needle circle passes through both")
    n = np.array([-d[1], d[0]]) / L
    if n[1] < 0:
        n = -n
    C0 = (I_a + O_a) / 2 + np.sqrt(r * r - L * L / 4) * n
    return float(C0[0]), float(C0[1])


def plan_through(tissue: TissueGeometry, needle: Needle, xi, e_in: float, e_out: float) -> NeedlePlan | InfeasiblePlan:
    """The path through given entry and exit points (the surgeon's edit of a plan): the needle circle
    through I_a = I_d + e_in t_i and O_a = O_d + e_out t_o (:func:`through_points_centre`; two points
    and the radius fix the centre, nothing is left to optimise), held to the same constraints Υ ≤ 0
    (eq. 3) and Φ's domain as :func:`plan_fixed`'s optimum; J (eq. 2) with ``xi`` is reported for
    comparison. Each point must be the circle's *outer* intersection with its surface (the
    needle enters there from above, as eq. 1 defines I_a, O_a). :class:`InfeasiblePlan` naming the
    violated constraints and by how much otherwise."""
    xi = check_xi(xi)
    for name, v in (("e_in", e_in), ("e_out", e_out)):
        if not np.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v!r}")
    label = needle.name or f"d_c = {needle.d_c * 1e3:.1f} mm"
    try:
        s0, l0 = through_points_centre(e_in, e_out, needle, tissue)
    except ValueError as e:
        return InfeasiblePlan(reason=str(e), violated=("wound_span",), tissue=tissue, needles=(needle,))
    ev = _evaluate(s0, l0, needle.r, needle.a_n, tissue)
    names = CONSTRAINT_NAMES + ("reach_entry", "reach_exit", "arc")
    viol = np.concatenate([ev["upsilon"], ev["domain"] + 1e-12])
    bad = [(names[k], float(viol[k])) for k in range(len(names)) if viol[k] > 0]
    if not bad:
        for name, want, got in (("entry", e_in, float(ev["r_s"][1])), ("exit", e_out, float(ev["r_s"][5]))):
            if abs(got - want) > 1e-7:
                return InfeasiblePlan(reason=f"the needle circle through these points meets the {name} surface "
                                             f"{(want - got) * 1e3:.1f} mm farther out: the {name} point would be "
                                             "where the needle comes back up, not where it goes in",
                                      violated=(f"{name}_point",), tissue=tissue, needles=(needle,))
        return make_plan(s0, l0, needle, tissue, xi)
    parts = "; ".join(f"{_CONSTRAINT_TEXT[k]} (by {x * 1e3:.2f} mm)" for k, x in bad)
    return InfeasiblePlan(reason=f"the path of {label} through entry e_in = {e_in * 1e3:.2f} mm and exit "
                                 f"e_out = {e_out * 1e3:.2f} mm (centre s0 = {s0 * 1e3:.2f} mm, l0 = {l0 * 1e3:.2f} mm) "
                                 f"breaks eq. 3: {parts}",
                          violated=tuple(k for k, _ in bad), tissue=tissue, needles=(needle,))


# --------------------------------------------------------------------------------------------
# the optimiser
# --------------------------------------------------------------------------------------------

def centre_box(needle: Needle, tissue: TissueGeometry) -> tuple[float, float, float, float]:
    """(s_lo, s_hi, l_lo, l_hi): the box implied by Υ rows 1, 4, 5, 6, holding every feasible centre (m)."""
    r = needle.r
    return (tissue.w_w / 2 - r, r - tissue.w_w / 2, max(tissue.y_E, 0.0) + tissue.h_ti - r, tissue.y_E + r)


def _precheck(needle: Needle, tissue: TissueGeometry) -> tuple[str, str] | None:
    """(constraint name, reason) when no centre can work for this needle whatever it is, else None."""
    if needle.d_c <= tissue.w_w:
        return "wound_span", (f"wound too wide: w_w = {tissue.w_w * 1e3:.1f} mm is at least the needle diameter "
                              f"d_c = {needle.d_c * 1e3:.1f} mm, so no chord of the needle can span it (Υ3)")
    if needle.arc_length <= 2 * tissue.l_ins:
        return "grasp_length", (f"needle too short: arc length {needle.arc_length * 1e3:.1f} mm is not more than "
                                f"2 l_ins = {2 * tissue.l_ins * 1e3:.1f} mm, so the two instruments cannot both "
                                f"hold it (Υ2)")
    if tissue.h_ti >= needle.d_c:
        return "rear_end_clearance", (f"clearance h_ti = {tissue.h_ti * 1e3:.1f} mm is not smaller than the needle "
                                      f"diameter d_c = {needle.d_c * 1e3:.1f} mm (Υ1)")
    return None


def _grid(box, n: int):
    s_lo, s_hi, l_lo, l_hi = box
    return np.linspace(s_lo, s_hi, n), np.linspace(l_lo, l_hi, n)


def _seeds(J: np.ndarray, k: int) -> list[tuple[int, int]]:
    """Indices of the k best local minima (8-neighbourhood) among the finite values of a grid."""
    P = np.pad(J, 1, constant_values=np.inf)
    neigh = np.stack([P[1 + di:P.shape[0] - 1 + di, 1 + dj:P.shape[1] - 1 + dj]
                      for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0)])
    is_min = np.isfinite(J) & np.all(J <= neigh, axis=0)
    idx = np.flatnonzero(is_min)
    idx = idx[np.argsort(J.ravel()[idx], kind="stable")][:k]
    return [tuple(np.unravel_index(i, J.shape)) for i in idx]


def _violation(ev: dict) -> np.ndarray:
    """Total constraint violation (m): Σ max(Υ, 0) plus the distance outside Φ's domain; 0 iff feasible."""
    return (np.sum(np.maximum(ev["upsilon"], 0.0), axis=0)
            + np.sum(np.maximum(ev["domain"] + 1e-12, 0.0), axis=0))


def _pattern_search(cost, s, l, hs, hl, r, a_n, box, m: int = 11, tol: float = 1e-7, max_iter: int = 80,
                    stop_at_zero: bool = False):
    """Vectorised grid pattern search of ``cost(s0, l0, r, a_n)`` from seeds (s, l), half-widths (hs, hl).

    Each seed evaluates an m × m grid spanning ±(hs, hl) around its best point; the window keeps its
    size while the best point is on its border (the search moves) and shrinks to two grid steps
    otherwise, until it is below ``tol`` (m). Never returns a point worse than its seed.
    """
    s, l, hs, hl = (np.array(v, dtype=float) for v in (s, l, hs, hl))
    n = s.size
    r, a_n = np.broadcast_to(r, (n,)).astype(float), np.broadcast_to(a_n, (n,)).astype(float)
    lo_s, hi_s, lo_l, hi_l = (np.broadcast_to(v, (n,))[:, None, None] for v in box)
    u = np.linspace(-1.0, 1.0, m)
    best = cost(s, l, r, a_n)
    evals = n
    for _ in range(max_iter):
        S = np.clip(s[:, None, None] + hs[:, None, None] * u[None, :, None], lo_s, hi_s)
        L = np.clip(l[:, None, None] + hl[:, None, None] * u[None, None, :], lo_l, hi_l)
        S, L = np.broadcast_arrays(S, L)
        J = cost(S, L, r[:, None, None], a_n[:, None, None]).reshape(n, -1)
        evals += J.size
        k = np.argmin(J, axis=1)
        Jk = J[np.arange(n), k]
        better = Jk < best
        i, j = np.unravel_index(k, (m, m))
        s = np.where(better, S.reshape(n, -1)[np.arange(n), k], s)
        l = np.where(better, L.reshape(n, -1)[np.arange(n), k], l)
        best = np.where(better, Jk, best)
        on_border = better & ((i == 0) | (i == m - 1) | (j == 0) | (j == m - 1))
        shrink = np.where(on_border, 1.0, 4.0 / (m - 1))     # next half-width: two grid steps
        hs, hl = hs * shrink, hl * shrink
        if np.all((hs < tol) & (hl < tol)) or (stop_at_zero and np.all(best <= 0)):
            break
    return s, l, best, evals


def _solve(needles: Sequence[Needle], tissue: TissueGeometry, xi: np.ndarray, n0: int, n_seeds: int,
           n_polish: int = 2):
    """Coarse grid on each needle's box, then pattern search from the best grid minima.

    If no grid point is feasible, a first phase minimises the total violation from the least
    violating grid points; the feasible points it reaches seed the objective search.
    """
    boxes = np.array([centre_box(nd, tissue) for nd in needles])            # (N, 4)
    u = np.linspace(0.0, 1.0, n0)
    S = boxes[:, 0, None, None] + (boxes[:, 1] - boxes[:, 0])[:, None, None] * u[None, :, None]
    L = boxes[:, 2, None, None] + (boxes[:, 3] - boxes[:, 2])[:, None, None] * u[None, None, :]
    S, L = np.broadcast_arrays(S, L)
    r = np.array([nd.r for nd in needles])[:, None, None]
    a_n = np.array([nd.a_n for nd in needles])[:, None, None]
    ev = _evaluate(S, L, r, a_n, tissue)
    J = _cost(ev, tissue, xi)                                               # (N, n0, n0)
    evals = J.size
    feasible = bool(np.isfinite(J).any())
    grid = J if feasible else _violation(ev)
    seeds = [(k, i, j) for k in range(len(needles)) for (i, j) in _seeds(grid[k], n_seeds)]
    ks = np.array([t[0] for t in seeds])
    s = np.array([S[t] for t in seeds])
    l = np.array([L[t] for t in seeds])
    hs = (boxes[ks, 1] - boxes[ks, 0]) / (n0 - 1)
    hl = (boxes[ks, 3] - boxes[ks, 2]) / (n0 - 1)
    box = tuple(boxes[ks, c] for c in range(4))
    rk, ak = r.ravel()[ks], a_n.ravel()[ks]
    if not feasible:                                                        # phase 1: find the sliver
        viol = lambda s_, l_, r_, a_: _violation(_evaluate(s_, l_, r_, a_, tissue))  # noqa: E731
        s, l, v, ev1 = _pattern_search(viol, s, l, hs, hl, rk, ak, box, tol=1e-9, stop_at_zero=True)
        evals += ev1
        keep = v <= 0
        if not keep.any():
            return None, evals
        s, l, hs, hl, ks, rk, ak = (x[keep] for x in (s, l, hs, hl, ks, rk, ak))
        box = tuple(x[keep] for x in box)
    cost = lambda s_, l_, r_, a_: _cost(_evaluate(s_, l_, r_, a_, tissue), tissue, xi)  # noqa: E731
    s, l, best, ev2 = _pattern_search(cost, s, l, hs, hl, rk, ak, box)
    evals += ev2
    # a pattern search can stall in a narrow curved valley of the ℓ1 objective (along a kink
    # Φ_k = r_s,k^des) or a narrow corner of the feasible set: polish the best results with SLSQP
    for q in np.argsort(best)[:n_polish]:
        if np.isfinite(best[q]):
            (s[q], l[q], best[q]), ev3 = _polish(float(s[q]), float(l[q]), float(best[q]), needles[ks[q]],
                                                 tissue, xi)
            evals += ev3
    q = int(np.argmin(best))
    return (needles[ks[q]], float(s[q]), float(l[q])), evals


def _polish(s0: float, l0: float, J0: float, needle: Needle, tissue: TissueGeometry, xi: np.ndarray):
    """SLSQP from a feasible centre on min ξ·t s.t. |Φ − r_s^des|/u ≤ t, Υ ≤ 0 (eq. 2 made smooth).

    The constraints are tightened by 1 nm so that round-off leaves the SLSQP point feasible; if it
    is not, the best feasible point of an 11 × 11 grid of ±1 µm around it is taken. The start is
    kept unless the result is feasible and better. Returns ((s0, l0, J), evaluations).
    """
    r, a_n = needle.r, needle.a_n
    des = np.array([np.pi / 2, 0.0, tissue.l_io / 2, 0.0, np.pi / 2, 0.0])
    h = 1e-7
    cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
    n_eval = [0]

    def g(x):                            # x = (s0, l0)/r → values and d/dx of [d (6), −Υ (7), −domain (3)]
        key = x.tobytes()
        if key not in cache:
            S = r * np.array([x[0], x[0] + h, x[0]])
            L = r * np.array([x[1], x[1], x[1] + h])
            e = _evaluate(S, L, r, a_n, tissue)
            n_eval[0] += 3
            G = np.concatenate([(e["r_s"] - des[:, None]) / OBJECTIVE_UNITS[:, None],
                                -(e["upsilon"] + 1e-9) / 1e-3, -(e["domain"] + 1e-9) / 1e-3])
            cache[key] = (G[:, 0], (G[:, 1:] - G[:, :1]) / h)
        return cache[key]

    def cons(z):
        v, _ = g(z[:2])
        return np.concatenate([z[2:] - v[:6], z[2:] + v[:6], v[6:]])

    def cons_jac(z):
        _, D = g(z[:2])
        eye = np.eye(6)
        return np.block([[-D[:6], eye], [D[:6], eye], [D[6:], np.zeros((10, 6))]])

    x0 = np.array([s0, l0]) / r
    z0 = np.concatenate([x0, np.abs(g(x0)[0][:6])])
    res = minimize(lambda z: float(xi @ z[2:]), z0, jac=lambda z: np.concatenate([[0.0, 0.0], xi]),
                   method="SLSQP", constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
                   options={"maxiter": 60, "ftol": 1e-12})
    x1 = res.x[:2] * r
    J1 = float(_cost(_evaluate(x1[0], x1[1], r, a_n, tissue), tissue, xi))
    n = n_eval[0] + 1
    if not np.isfinite(J1):
        u = np.linspace(-1e-6, 1e-6, 11)
        S, L = np.broadcast_arrays(x1[0] + u[:, None], x1[1] + u[None, :])
        J = _cost(_evaluate(S, L, r, a_n, tissue), tissue, xi)
        k = np.unravel_index(int(np.argmin(J)), J.shape)
        x1, J1, n = np.array([S[k], L[k]]), float(J[k]), n + J.size
    if J1 < J0:
        return (float(x1[0]), float(x1[1]), J1), n
    return (s0, l0, J0), n


def _explain(needles: Sequence[Needle], tissue: TissueGeometry, n: int = 201) -> InfeasiblePlan:
    """Why no centre is feasible: prechecks, else the constraints violated at the least-violating centre."""
    reasons = [(nd, _precheck(nd, tissue)) for nd in needles]
    if all(pre is not None for _, pre in reasons):
        if len(needles) == 1:
            msg = reasons[0][1][1]
        else:
            msg = "no needle of the catalogue fits: " + "; ".join(
                f"{nd.name or f'd_c = {nd.d_c * 1e3:.1f} mm'}: {pre[1]}" for nd, pre in reasons)
        keys = tuple(dict.fromkeys(pre[0] for _, pre in reasons))
        return InfeasiblePlan(reason=msg, violated=keys, tissue=tissue, needles=tuple(needles))
    best = None
    for nd, pre in reasons:
        if pre is not None:
            continue
        s, l = _grid(centre_box(nd, tissue), n)
        ev = _evaluate(s[:, None], l[None, :], nd.r, nd.a_n, tissue)
        viol = np.concatenate([ev["upsilon"], ev["domain"]])                # (10, n, n), metres
        total = np.sum(np.maximum(viol, 0.0), axis=0)
        i = np.unravel_index(int(np.argmin(total)), total.shape)
        cand = (float(total[i]), nd, s[i[0]], l[i[1]], viol[(slice(None),) + i])
        if best is None or cand[0] < best[0]:
            best = cand
    _, nd, s0, l0, v = best
    names = CONSTRAINT_NAMES + ("reach_entry", "reach_exit", "arc")
    bad = [(names[k], v[k]) for k in range(len(names)) if v[k] > 0]
    parts = "; ".join(f"{_CONSTRAINT_TEXT[k]} (by {x * 1e3:.2f} mm)" for k, x in bad)
    msg = (f"no needle centre satisfies all constraints for {nd.name or f'd_c = {nd.d_c * 1e3:.1f} mm'}; "
           f"the least-violating centre (s0 = {s0 * 1e3:.2f} mm, l0 = {l0 * 1e3:.2f} mm): {parts}")
    return InfeasiblePlan(reason=msg, violated=tuple(k for k, _ in bad), tissue=tissue, needles=tuple(needles))


def plan_fixed(tissue: TissueGeometry, needle: Needle, xi, *, n0: int = 49, n_seeds: int = 6) -> NeedlePlan | InfeasiblePlan:
    """Fixed needle (e.g. :data:`CTX`): optimal centre (s0, l0) of eq. 2 by grid + pattern search."""
    return plan_catalogue(tissue, (needle,), xi, n0=n0, n_seeds=n_seeds)


def plan_catalogue(tissue: TissueGeometry, catalogue: Sequence[Needle] = DEFAULT_CATALOGUE, xi=XI_DEEP, *,
                   n0: int = 49, n_seeds: int = 6) -> NeedlePlan | InfeasiblePlan:
    """Needle selection: the needle of ``catalogue`` and centre that minimise J (eq. 2) under Υ ≤ 0."""
    xi = check_xi(xi)
    catalogue = tuple(catalogue)
    if not catalogue:
        raise ValueError("the needle catalogue is empty")
    usable = [nd for nd in catalogue if _precheck(nd, tissue) is None]
    found, evals = (None, 0) if not usable else _solve(usable, tissue, xi, n0, n_seeds)
    if found is None:
        return _explain(catalogue, tissue)
    nd, s0, l0 = found
    return make_plan(s0, l0, nd, tissue, xi, evaluations=evals)


def plan_bruteforce(tissue: TissueGeometry, needle: Needle, xi, n: int = 1001) -> NeedlePlan | InfeasiblePlan:
    """The paper's method: J on a dense n × n grid of the centre box, best feasible point."""
    xi = check_xi(xi)
    if _precheck(needle, tissue) is not None:
        return _explain((needle,), tissue)
    s, l = _grid(centre_box(needle, tissue), n)
    best = (np.inf, 0.0, 0.0)
    rows = max(1, 200_000 // n)
    for i in range(0, n, rows):
        J = _cost(_evaluate(s[i:i + rows, None], l[None, :], needle.r, needle.a_n, tissue), tissue, xi)
        k = np.unravel_index(int(np.argmin(J)), J.shape)
        if J[k] < best[0]:
            best = (float(J[k]), s[i + k[0]], l[k[1]])
    if not np.isfinite(best[0]):
        return _explain((needle,), tissue)
    return make_plan(best[1], best[2], needle, tissue, xi, evaluations=n * n)


# --------------------------------------------------------------------------------------------
# random configurations (tests and benchmark)
# --------------------------------------------------------------------------------------------

#: ranges of :func:`sample_configuration` (SI; ratios are relative to the quantity named)
CONFIGURATION_RANGES = {
    "d_c": (20e-3, 40e-3),            # needle diameter, m
    "a_n": (0.375, 0.5, 0.625),       # needle shape, one of
    "gamma_deg": (150.0, 180.0),      # tissue angle, degrees (paper's phantom ≈ 159°)
    "l_io_over_d_c": (0.3, 0.65),     # bite l_io as a fraction of the needle diameter
    "w_w_over_l_io": (0.15, 0.45),    # wound width as a fraction of l_io
    "h_ti": (1e-3, 3e-3),             # clearance, m
    "l_ins": (2e-3, 5e-3),            # grasp length, m
}


def sample_configuration(rng: np.random.Generator) -> tuple[TissueGeometry, Needle]:
    """One random tissue + needle from :data:`CONFIGURATION_RANGES` (uniform; a_n uniform of three)."""
    R = CONFIGURATION_RANGES
    d_c = rng.uniform(*R["d_c"])
    a_n = float(rng.choice(R["a_n"]))
    l_io = d_c * rng.uniform(*R["l_io_over_d_c"])
    tissue = TissueGeometry(gamma=np.radians(rng.uniform(*R["gamma_deg"])), l_io=l_io,
                            w_w=l_io * rng.uniform(*R["w_w_over_l_io"]),
                            h_ti=rng.uniform(*R["h_ti"]), l_ins=rng.uniform(*R["l_ins"]))
    return tissue, Needle(d_c=d_c, a_n=a_n, name=f"{a_n:g} circle, {d_c * 1e3:.1f} mm")


def sample_feasible_configuration(rng: np.random.Generator, max_tries: int = 100) -> tuple[TissueGeometry, Needle]:
    """Rejection sampling: a configuration with a feasible centre on a 201 × 201 brute-force grid."""
    for _ in range(max_tries):
        tissue, needle = sample_configuration(rng)
        if plan_bruteforce(tissue, needle, XI_DEEP, n=201).feasible:
            return tissue, needle
    raise RuntimeError(f"no feasible configuration in {max_tries} draws")
