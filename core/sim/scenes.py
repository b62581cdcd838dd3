"""Scenes (rigs): a frozen, JSON-backed description of what the simulator builds.

A :class:`SceneSpec` says everything needed to rebuild a scene bit for bit:

* ``task`` — the gesture kind it is built for (``retraction``, ``thread-grasp``, …);
* ``robots`` — the rig's robots by name (:data:`ROBOT_NAMES`; the simulator builds ``psm1``,
  ``psm2`` and ``ecm`` today), each placed by its own section (``psm`` for psm1, ``psm2`` for
  psm2, ``ecm_rcm_distance``); the retraction scenes have two PSMs entering from either side,
  as on a dVRK (paper 003 §IV: "a clinical DVSS, including … two PSMs");
* its objects — ``flap`` (retraction: the flap's shape and placement on a textured background
  plane; a retraction scene may have none — "no flap, no plan") or ``thread`` on ``tissue``
  (thread grasping: a suture lying on a smooth textured surface, see :class:`ThreadSpec`,
  :class:`TissueSpec` and :mod:`core.sim.thread_body`);
* ``checkerboard`` — the background carries paper 003's green checkerboard (Fig. 10b), the
  target of its HSV visible-background filter (:func:`core.metrics.visibility.hsv_green`);
* the seeds of the procedural textures, colours, the lighting, the endoscope (left-camera) pose;
* ``calibration`` — the calibration error model of the rig (:class:`CalibrationSpec`; None: the
  PSM's default hand-eye error and an exact stereo model, as the retraction scenes have);
* ``suture`` — the suturing rig (paper 001): two Raven arms, a CTX needle and a tissue phantom
  (:class:`SutureSpec`; built by :mod:`core.sim.suture_world`).

Files live in ``scenes/<name>.json``; :func:`load_scene` reads one, :func:`list_scenes` lists
them, :func:`sample_flap_scene` draws a domain-randomised scene for training the flap U-Net
(paper 003 §II-B), :func:`sample_retraction_scene` a randomised scene for the retraction
benchmark (a flap obstructing the centre, two PSMs); :func:`core.sim.thread_scenes.sample_thread_scene`
draws thread scenes.

Frames (metres): world z up, the background's top surface is z = 0. The camera looks down at
the scene like the endoscope in paper 003 Fig. 1/9. The flap frame has its origin at the middle
of the flap's root (the side it continues beyond the image border), x toward the free edge,
y across, z up; its outline is the convex region

    0 ≤ s ≤ S(v) = L − bulge·(v/w_e)² + skew·v,   |v| ≤ w(s) = W/2·(1 − taper·s/L)

with w_e = w(L) (paper 003 Fig. 9's flaps: a rounded free edge toward the image centre).
"""

from __future__ import annotations

import json
import re
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

SCENES_DIR = Path(__file__).resolve().parents[2] / "scenes"
PLACEMENTS = ("left", "right", "bottom", "top", "oblique")
#: gesture kinds a scene may name, and the object each needs (retraction: a flap, or none at all)
TASKS = {"retraction": None, "thread-grasp": "thread", "suturing": "suture"}
#: robot names a rig may have (the simulated rig builds :data:`BUILT_ROBOTS` today; psm1 and the
#: ECM always, psm2 when the scene names it and places it)
ROBOT_NAMES = ("psm1", "psm2", "ecm", "raven_left", "raven_right")
BUILT_ROBOTS = ("psm1", "psm2", "ecm")
#: the robots of a suturing rig (core.sim.suture_world)
RAVEN_ROBOTS = ("raven_left", "raven_right")
#: tissue phantoms of the suturing rig (paper 001 §IV-A.3: TSM-10 soft, ITM-30 hard)
SUTURE_TISSUES = ("hard", "soft")
#: squares per side of the checkerboard background (odd: the pattern is the same under any flip
#: of the texture's axes, so its ground truth does not depend on the renderer's texture convention)
CHECKER_SQUARES = 21
#: the thread U-Net's tissue kinds (core.sim.thread_images.TISSUES) and thread shapes
TISSUE_KINDS = ("mucosa", "muscle", "fat", "phantom")
THREAD_SHAPES = ("curved", "one_crossing", "two_crossings")


@dataclass(frozen=True, kw_only=True)
class FlapSpec:
    """Shape and placement of the tissue flap (m, rad) and its physical parameters."""

    root_xy: tuple[float, float]     # world position of the root-middle point
    yaw: float                       # heading of the flap's x axis (root → free edge), rad
    length: float                    # L: root → free edge on the centre line
    width: float                     # W: width at the root
    taper: float = 0.1               # width shrinks by this fraction at the free edge
    bulge: float = 0.012             # how far the free edge's middle leads its corners
    skew: float = 0.0                # slope of the free edge (oblique edges)
    thickness: float = 0.012         # thickness in the interior
    edge_thickness: float = 0.004    # thickness at the free edge and sides
    rounding: float = 0.008          # width over which the thickness rounds off at the border
    segments: int = 8                # hinged segments root → free edge
    density: float = 1000.0          # kg/m³ (soft tissue ≈ water)
    friction: float = 0.6            # Coulomb friction against background and tool
    hinge_moment: float = 0.02       # N·m: the largest moment each hinge exerts back toward flat
    placement: str = "left"          # border the flap comes from (for bookkeeping/training)

    def __post_init__(self) -> None:
        for name in ("length", "width", "thickness", "edge_thickness", "rounding", "density", "hinge_moment"):
            if not getattr(self, name) > 0:
                raise ValueError(f"flap.{name} must be positive, got {getattr(self, name)!r}")
        if not 0 <= self.taper < 1:
            raise ValueError(f"flap.taper must lie in [0, 1), got {self.taper!r}")
        if self.bulge < 0:
            raise ValueError(f"flap.bulge must be non-negative, got {self.bulge!r}")
        if self.edge_thickness > self.thickness:
            raise ValueError("flap.edge_thickness must not exceed flap.thickness")
        if not 1 <= int(self.segments) <= 32:
            raise ValueError(f"flap.segments must be 1…32, got {self.segments!r}")
        if self.placement not in PLACEMENTS:
            raise ValueError(f"flap.placement must be one of {PLACEMENTS}, got {self.placement!r}")


