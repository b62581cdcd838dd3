"""Retraction scenes: a frozen, JSON-backed description of what the simulator builds.

A :class:`SceneSpec` says everything needed to rebuild a scene bit for bit: the flap's shape and
placement on the background, the seeds of the procedural textures, colours, the lighting, the
endoscope (left-camera) pose and the PSM's RCM placement. Files live in ``scenes/<name>.json``;
:func:`load_scene` reads one, :func:`list_scenes` lists them, :func:`sample_flap_scene` draws a
domain-randomised scene for training the flap U-Net (paper 003 §II-B).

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
class SceneSpec:
    """One retraction scene. ``seed`` drives the procedural textures (and nothing else)."""

    name: str
    task: str = "retraction"         # the gesture kind the scene is built for (GET /api/v1/scenes)
    description: str = ""
    seed: int = 0
    flap: FlapSpec
    flap_rgb: tuple[int, int, int] = (222, 160, 140)
    background_rgb: tuple[int, int, int] = (170, 60, 55)
    background_size: float = 0.20    # side of the square background (m)
    vessels: int = 14                # vessels drawn into the background texture
    fat: float = 0.25                # fraction of the background covered by yellow fat patches
    lighting: LightingSpec = LightingSpec()
    camera: CameraSpec = CameraSpec()
    psm: PSMPlacement = PSMPlacement()
    ecm_rcm_distance: float = 0.06   # ECM RCM above the camera along −optical axis (m)

    def T_world_cam(self) -> np.ndarray:
        return self.camera.T_world_cam()

    def to_dict(self) -> dict:
        return _to_jsonable(asdict(self))

    @classmethod
    def from_dict(cls, d: dict) -> "SceneSpec":
        if not isinstance(d, dict):
            raise ValueError("a scene must be a JSON object")
        d = dict(d)
        try:
            d["flap"] = _build(FlapSpec, d["flap"], "flap")
        except KeyError:
            raise ValueError("scene has no 'flap' section") from None
        for key, typ in (("lighting", LightingSpec), ("camera", CameraSpec), ("psm", PSMPlacement)):
            if key in d:
                d[key] = _build(typ, d[key], key)
        return _build(cls, d, "scene")


def _build(cls, d: dict, where: str):
    if not isinstance(d, dict):
        raise ValueError(f"{where} must be a JSON object")
    known = {f.name for f in fields(cls)}
    unknown = set(d) - known
    if unknown:
        raise ValueError(f"unknown field(s) in {where}: {sorted(unknown)}; known: {sorted(known)}")
    conv = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}
    try:
        return cls(**conv)
    except TypeError as e:
        raise ValueError(f"bad {where}: {e}") from None


def _to_jsonable(x):
    if isinstance(x, dict):
        return {k: _to_jsonable(v) for k, v in x.items()}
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


__all__ = ["SceneSpec", "FlapSpec", "LightingSpec", "CameraSpec", "PSMPlacement", "load_scene", "list_scenes",
           "save_scene", "sample_flap_scene", "SCENES_DIR", "PLACEMENTS", "replace"]
