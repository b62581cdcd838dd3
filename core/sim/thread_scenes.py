"""Thread-grasping scenes: a seeded sampler and the six scene files (paper 002's sutures).

:func:`sample_thread_scene` draws one scene from a seed (a pure function of it): the thread's
shape (curved, one or two self-crossings), length (110 or 190 mm), diameter (0.2–0.4 mm) and
colour; the tissue kind (the thread U-Net's kinds and frequencies, :mod:`core.sim.thread_images`),
its surface and texture seed; the endoscope's distance (the thread fits both images with a
16-px margin at 60–150 mm, as in the generator), tilt and roll; the lighting; the PSM's RCM
(so that every pose of Alg. 2's trial plan for the true thread is reachable within the joint
limits, and the tool at home stays clear of the thread in the image); the calibration error
model (:class:`~core.sim.scenes.CalibrationSpec` defaults: paper 002's E3). Seeds from
:data:`~core.sim.thread_images.HELD_OUT_SEED_START` on are held out, as in the generator.

The planar design curve comes from its curvature κ(s) like the generator's: smooth waves, a net
turn, and one Gaussian turn of ≈ 2π per wanted crossing — but wider (radius of curvature ≥
``R_MIN`` = 5 mm everywhere), since a chain of 2 mm links cannot lie in the generator's 2–4 mm
loops; the generator's crossing rules (:func:`core.sim.thread_images._acceptable`: ≥ 35°, ≥ 12 mm
from the ends and from each other, other parts ≥ 1.5 mm apart) apply, and no crossing lies within
``TIP_CLEAR`` = 32 mm of the cut tip (the grasp region, 20–30 mm from it, is a single strand).
Two such loops do not fit in a 110 mm thread with its grasp region clear, so two crossings are
drawn for 190 mm threads only (as in paper 002 Table III: the 110 mm sutures are curved or
intersected once).

``python -m core.sim.thread_scenes`` (re)writes the six scene files ``scenes/thread-*.json``.
"""

from __future__ import annotations

import sys
from dataclasses import replace

import numpy as np

from core.geometry.polyline import self_crossings
from core.geometry.se3 import inv_T, transform_points
from core.sim.scenes import (
    CalibrationSpec,
    CameraSpec,
    LightingSpec,
    PSMPlacement,
    SceneSpec,
    ThreadSpec,
    TissueSpec,
    save_scene,
)
from core.sim.thread_images import (
    _THREAD_COLOURS,
    DEPTH_RANGE,
    HELD_OUT_SEED_START,
    LENGTHS,
    N_CROSSINGS,
    SHAPES,
    _acceptable,
    _hsv_to_rgb,
    _tissue_kind,
)

R_MIN = 0.005              # m, smallest radius of curvature of a design curve
TIP_CLEAR = 0.032          # m, no crossing this near the cut tip
PATH_SLACK = 1.03          # design curve / thread length
PATH_STEP = 0.0005         # m, spacing of the stored design curve
MARGIN_PX = 16.0
GRASP_DISTANCE = 0.025     # m, tip → grasp point (paper 20–30 mm)

#: the six scene files: name → (shape, length m, tissue kind)
SCENE_FILES = {
    "thread-110-curved": ("curved", 0.11, "mucosa"),
    "thread-110-one-crossing": ("one_crossing", 0.11, "muscle"),
    "thread-110-curved-phantom": ("curved", 0.11, "phantom"),
    "thread-190-curved": ("curved", 0.19, "fat"),
    "thread-190-one-crossing": ("one_crossing", 0.19, "mucosa"),
    "thread-190-two-crossings": ("two_crossings", 0.19, "muscle"),
}