@dataclass(frozen=True, kw_only=True)
class LightingSpec:
    """Endoscope lighting: the light rides on the scope; gain/vignette/tint are applied to the image."""

    direction: tuple[float, float, float] = (0.2, -0.3, 1.0)   # towards the light, world frame
    ambient: float = 0.55
    diffuse: float = 0.5
    specular: float = 0.15
    gain: float = 1.0
    vignette: float = 0.3            # brightness loss at the image corners (fraction)
    tint: tuple[float, float, float] = (1.0, 0.97, 0.95)
    blur: float = 0.0                # Gaussian blur of the optics, σ in pixels (0: none)
    noise: float = 1.5               # sensor noise, σ in grey levels

    def __post_init__(self) -> None:
        if not (self.blur >= 0 and self.noise >= 0):
            raise ValueError(f"lighting.blur and lighting.noise must be non-negative, got {self.blur!r}, "
                             f"{self.noise!r}")


@dataclass(frozen=True, kw_only=True)
class CameraSpec:
    """Left-camera placement: eye, look-at target and the world direction that is image-up."""

    eye: tuple[float, float, float] = (0.0, 0.0, 0.12)
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    baseline: float = 0.005          # paper 003: b = 5 mm
    fx: float = 863.0                # paper 003: f_c = 863 px
    width: int = 640
    height: int = 480
    near: float = 0.005
    far: float = 0.5

    def T_world_cam(self) -> np.ndarray:
        """4×4 pose of the left camera (OpenCV axes: z forward, x right, y down) in the world."""
        eye, target, up = (np.asarray(v, dtype=float) for v in (self.eye, self.target, self.up))
        z = target - eye
        if np.linalg.norm(z) < 1e-9:
            raise ValueError("camera eye and target coincide")
        z /= np.linalg.norm(z)
        y = -(up - (up @ z) * z)
        if np.linalg.norm(y) < 1e-9:
            raise ValueError("camera up is parallel to the viewing direction")
        y /= np.linalg.norm(y)
        x = np.cross(y, z)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, y, z], axis=1)
        T[:3, 3] = eye
        return T


@dataclass(frozen=True, kw_only=True)
class PSMPlacement:
    """Where the PSM's remote centre of motion is, where its shaft aims at q = 0, and its home."""

    rcm: tuple[float, float, float] = (-0.10, 0.0, 0.14)
    aim: tuple[float, float, float] = (0.0, 0.0, 0.0)
    q_home: tuple[float, ...] = (0.0, 0.0, 0.12, 0.0, 0.0, 0.0)
    jaw_home: float = 0.0
    in_view: bool = True             # draw the tool in rest renders (the World always has its PSM)

    def T_world_base(self) -> np.ndarray:
        """Pose of the PSM base (RCM) frame: −z toward ``aim``, y as close to world y as possible."""
        rcm, aim = np.asarray(self.rcm, dtype=float), np.asarray(self.aim, dtype=float)
        z = rcm - aim
        if np.linalg.norm(z) < 1e-9:
            raise ValueError("psm.rcm and psm.aim coincide")
        z /= np.linalg.norm(z)
        x = np.cross([0.0, 1.0, 0.0], z)
        if np.linalg.norm(x) < 1e-9:
            x = np.cross([1.0, 0.0, 0.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, y, z], axis=1)
        T[:3, 3] = rcm
        return T


@dataclass(frozen=True, kw_only=True)
class TissueSpec:
    """The smooth surface a thread lies on (m): a height field over world (x, y),

        z = h(x, y) = gx·x + gy·y + Σ A·sin(kx·x + ky·y + φ) + Σ B·exp(−|(x, y) − (bx, by)|² / 2σ²)

    meshed on a ``grid``-spaced lattice over ``extent`` around ``centre_xy`` (that mesh is both
    the rendered and the colliding surface), textured with the thread generator's procedural
    texture of ``kind`` (:mod:`core.sim.thread_images`, the kinds the thread U-Net knows) drawn
    from ``texture_seed``.
    """

    kind: str = "mucosa"
    texture_seed: int = 0
    centre_xy: tuple[float, float] = (0.0, 0.0)
    extent: tuple[float, float] = (0.16, 0.13)             # side lengths along world x, y
    grid: float = 0.004                                     # lattice spacing
    tilt: tuple[float, float] = (0.0, 0.0)                  # gx, gy (slopes)
    waves: tuple[tuple[float, float, float, float], ...] = ()   # (A, kx, ky, φ): m, rad/m, rad/m, rad
    bumps: tuple[tuple[float, float, float, float], ...] = ()   # (B, bx, by, σ): m, m, m, m
    friction: float = 0.8

    def __post_init__(self) -> None:
        if self.kind not in TISSUE_KINDS:
            raise ValueError(f"tissue.kind must be one of {TISSUE_KINDS}, got {self.kind!r}")
        if not (min(self.extent) > 0 and 0.0005 <= self.grid <= 0.01):
            raise ValueError(f"tissue.extent must be positive and tissue.grid within 0.5–10 mm, got "
                             f"{self.extent!r}, {self.grid!r}")
        for w in self.waves:
            if len(w) != 4:
                raise ValueError(f"tissue.waves entries are (A, kx, ky, phi), got {w!r}")
        for b in self.bumps:
            if len(b) != 4 or not b[3] > 0:
                raise ValueError(f"tissue.bumps entries are (B, bx, by, sigma > 0), got {b!r}")


@dataclass(frozen=True, kw_only=True)
class ThreadSpec:
    """A suture thread lying on the tissue (m, kg, N), built as a chain of rigid links.

    ``path_xy`` is the planar design curve, cut tip first, in world (x, y); the thread is draped
    on the tissue along it (its centre one radius above the surface, the upper pass lifted by one
    diameter where the curve crosses itself — ``over[k]`` = 0 puts the pass nearer the tip on top
    at the k-th crossing in order along the curve) and cut into links of equal chord
    ``length / n`` (n = round(length / link_length)), so the chain is exactly ``length`` long.
    Physical parameters: see :mod:`core.sim.thread_body`.
    """

    length: float                                   # 3D length of the chain
    diameter: float = 0.0003
    shape: str = "curved"                           # curved | one_crossing | two_crossings
    path_xy: tuple[tuple[float, float], ...]
    over: tuple[int, ...] = ()
    rgb: tuple[int, int, int] = (90, 40, 150)
    link_length: float = 0.002
    mass_per_length: float = 0.02                   # kg/m (scaled up from ≈ 1e-4 for the solver)
    friction: float = 0.8
    rolling_friction: float = 0.0001                # m (resists rolling about the thread's axis)
    damping: float = 0.5                            # linear and angular velocity damping (1/s)
    anchored: bool = True                           # the far end is stitched into the tissue
    anchor_force: float = 3.0                       # N, the most the stitch holds
    grip_force: float = 2.0                         # N, the most a closed jaw holds before it slips
    solver_iterations: int = 15                     # the thread world's solver iterations

    def __post_init__(self) -> None:
        if not 0.05 <= self.length <= 0.25:
            raise ValueError(f"thread.length must be 0.05–0.25 m, got {self.length!r}")
        if not 0.0001 <= self.diameter <= 0.0005:
            raise ValueError(f"thread.diameter must be 0.1–0.5 mm (given in m), got {self.diameter!r}")
        if self.shape not in THREAD_SHAPES:
            raise ValueError(f"thread.shape must be one of {THREAD_SHAPES}, got {self.shape!r}")
        if not 0.001 <= self.link_length <= 0.005:
            raise ValueError(f"thread.link_length must be 1–5 mm (given in m), got {self.link_length!r}")
        P = np.asarray(self.path_xy, dtype=float)
        if P.ndim != 2 or P.shape[1] != 2 or len(P) < 2 or not np.all(np.isfinite(P)):
            raise ValueError("thread.path_xy must be a list of at least two finite (x, y) points")
        if np.linalg.norm(np.diff(P, axis=0), axis=1).sum() < self.length:
            raise ValueError("thread.path_xy is shorter than thread.length")
        if any(o not in (0, 1) for o in self.over):
            raise ValueError(f"thread.over entries must be 0 or 1, got {self.over!r}")
        for name in ("mass_per_length", "friction", "anchor_force", "grip_force"):
            if not getattr(self, name) > 0:
                raise ValueError(f"thread.{name} must be positive, got {getattr(self, name)!r}")
        if not 1 <= int(self.solver_iterations) <= 100:
            raise ValueError(f"thread.solver_iterations must be 1–100, got {self.solver_iterations!r}")


@dataclass(frozen=True, kw_only=True)
class CalibrationSpec:
    """The rig's calibration error model (drawn once per trial from the World's seed).

    Hand-eye: the registration a robot plans with is ``T_cam_base_estimate = Δ·T_cam_base_true``,
    Δ a rigid error in the camera frame: its translation has a component along the optical axis
    of magnitude uniform in ``depth_mm`` (random sign) and Gaussian components across it (σ
    ``lateral_mm`` each); its rotation is a rotation vector of Gaussian components (σ
    ``rotation_deg`` each). Stereo: the camera model the perception is given differs from the
    one the renderer uses by a relative focal-length error (σ ``focal_rel``, on fx and fy alike:
    a pure depth error, Z scales and X, Y do not), a principal-point shift (σ ``principal_px``
    on cx and on cy) and a relative baseline error (σ ``baseline_rel``: everything scales).
    Gaussians are truncated at ``truncate`` σ.
    Defaults reproduce paper 002's E3 (Table IV); see :mod:`core.sim.calibration`.
    ``trial`` is the seed of this trial's draw (set by :func:`core.sim.world.trial_spec`).
    """

    depth_mm: tuple[float, float] = (1.0, 12.5)
    lateral_mm: float = 0.8
    rotation_deg: float = 0.2
    focal_rel: float = 0.005
    principal_px: float = 1.0
    baseline_rel: float = 0.002
    truncate: float = 2.0
    trial: int | None = None

    def __post_init__(self) -> None:
        lo, hi = self.depth_mm
        if not 0 <= lo <= hi:
            raise ValueError(f"calibration.depth_mm must be (lo, hi) with 0 ≤ lo ≤ hi, got {self.depth_mm!r}")
        for name in ("lateral_mm", "rotation_deg", "focal_rel", "principal_px", "baseline_rel"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"calibration.{name} must be non-negative, got {getattr(self, name)!r}")
        if not self.truncate > 0:
            raise ValueError(f"calibration.truncate must be positive, got {self.truncate!r}")

    @staticmethod
    def exact() -> "CalibrationSpec":
        """No error at all (a perfectly calibrated rig)."""
        return CalibrationSpec(depth_mm=(0.0, 0.0), lateral_mm=0.0, rotation_deg=0.0, focal_rel=0.0,
                               principal_px=0.0, baseline_rel=0.0)