# --------------------------------------------------------------------------- design curve
def design_path(rng: np.random.Generator, length: float, n_loops: int, diameter: float) -> np.ndarray | None:
    """A planar curve (M×2, m, spacing ``PATH_STEP``, arc length ``PATH_SLACK·length``) with
    exactly ``n_loops`` acceptable self-crossings, or None when this draw fails the rules."""
    L = PATH_SLACK * length
    n = int(round(L / PATH_STEP)) + 1
    s = np.linspace(0.0, L, n)
    u = s / length
    kappa = np.zeros(n)
    amp = 1.0 / rng.uniform(0.012, 0.03)                       # the generator's waves (1/m)
    for f in rng.uniform(0.5, 3.5, size=3):
        kappa += rng.uniform(-1, 1) * amp * np.sin(2 * np.pi * f * u + rng.uniform(0, 2 * np.pi))
    kappa += rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 1.6) * np.pi / length
    if n_loops:
        turn = [rng.choice([-1.0, 1.0]) * 2 * np.pi * rng.uniform(1.0, 1.15) for _ in range(n_loops)]
        sig = [abs(t) * R_MIN / np.sqrt(2 * np.pi) * rng.uniform(1.15, 1.5) for t in turn]
        lo, hi = TIP_CLEAR + sig[0], length - 0.012 - sig[-1]
        if n_loops == 1:
            centres = [rng.uniform(lo, max(lo, hi))]
        else:
            gap = 2.2 * (sig[0] + sig[1]) * rng.uniform(1.0, 1.2)
            c0 = rng.uniform(lo, max(lo, hi - gap))
            centres = [c0, c0 + gap]
        for c, t, sg in zip(np.asarray(centres) / length, turn, sig):
            kappa += t / (sg * np.sqrt(2 * np.pi)) * np.exp(-0.5 * ((s - c * length) / sg) ** 2)
    if np.abs(kappa).max() > 1.0 / R_MIN:
        return None
    ds = s[1] - s[0]
    theta = rng.uniform(0, 2 * np.pi) + np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    d = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    xy = np.concatenate([[np.zeros(2)], np.cumsum(0.5 * (d[1:] + d[:-1]) * ds, axis=0)])
    coarse, sc = xy[::2], s[::2]
    cr = self_crossings(coarse)
    if len(cr) != n_loops or not _acceptable(coarse, sc, cr, min_gap=max(1.5e-3, 5 * diameter)):
        return None
    first = [min(sc[i] + ti * (sc[i + 1] - sc[i]), sc[j] + tj * (sc[j + 1] - sc[j])) for i, ti, j, tj in cr]
    if any(f < TIP_CLEAR for f in first) or any(
            sc[j] + tj * (sc[j + 1] - sc[j]) > length - 0.012 for i, ti, j, tj in cr):
        return None
    return xy


# ------------------------------------------------------------------------------ sampling
def _tissue(rng: np.random.Generator, kind: str, centre: np.ndarray, extent: float) -> TissueSpec:
    waves = []
    for _ in range(int(rng.integers(2, 5))):
        lam, ang = rng.uniform(0.02, 0.08), rng.uniform(0, np.pi)
        k = 2 * np.pi / lam
        waves.append((float(rng.uniform(0.2, 1.0) * 0.06 / k), float(k * np.cos(ang)), float(k * np.sin(ang)),
                      float(rng.uniform(0, 2 * np.pi))))
    bumps = []
    for _ in range(int(rng.integers(0, 3))):
        sg = rng.uniform(0.006, 0.015)
        bumps.append((float(rng.uniform(-1, 1) * 0.12 * sg), float(centre[0] + rng.normal(0, 0.02)),
                      float(centre[1] + rng.normal(0, 0.015)), float(sg)))
    return TissueSpec(kind=kind, texture_seed=int(rng.integers(2**31)), centre_xy=(float(centre[0]), float(centre[1])),
                      extent=(extent, extent), tilt=(float(rng.uniform(-0.15, 0.15)), float(rng.uniform(-0.15, 0.15))),
                      waves=tuple(waves), bumps=tuple(bumps))


def _fits(spec: SceneSpec) -> bool:
    """The thread at rest lies inside both images (16-px margin) at 60–150 mm depth."""
    from core.sim.render import camera_model
    from core.sim.thread_body import thread_rest_points

    P = transform_points(inv_T(spec.T_world_cam()), thread_rest_points(spec.thread, spec.tissue))
    if P[:, 2].min() < DEPTH_RANGE[0] or P[:, 2].max() > DEPTH_RANGE[1]:
        return False
    cam = camera_model(spec)
    for right in (False, True):
        uv = cam.project(P, right=right)
        if uv.min() < MARGIN_PX or uv[:, 0].max() > cam.width - MARGIN_PX or uv[:, 1].max() > cam.height - MARGIN_PX:
            return False
    return True


def _tool_clear(spec: SceneSpec, min_px: float = 25.0) -> bool:
    """The tool at home (its last 60 mm up the shaft from the tip) keeps ``min_px`` from the
    thread in the left image, and stays between the tissue and the camera."""
    from core.robots.psm import PSMKinematics
    from core.sim.render import camera_model
    from core.sim.thread_body import thread_rest_points

    T_wb = spec.psm.T_world_base()
    T_tip = T_wb @ PSMKinematics().fk(np.asarray(spec.psm.q_home, float))
    tip, up = T_tip[:3, 3], (T_wb[:3, 3] - T_tip[:3, 3]) / np.linalg.norm(T_wb[:3, 3] - T_tip[:3, 3])
    shaft = tip[None] + np.linspace(-0.01, 0.06, 40)[:, None] * up[None]
    T_cw = inv_T(spec.T_world_cam())
    S = transform_points(T_cw, shaft)
    if S[:, 2].min() < 0.02:
        return False
    cam = camera_model(spec)
    uv_s = cam.project(S)
    uv_t = cam.project(transform_points(T_cw, thread_rest_points(spec.thread, spec.tissue)))
    return float(np.linalg.norm(uv_s[:, None] - uv_t[None], axis=-1).min()) >= min_px