@dataclass(frozen=True, kw_only=True)
class CableErrorSpec:
    """The Raven arms' cable-driven error (:class:`core.robots.cable_error.CableErrorParams`, same
    names and units: rad, m, N, N·m, per joint in ``core.robots.raven.JOINT_NAMES`` order); None
    fields keep that module's defaults (≈ 26 mm, 20° for a kinematic-only controller).
    ``enabled`` = False builds arms whose joints are exactly what they read (benchmarks only)."""

    enabled: bool = True
    encoder_offset: tuple[float, ...] | None = None
    compliance: tuple[float, ...] | None = None
    backlash: tuple[float, ...] | None = None
    tool_mass: float | None = None
    tool_torque: float | None = None
    base_translation: float | None = None
    base_rotation: float | None = None
    spread: float | None = None

    def __post_init__(self) -> None:
        for name in ("encoder_offset", "compliance", "backlash"):
            v = getattr(self, name)
            if v is not None and (len(v) != 6 or not np.all(np.isfinite(np.asarray(v, dtype=float)))):
                raise ValueError(f"suture.cable_error.{name} needs 6 finite values (one per joint), got {v!r}")
        for name in ("compliance", "backlash", "tool_mass", "tool_torque", "base_translation", "base_rotation",
                     "spread"):
            v = getattr(self, name)
            if v is not None and np.any(np.asarray(v, dtype=float) < 0):
                raise ValueError(f"suture.cable_error.{name} must be non-negative, got {v!r}")

    def params(self):
        """The :class:`~core.robots.cable_error.CableErrorParams` these fields give."""
        from core.robots.cable_error import DEFAULT_PARAMS

        over = {f.name: (np.asarray(getattr(self, f.name), dtype=float) if isinstance(getattr(self, f.name), tuple)
                         else getattr(self, f.name))
                for f in fields(self) if f.name != "enabled" and getattr(self, f.name) is not None}
        return replace(DEFAULT_PARAMS, **over)


@dataclass(frozen=True, kw_only=True)
class SutureSpec:
    """The suturing rig of paper 001 (m, rad, N): a tissue phantom with a wound, two Raven arms
    and a CTX needle (see :mod:`core.sim.suture_world` for the bodies and their rules).

    Phantom geometry (the planner's :class:`core.planning.needle_path.TissueGeometry`): tissue
    angle ``gamma`` (the crest's interior angle, ≤ π), ``l_io`` = |I_d O_d|, wound width ``w_w``,
    ``h_ti``, ``l_ins``; the wound is ``wound_length`` long, the two stitches (I_d, O_d pairs) lie
    ``stitch_spacing`` apart along it. ``tissue`` "hard" or "soft" sets the default stiffness
    (N/m) of how far the phantom gives under the needle before it is punctured at
    ``puncture_force`` (paper 001 §IV-A.3: skin 0.01–0.03 N/mm soft, 0.12–0.21 N/mm hard).
    Placement: the phantom's centre ``phantom_xy`` (world, m) and heading ``phantom_yaw``, each
    trial moved by up to ``placement_shift`` and turned by up to ``placement_turn`` (drawn from
    the World's seed); the arms' remote centres ``rcm_distance`` from the workspace centre,
    ``approach_tilt`` from the vertical, on either side and beyond the wound's far end
    (``approach_azimuth`` from the wound's axis; the camera looks from its near end). The inserting arm (``inserting``) starts
    with the needle in its open jaws (placed there by an assistant: paper 001's step I).
    """

    tissue: str = "hard"
    gamma: float = float(np.radians(160.0))
    l_io: float = 0.012
    w_w: float = 0.004
    h_ti: float = 0.002
    l_ins: float = 0.004
    wound_length: float = 0.030
    stitch_spacing: float = 0.012
    stiffness: float | None = None
    puncture_force: float = 0.06
    needle_arc_length: float = 0.048           # CTX: 48 mm half circle
    needle_shape: float = 0.5                  # a_n
    needle_wire: float = 0.0009                # wire diameter
    phantom_xy: tuple[float, float] = (0.0, 0.0)
    phantom_yaw: float = 0.0
    placement_shift: float = 0.003
    placement_turn: float = float(np.radians(5.0))
    rcm_distance: float = 0.36
    approach_tilt: float = float(np.radians(50.0))
    approach_azimuth: float = float(np.radians(50.0))
    inserting: str = "raven_left"
    grasp_jitter: float = float(np.radians(15.0))  # the needle's grasp position along its arc, ± (rad)
    cable_error: CableErrorSpec = CableErrorSpec()

    def __post_init__(self) -> None:
        if self.tissue not in SUTURE_TISSUES:
            raise ValueError(f"suture.tissue must be one of {SUTURE_TISSUES}, got {self.tissue!r}")
        if not np.radians(120.0) <= self.gamma <= np.pi + 1e-12:
            raise ValueError(f"suture.gamma (tissue angle) must lie within 120°–180° (given in rad), got "
                             f"{self.gamma!r}")
        if not 0.001 <= self.w_w <= 0.015:
            raise ValueError(f"suture.w_w (wound width) must be 1–15 mm (given in m), got {self.w_w!r}")
        if not self.w_w + 0.002 <= self.l_io <= 0.03:
            raise ValueError(f"suture.l_io must exceed the wound width by ≥ 2 mm and be ≤ 30 mm, got l_io="
                             f"{self.l_io!r} m, w_w={self.w_w!r} m")
        for name in ("h_ti", "l_ins", "puncture_force", "needle_wire", "rcm_distance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"suture.{name} must be positive, got {getattr(self, name)!r}")
        if not 0.01 <= self.wound_length <= 0.04:
            raise ValueError(f"suture.wound_length must be 10–40 mm (given in m), got {self.wound_length!r}")
        if not 0.004 <= self.stitch_spacing <= self.wound_length - 0.004:
            raise ValueError(f"suture.stitch_spacing must be 4 mm … wound_length − 4 mm, got {self.stitch_spacing!r}")
        if self.stiffness is not None and not self.stiffness > 0:
            raise ValueError(f"suture.stiffness must be positive (N/m), got {self.stiffness!r}")
        if not 0.02 <= self.needle_arc_length <= 0.08 or not 0.25 <= self.needle_shape <= 0.75:
            raise ValueError(f"suture.needle_arc_length must be 20–80 mm and needle_shape 0.25–0.75, got "
                             f"{self.needle_arc_length!r}, {self.needle_shape!r}")
        if self.inserting not in RAVEN_ROBOTS:
            raise ValueError(f"suture.inserting must be one of {RAVEN_ROBOTS}, got {self.inserting!r}")
        if not 0.23 < self.rcm_distance < 0.5:
            raise ValueError(f"suture.rcm_distance must lie within the insertion range 0.23–0.5 m, got "
                             f"{self.rcm_distance!r}")
        if not 0 <= self.approach_azimuth <= np.pi:
            raise ValueError(f"suture.approach_azimuth must be 0–180° (given in rad), got {self.approach_azimuth!r}")
        if not 0 <= self.approach_tilt <= np.radians(70):
            raise ValueError(f"suture.approach_tilt must be 0–70° (given in rad), got {self.approach_tilt!r}")
        if self.placement_shift < 0 or self.placement_turn < 0 or self.grasp_jitter < 0:
            raise ValueError("suture.placement_shift, placement_turn and grasp_jitter must be non-negative")

    @property
    def k_tissue(self) -> float:
        """Stiffness (N/m) of the phantom under the needle: ``stiffness``, or the paper's skin
        stiffness midpoints — hard (ITM-30) 165 N/m, soft (TSM-10) 20 N/m."""
        if self.stiffness is not None:
            return float(self.stiffness)
        return 165.0 if self.tissue == "hard" else 20.0

    @property
    def extracting(self) -> str:
        return RAVEN_ROBOTS[1] if self.inserting == RAVEN_ROBOTS[0] else RAVEN_ROBOTS[0]

    def tissue_geometry(self):
        """The planner's :class:`~core.planning.needle_path.TissueGeometry` of this phantom."""
        from core.planning.needle_path import TissueGeometry

        return TissueGeometry(gamma=self.gamma, l_io=self.l_io, w_w=self.w_w, h_ti=self.h_ti, l_ins=self.l_ins)


@dataclass(frozen=True, kw_only=True)
class SceneSpec:
    """One scene (rig + objects). ``seed`` drives the procedural textures (and nothing else)."""

    name: str
    task: str = "retraction"         # the gesture kind the scene is built for (GET /api/v1/scenes)
    description: str = ""
    seed: int = 0
    robots: tuple[str, ...] = ("psm1", "ecm")
    flap: FlapSpec | None = None
    thread: ThreadSpec | None = None
    tissue: TissueSpec | None = None
    calibration: CalibrationSpec | None = None
    suture: SutureSpec | None = None
    flap_rgb: tuple[int, int, int] = (222, 160, 140)
    background_rgb: tuple[int, int, int] = (170, 60, 55)
    background_size: float = 0.20    # side of the square background (m)
    vessels: int = 14                # vessels drawn into the background texture
    fat: float = 0.25                # fraction of the background covered by yellow fat patches
    lighting: LightingSpec = LightingSpec()
    camera: CameraSpec = CameraSpec()
    psm: PSMPlacement = PSMPlacement()
    psm2: PSMPlacement | None = None  # the second PSM (robot "psm2"), when the rig has one
    ecm_rcm_distance: float = 0.06   # ECM RCM above the camera along −optical axis (m)
    checkerboard: bool = False       # paper 003 Fig. 10b: a green checkerboard on the background

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"scene task must be one of {sorted(TASKS)}, got {self.task!r}")
        bad = [r for r in self.robots if r not in ROBOT_NAMES]
        if bad or len(set(self.robots)) != len(self.robots) or not self.robots:
            raise ValueError(f"scene robots must be distinct names from {ROBOT_NAMES}, got {list(self.robots)!r}")
        need = TASKS[self.task]
        if need is not None and getattr(self, need) is None:
            raise ValueError(f"a {self.task!r} scene needs a {need!r} section")
        if (self.suture is not None) != (self.task == "suturing"):
            raise ValueError("a 'suture' section belongs to a 'suturing' scene, and only there")
        if self.suture is not None:
            if set(self.robots) != set(RAVEN_ROBOTS):
                raise ValueError(f"a 'suturing' scene's robots are {list(RAVEN_ROBOTS)}, got {list(self.robots)!r}")
            if self.flap is not None or self.thread is not None or self.tissue is not None or self.psm2 is not None:
                raise ValueError("a 'suturing' scene has no 'flap', 'thread', 'tissue' or 'psm2' section (its "
                                 "phantom and arms are in its 'suture' section)")
            return
        if self.flap is not None and self.thread is not None:
            raise ValueError("a scene has one of the objects 'flap' and 'thread', not both")
        if self.task == "retraction" and self.thread is not None:
            raise ValueError("a 'retraction' scene has a 'flap' section (or no object at all), not a thread")
        if self.flap is None and self.thread is None and self.task != "retraction":
            raise ValueError(f"a {self.task!r} scene needs a 'thread' section (only a retraction scene may "
                             "have no object: a background without a flap)")
        if ("psm2" in self.robots) != (self.psm2 is not None):
            raise ValueError("a scene names robot 'psm2' exactly when it has a 'psm2' section placing it")
        if "psm2" in self.robots and self.thread is not None:
            raise ValueError("the thread worlds have one PSM: robot 'psm2' is for retraction scenes")
        if self.checkerboard and self.thread is not None:
            raise ValueError("the checkerboard background is for retraction scenes")
        if self.thread is not None and self.tissue is None:
            raise ValueError("a scene with a thread needs a 'tissue' section (the surface it lies on)")

    @property
    def kind(self) -> str:
        """"flap", "thread" or "suture": which object world the scene builds (a flap-free
        retraction scene: "flap", the flap world without its flap)."""
        if self.suture is not None:
            return "suture"
        return "thread" if self.thread is not None else "flap"

    @property
    def psms(self) -> dict[str, PSMPlacement]:
        """The PSMs' placements by robot name (``psm1``, and ``psm2`` when the rig has one)."""
        out = {"psm1": self.psm}
        if self.psm2 is not None:
            out["psm2"] = self.psm2
        return out

    def T_world_cam(self) -> np.ndarray:
        return self.camera.T_world_cam()

    def to_dict(self) -> dict:
        return _to_jsonable(asdict(self))

    @classmethod
    def from_dict(cls, d: dict) -> "SceneSpec":
        if not isinstance(d, dict):
            raise ValueError("a scene must be a JSON object")
        d = dict(d)
        task = d.get("task", "retraction")
        if task == "suturing" and d.get("suture") is None:
            raise ValueError("scene has neither a 'flap' nor a 'thread' section, nor the 'suture' section a "
                             "'suturing' scene needs")
        if "flap" not in d and "thread" not in d and task not in ("retraction", "suturing"):
            raise ValueError("scene has neither a 'flap' nor a 'thread' section")
        if isinstance(d.get("suture"), dict):
            sut = dict(d["suture"])
            if sut.get("cable_error") is not None:
                sut["cable_error"] = _build(CableErrorSpec, sut["cable_error"], "suture.cable_error")
            d["suture"] = sut
        for key, typ in (("flap", FlapSpec), ("thread", ThreadSpec), ("tissue", TissueSpec), ("suture", SutureSpec),
                         ("calibration", CalibrationSpec), ("lighting", LightingSpec), ("camera", CameraSpec),
                         ("psm", PSMPlacement), ("psm2", PSMPlacement)):
            if d.get(key) is not None:
                d[key] = _build(typ, d[key], key)
        return _build(cls, d, "scene")