def trial_poses_reachable(spec: SceneSpec) -> bool:
    """Every pose of Alg. 2's plan (pre-grasp, all trials' waypoints) for the true resting thread,
    through the true hand-eye, is within the PSM's joint limits."""
    from core.planning.thread_grasp import grasp_pose, plan_trials
    from core.robots.psm import PSMKinematics
    from core.sim.thread_body import thread_rest_points

    T_cam_base = inv_T(spec.T_world_cam()) @ spec.psm.T_world_base()
    P = transform_points(inv_T(spec.T_world_cam()), thread_rest_points(spec.thread, spec.tissue))
    plan = plan_trials(grasp_pose(P, T_r_c=inv_T(T_cam_base)))
    kin = PSMKinematics()
    poses = [plan.T_r_pre] + [w.T_r_e for t in plan.trials for w in t.waypoints]
    for T in poses:
        try:
            if not kin.solve(T_tip_from_e(T)).within_limits:
                return False
        except ValueError:
            return False
    return True


def T_tip_from_e(T_r_e: np.ndarray) -> np.ndarray:
    """Paper 002's end-effector frame F_e (eY along the jaws, eZ the jaw's rotation axis, origin
    at the jaw pivot) as the PSM's tip frame (z along the jaws, x the jaw axis): [eZ, eX, eY]."""
    T = np.array(T_r_e, dtype=float)
    T[:3, :3] = T[:3, :3] @ np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    return T


def _psm(rng: np.random.Generator, grasp_xyz: np.ndarray) -> PSMPlacement:
    from core.robots.psm import PSMKinematics, tip_pose_from_direction

    az = rng.uniform(-np.pi, np.pi)
    rho, height = rng.uniform(0.07, 0.10), rng.uniform(0.10, 0.14)
    rcm = grasp_xyz + np.array([rho * np.cos(az), rho * np.sin(az), height])
    placement = PSMPlacement(rcm=tuple(float(v) for v in rcm), aim=tuple(float(v) for v in grasp_xyz))
    T_wb = placement.T_world_base()
    home_w = grasp_xyz + rng.uniform(0.03, 0.045) * (rcm - grasp_xyz) / np.linalg.norm(rcm - grasp_xyz)
    p_base = transform_points(inv_T(T_wb), home_w.reshape(1, 3))[0]
    q = PSMKinematics().ik(tip_pose_from_direction(p_base, roll=float(rng.uniform(-1.0, 1.0))))
    return replace(placement, q_home=tuple(float(v) for v in q), jaw_home=float(np.radians(rng.uniform(10, 30))))