def _build(cls, d: dict, where: str):
    if not isinstance(d, dict):
        raise ValueError(f"{where} must be a JSON object")
    known = {f.name for f in fields(cls)}
    unknown = set(d) - known
    if unknown:
        raise ValueError(f"unknown field(s) in {where}: {sorted(unknown)}; known: {sorted(known)}")
    conv = {k: _tuples(v) for k, v in d.items()}
    try:
        return cls(**conv)
    except TypeError as e:
        raise ValueError(f"bad {where}: {e}") from None


def _tuples(v):
    return tuple(_tuples(x) for x in v) if isinstance(v, list) else v


def _to_jsonable(x):
    if isinstance(x, dict):
        return {k: _to_jsonable(v) for k, v in x.items() if v is not None}
    if isinstance(x, (list, tuple)):
        return [_to_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    return x


def list_scenes(directory: str | Path | None = None) -> list[str]:
    """Names of the scene files in ``scenes/`` (sorted)."""
    return sorted(p.stem for p in Path(directory or SCENES_DIR).glob("*.json"))


def load_scene(name: str, directory: str | Path | None = None) -> SceneSpec:
    """Read ``scenes/<name>.json``. Unknown names raise ValueError naming the known scenes."""
    directory = Path(directory or SCENES_DIR)
    known = list_scenes(directory)
    if not isinstance(name, str) or name not in known:
        raise ValueError(f"unknown scene {name!r}; known scenes: {', '.join(known)}")
    with open(directory / f"{name}.json", encoding="utf-8") as f:
        spec = SceneSpec.from_dict(json.load(f))
    if spec.name != name:
        raise ValueError(f"scene file {name}.json names itself {spec.name!r}")
    return spec


def save_scene(spec: SceneSpec, directory: str | Path | None = None) -> Path:
    path = Path(directory or SCENES_DIR) / f"{spec.name}.json"
    text = json.dumps(spec.to_dict(), indent=2)
    text = re.sub(r"\[\s*([-0-9.e,\s]+?)\s*\]", lambda m: "[" + ", ".join(m.group(1).split()).replace(",,", ",") + "]", text)
    path.write_text(text + "\n", encoding="utf-8")
    return path


# --------------------------------------------------------------------------- randomisation
def _footprint_half(spec_cam: CameraSpec) -> tuple[float, float]:
    h = float(np.linalg.norm(np.subtract(spec_cam.eye, spec_cam.target)))
    return h * (spec_cam.width / 2) / spec_cam.fx, h * (spec_cam.height / 2) / spec_cam.fx


def sample_flap_scene(rng: np.random.Generator, name: str = "random") -> SceneSpec:
    """A domain-randomised flap scene (paper 003 §II-B augmentation, done in the renderer).

    Randomised: flap shape (length, width, taper, bulge, skew, thickness), placement (from the
    left/right/bottom/top border or obliquely from a corner, with a yaw jitter), flap and
    background colour, texture seeds, vessel count and fat, lighting (direction, ambient,
    diffuse, gain, vignette, tint), camera height, tilt and roll, and whether the tool is in
    view (and where). The flap covers roughly 25–70 % of the image.
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError("sample_flap_scene needs a numpy.random.Generator")
    u = rng.uniform
    height = u(0.095, 0.145)
    tilt, tilt_dir, roll = np.radians(u(0, 12)), u(-np.pi, np.pi), u(-np.pi, np.pi) * 0.15
    target = np.array([0.0, 0.0, 0.0])
    eye = target + height * np.array([np.sin(tilt) * np.cos(tilt_dir), np.sin(tilt) * np.sin(tilt_dir),
                                      np.cos(tilt)])
    up = np.array([-np.sin(roll), np.cos(roll), 0.0])
    camera = CameraSpec(eye=tuple(eye), target=tuple(target), up=tuple(up))
    hx, hy = _footprint_half(camera)

    placement = PLACEMENTS[int(rng.integers(len(PLACEMENTS)))]
    if placement == "oblique":
        corner = np.array([rng.choice([-1.0, 1.0]) * hx, rng.choice([-1.0, 1.0]) * hy])
        heading = float(np.arctan2(-corner[1], -corner[0]))
        half_extent = float(np.hypot(hx, hy))
    else:
        heading = {"left": 0.0, "right": np.pi, "bottom": np.pi / 2, "top": -np.pi / 2}[placement]
        # image 'bottom' is world −y (image y is down = world −y)
        half_extent = hx if placement in ("left", "right") else hy
    heading += np.radians(u(-15, 15))
    d = np.array([np.cos(heading), np.sin(heading)])
    outside = u(0.005, 0.02)
    root = -d * (half_extent + outside)
    cover = u(0.3, 0.65)                               # how far across the view the free edge reaches
    length = float(outside + 2 * half_extent * cover)
    across = 2 * (hy if placement in ("left", "right") else hx) if placement != "oblique" else 2 * half_extent
    width = float(across * u(0.6, 1.5))
    thickness = u(0.008, 0.018)
    flap = FlapSpec(root_xy=(float(root[0]), float(root[1])), yaw=float(heading), length=length, width=width,
                    taper=u(0.0, 0.5), bulge=u(0.0, 0.5) * length * 0.5, skew=u(-0.3, 0.3),
                    thickness=thickness, edge_thickness=thickness * u(0.25, 0.5), rounding=u(0.004, 0.012),
                    segments=8, placement=placement)

    def colour(lo, hi):
        return tuple(int(c) for c in rng.integers(lo, hi))

    flap_rgb = colour((170, 100, 80), (250, 200, 180))
    bg_rgb = colour((120, 30, 25), (210, 110, 95))
    lighting = LightingSpec(direction=(u(-0.5, 0.5), u(-0.5, 0.5), 1.0), ambient=u(0.4, 0.7), diffuse=u(0.3, 0.6),
                            specular=u(0.0, 0.3), gain=u(0.8, 1.2), vignette=u(0.1, 0.5),
                            tint=(1.0, u(0.9, 1.05), u(0.85, 1.05)))
    in_view = bool(rng.random() < 0.5)
    side = rng.choice([-1.0, 1.0])
    rcm = (side * u(0.07, 0.11), u(-0.04, 0.04), u(0.11, 0.16))
    aim = (u(-0.6, 0.6) * hx, u(-0.6, 0.6) * hy, 0.0)
    dist = float(np.linalg.norm(np.subtract(rcm, aim)))
    q_home = (u(-0.15, 0.15), u(-0.15, 0.15), dist * u(0.5, 0.85), u(-1.0, 1.0), u(-0.5, 0.5), u(-0.5, 0.5))
    psm = PSMPlacement(rcm=rcm, aim=aim, q_home=q_home, jaw_home=u(0.0, 0.8), in_view=in_view)
    return SceneSpec(name=name, description=f"randomised {placement} flap", seed=int(rng.integers(2**31)),
                     flap=flap, flap_rgb=flap_rgb, background_rgb=bg_rgb, vessels=int(rng.integers(4, 24)),
                     fat=u(0.0, 0.45), lighting=lighting, camera=camera, psm=psm)


def _psm_home_out_of_view(placement: PSMPlacement, camera: CameraSpec, margin_px: float = 60.0) -> PSMPlacement:
    """``placement`` with its home insertion shortened (5 mm steps) until the tool's tip and wrist
    project at least ``margin_px`` outside the image (or lie behind the camera): parked outside the view."""
    from core.robots.psm import PSMKinematics

    kin = PSMKinematics()
    T_cam_world = np.linalg.inv(camera.T_world_cam())
    T_wb = placement.T_world_base()
    q = np.asarray(placement.q_home, dtype=float).copy()
    f = camera.fx
    while q[2] > 0.03:
        F = kin.frames(q)
        pts = np.array([(T_cam_world @ T_wb @ F[k])[:3, 3] for k in (3, 6)])
        inside = False
        for X, Y, Z in pts:
            if Z <= 0:
                continue
            u, v = f * X / Z + (camera.width - 1) / 2, f * Y / Z + (camera.height - 1) / 2
            inside |= (-margin_px < u < camera.width + margin_px) and (-margin_px < v < camera.height + margin_px)
        if not inside:
            break
        q[2] -= 0.005
    return replace(placement, q_home=tuple(float(x) for x in q))


def sample_retraction_scene(rng: np.random.Generator, name: str = "random-retraction",
                            checkerboard: bool = False) -> SceneSpec:
    """A randomised retraction scene for ``assent bench retraction --random`` (issue 16): a flap that
    obstructs the centre of the view — from the left, right, bottom or top border or obliquely from
    a corner, its heading turned by up to ±20°, its free edge reaching 50–65 % of the way across
    (past the image centre), 0.9–1.4 times as wide as the view across — with random shape (taper,
    bulge, skew, thickness), stiffness and friction, colours, textures, lighting, camera height
    (0.105–0.135 m), tilt (≤ 8°) and roll (≤ ±20°), and the two PSMs of a dVRK entering from the
    left (psm1) and the right (psm2), their remote centres jittered, parked outside the view.

    A different generator from :func:`sample_flap_scene` (the U-Net's training scenes): the same
    seed gives another scene.
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError("sample_retraction_scene needs a numpy.random.Generator")
    u = rng.uniform
    height = u(0.105, 0.135)
    tilt, tilt_dir, roll = np.radians(u(0, 8)), u(-np.pi, np.pi), np.radians(u(-20, 20))
    target = np.array([0.0, 0.0, 0.0])
    eye = target + height * np.array([np.sin(tilt) * np.cos(tilt_dir), np.sin(tilt) * np.sin(tilt_dir),
                                      np.cos(tilt)])
    up = np.array([-np.sin(roll), np.cos(roll), 0.0])
    camera = CameraSpec(eye=tuple(float(x) for x in eye), target=tuple(target), up=tuple(float(x) for x in up))
    hx, hy = _footprint_half(camera)

    placement = PLACEMENTS[int(rng.integers(len(PLACEMENTS)))]
    if placement == "oblique":
        corner = np.array([rng.choice([-1.0, 1.0]) * hx, rng.choice([-1.0, 1.0]) * hy])
        heading = float(np.arctan2(-corner[1], -corner[0]))
        half_extent, across = float(np.hypot(hx, hy)), float(2 * np.hypot(hx, hy) * 0.8)
    else:
        heading = {"left": 0.0, "right": np.pi, "bottom": np.pi / 2, "top": -np.pi / 2}[placement]
        half_extent = hx if placement in ("left", "right") else hy
        across = 2 * (hy if placement in ("left", "right") else hx)
    heading += np.radians(u(-20, 20))
    d = np.array([np.cos(heading), np.sin(heading)])
    outside = u(0.01, 0.02)
    root = -d * (half_extent + outside)
    length = float(outside + 2 * half_extent * u(0.5, 0.65))
    width = float(across * u(0.9, 1.4))
    thickness = u(0.009, 0.015)
    flap = FlapSpec(root_xy=(float(root[0]), float(root[1])), yaw=float(heading), length=length, width=width,
                    taper=u(0.0, 0.3), bulge=u(0.1, 0.3) * length, skew=u(-0.2, 0.2), thickness=thickness,
                    edge_thickness=thickness * u(0.3, 0.45), rounding=u(0.006, 0.01), segments=8,
                    friction=u(0.5, 0.7), hinge_moment=u(0.015, 0.025), placement=placement)

    def colour(lo, hi):
        return tuple(int(c) for c in rng.integers(lo, hi))

    flap_rgb = colour((190, 120, 100), (245, 190, 170))
    bg_rgb = colour((130, 40, 35), (200, 95, 85))
    lighting = LightingSpec(direction=(u(-0.4, 0.4), u(-0.4, 0.4), 1.0), ambient=u(0.45, 0.65), diffuse=u(0.35, 0.55),
                            specular=u(0.05, 0.25), gain=u(0.85, 1.15), vignette=u(0.15, 0.4),
                            tint=(1.0, u(0.92, 1.02), u(0.88, 1.02)))
    psms = []
    for side in (-1.0, 1.0):
        rcm = (side * u(0.09, 0.11), u(-0.02, 0.02), u(0.13, 0.15))
        aim = (u(-0.01, 0.01), u(-0.01, 0.01), 0.0)
        p = PSMPlacement(rcm=tuple(float(x) for x in rcm), aim=aim, q_home=(0.0, 0.0, 0.1, 0.0, 0.0, 0.0),
                         jaw_home=0.0, in_view=True)
        psms.append(_psm_home_out_of_view(p, camera))
    return SceneSpec(name=name, description=f"randomised retraction scene: {placement} flap, two PSMs",
                     seed=int(rng.integers(2**31)), robots=("psm1", "psm2", "ecm"), flap=flap, flap_rgb=flap_rgb,
                     background_rgb=bg_rgb, vessels=int(rng.integers(6, 22)), fat=u(0.05, 0.4), lighting=lighting,
                     camera=camera, psm=psms[0], psm2=psms[1], checkerboard=bool(checkerboard))


__all__ = ["SceneSpec", "SutureSpec", "CableErrorSpec", "RAVEN_ROBOTS", "SUTURE_TISSUES",
           "FlapSpec", "ThreadSpec", "TissueSpec", "CalibrationSpec", "LightingSpec", "CameraSpec",
           "PSMPlacement", "load_scene", "list_scenes", "save_scene", "sample_flap_scene", "sample_retraction_scene",
           "SCENES_DIR", "PLACEMENTS", "CHECKER_SQUARES",
           "TASKS", "ROBOT_NAMES", "BUILT_ROBOTS", "TISSUE_KINDS", "THREAD_SHAPES", "replace"]