def sample_thread_scene(seed: int, *, shape: str | None = None, length: float | None = None,
                        tissue: str | None = None, name: str | None = None) -> SceneSpec:
    """A thread-grasping scene drawn from ``seed`` (see module docstring); ``shape``, ``length``
    and ``tissue`` fix those draws (the rest still comes from the seed)."""
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if shape is not None and shape not in SHAPES:
        raise ValueError(f"shape must be one of {SHAPES}, got {shape!r}")
    if length is not None and length not in LENGTHS:
        raise ValueError(f"length must be one of {LENGTHS} m, got {length!r}")
    rng = np.random.default_rng([int(seed), 0x7457])
    u_shape, u_length = rng.random(), rng.random()
    length = float(length if length is not None else LENGTHS[int(u_length < 0.5)])
    if shape is None:
        shapes = SHAPES if length > 0.15 else SHAPES[:2]
        shape = shapes[min(int(u_shape * len(shapes)), len(shapes) - 1)]
    if shape == "two_crossings" and length < 0.15:
        raise ValueError("two crossings need the 190 mm thread (two ≥ 5 mm loops and a clear grasp region "
                         "do not fit in 110 mm)")
    kind = tissue or _tissue_kind(float(rng.random()), None)
    dia = float(rng.uniform(0.0002, 0.0004))
    h, s, v = _THREAD_COLOURS[int(rng.integers(len(_THREAD_COLOURS)))]
    rgb = tuple(int(c) for c in np.clip(np.rint(_hsv_to_rgb(h, s, v) * rng.uniform(0.8, 1.2) * 255), 0, 255))
    fov_x, fov_y = (640 - 2 * MARGIN_PX - 860 * 0.005 / DEPTH_RANGE[0]) / 860, (480 - 2 * MARGIN_PX) / 860
    for _ in range(5000):
        xy = design_path(rng, length, N_CROSSINGS[shape], dia)
        if xy is None:
            continue
        roll = rng.uniform(-np.pi, np.pi)
        Rr = np.array([[np.cos(roll), np.sin(roll)], [-np.sin(roll), np.cos(roll)]])
        q = xy[: int(round(length / PATH_STEP))] @ Rr.T          # the thread's part, in image-aligned axes
        ext = q.max(0) - q.min(0)
        z_need = 1.15 * max(ext[0] / fov_x, ext[1] / fov_y)
        if z_need > 0.138:
            continue
        depth = rng.uniform(max(0.068, z_need), 0.138)
        xy = xy - 0.5 * (xy[: len(q)].min(0) + xy[: len(q)].max(0))
        tis = _tissue(rng, kind, np.zeros(2), extent=float(1.3 * depth))
        from core.sim.thread_body import tissue_height, tissue_normal

        z0 = float(tissue_height(tis, 0.0, 0.0)[0])
        tilt = np.radians(rng.uniform(0, 10))
        tdir = rng.uniform(-np.pi, np.pi)
        view = tissue_normal(tis, 0.0, 0.0) + np.array([np.sin(tilt) * np.cos(tdir), np.sin(tilt) * np.sin(tdir), 0])
        view /= np.linalg.norm(view)
        target = np.array([0.0, 0.0, z0])
        camera = CameraSpec(eye=tuple(float(c) for c in target + depth * view), target=tuple(float(c) for c in target),
                            up=(float(-np.sin(roll)), float(np.cos(roll)), 0.0), fx=860.0)
        over = tuple(int(o) for o in rng.integers(0, 2, size=N_CROSSINGS[shape]))
        thread = ThreadSpec(length=length, diameter=dia, shape=shape, rgb=rgb, over=over,
                            path_xy=tuple((float(a), float(b)) for a, b in xy))
        lighting = LightingSpec(direction=tuple(float(c) for c in view + rng.uniform(-0.3, 0.3, 3) * [1, 1, 0]),
                                ambient=float(rng.uniform(0.45, 0.65)), diffuse=float(rng.uniform(0.35, 0.55)),
                                specular=float(rng.uniform(0.05, 0.3)), gain=float(rng.uniform(0.8, 1.2)),
                                vignette=float(rng.uniform(0.1, 0.45)),
                                tint=(1.0, float(rng.uniform(0.92, 1.02)), float(rng.uniform(0.85, 1.05))),
                                blur=float(rng.uniform(0.3, 0.7)), noise=float(rng.uniform(1.0, 4.0)))
        spec = SceneSpec(name=name or f"thread-random-{int(seed)}", task="thread-grasp",
                         description=f"randomised {shape.replace('_', ' ')} thread, {length * 1e3:.0f} mm, on {kind}",
                         seed=int(rng.integers(2**31)), thread=thread, tissue=tis, lighting=lighting, camera=camera,
                         psm=PSMPlacement(), calibration=CalibrationSpec())
        if not _fits(spec):
            continue
        from core.sim.calibration import true_grasp_point_cam

        g_w = transform_points(spec.T_world_cam(), true_grasp_point_cam(spec, GRASP_DISTANCE).reshape(1, 3))[0]
        g_surface = np.array([g_w[0], g_w[1], float(tissue_height(tis, g_w[0], g_w[1])[0])])
        for _ in range(60):
            cand = replace(spec, psm=_psm(rng, g_surface))
            if _tool_clear(cand) and trial_poses_reachable(cand):
                return cand
    raise RuntimeError(f"could not lay out a thread scene for seed {seed}")  # pragma: no cover


def write_scene_files(directory=None) -> list[str]:
    """(Re)write the six scene files of :data:`SCENE_FILES` (seeds 500 000 + k, fixed draws)."""
    out = []
    for k, (name, (shape, length, kind)) in enumerate(SCENE_FILES.items()):
        spec = sample_thread_scene(500_000 + k, shape=shape, length=length, tissue=kind, name=name)
        spec = replace(spec, description=f"{shape.replace('_', ' ')} thread, {length * 1e3:.0f} mm, "
                                         f"{spec.thread.diameter * 1e3:.2f} mm thick, on {kind} (paper 002 Table III "
                                         f"shapes); grasp {GRASP_DISTANCE * 1e3:.0f} mm from the cut tip")
        out.append(str(save_scene(spec, directory)))
    return out


__all__ = ["sample_thread_scene", "design_path", "write_scene_files", "trial_poses_reachable", "T_tip_from_e",
           "SCENE_FILES", "R_MIN", "TIP_CLEAR", "GRASP_DISTANCE", "HELD_OUT_SEED_START"]

if __name__ == "__main__":   # pragma: no cover
    for p in write_scene_files(sys.argv[1] if len(sys.argv) > 1 else None):
        print(p)
