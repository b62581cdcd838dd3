"""The stereo endoscope: renders a scene or a world snapshot into a :class:`StereoFrame`.

``StereoRenderer(spec)`` owns its own pybullet DIRECT client, in which every
:class:`~core.sim.bodies.BodyVisual` of the scene is one visual-only body (no collision, no
mass). ``render(state)`` moves those bodies to ``state.link_poses`` and renders the left and the
right camera: 640×480, f = 863 px (860 in the thread scenes), baseline 5 mm (paper 003), left/right
RGB, ground-truth z-depth (m) and segmentation (``frame.labels``: none, background, flap, tool,
ecm, thread). :meth:`StereoRenderer.render_labelled` adds the right image's segmentation and,
per pixel, which body (visual key) is seen — e.g. which thread link.

Camera models: the images are rendered with the scene's true camera (:func:`camera_model`);
the frame carries the model the perception is given (:func:`perceived_camera_model`), which
differs from the true one by the scene's stereo calibration error (``spec.calibration``, drawn
for the trial; the retraction scenes have none, so there both are the same).

Threading rule: a pybullet client (and the EGL context behind it) belongs to one thread. The
renderer connects lazily, on its first ``render``, in the calling thread, and refuses calls from
any other thread afterwards. Physics runs in :class:`~core.sim.world.World`'s own client; a
renderer on another thread is fed ``world.snapshot()`` — pure data — and mirrors the poses.

Backends: the EGL renderer plugin when it loads (``pkgutil.get_loader('eglRenderer')``), the
tiny software renderer otherwise; ``ASSENT_RENDERER=tiny|egl|auto`` overrides, ``backend``
records which one was used. The EGL plugin cannot draw meshes given as vertex lists, so meshes
are written as OBJ files (and textures as PNG files) into a private temporary directory that is
removed with the renderer.

Endoscope lighting is partly the renderer's (light direction, ambient/diffuse/specular) and
partly applied to the image, the same for both eyes: a gain, a colour tint and a vignette
(brightness falls by ``vignette`` toward the image corners as cos⁴-like falloff of a scope
light), then mild sensor noise (σ = 1.5 grey levels, seeded by scene seed and frame time, so a
scene + seed + time renders bit for bit the same; the thread scenes add an optics blur and
their own noise level, ``lighting.blur`` and ``lighting.noise``).
"""

from __future__ import annotations

import contextlib
import os
import pkgutil
import shutil
import sys
import tempfile
import threading
import weakref
from dataclasses import dataclass

import cv2
import numpy as np
import pybullet as pb

from core.geometry.camera import StereoCameraModel, StereoFrame
from core.geometry.se3 import quat_wxyz_from_R, quat_wxyz_to_xyzw
from core.sim.bodies import LABEL_IDS, PSM_BODIES, BodyVisual, WorldState, all_visuals, rest_state
from core.sim.scenes import SceneSpec

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
_HIDDEN = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, -10.0], [0, 0, 0, 1.0]])   # far below the scene
#: the display noise field is this many pixels larger than the image each way (random windows)
DISPLAY_NOISE_PAD = 64


def camera_model(spec: SceneSpec) -> StereoCameraModel:
    """The true camera (what the renderer images with)."""
    c = spec.camera
    return StereoCameraModel(width=c.width, height=c.height, fx=c.fx, fy=c.fx, cx=(c.width - 1) / 2.0,
                             cy=(c.height - 1) / 2.0, baseline=c.baseline)


def perceived_camera_model(spec: SceneSpec) -> StereoCameraModel:
    """The camera model the perception is given: the true one with the trial's stereo
    calibration error (:func:`core.sim.calibration.draw_calibration_error`), or the true one."""
    if spec.calibration is None:
        return camera_model(spec)
    from core.sim.calibration import draw_calibration_error

    return draw_calibration_error(spec).perceived_camera(camera_model(spec))


def _silenced(fn):
    """Run fn() with the C-level stdout silenced (the EGL plugin prints its GL strings)."""
    try:
        sys.stdout.flush()
        fd = os.dup(1)
    except (OSError, ValueError, AttributeError):
        return fn()
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            try:
                return fn()
            finally:
                os.dup2(fd, 1)
    finally:
        os.close(fd)


def _write_obj(path: str, v: BodyVisual) -> None:
    lines = [f"v {a:.7f} {b:.7f} {c:.7f}" for a, b, c in v.vertices]
    uvs = v.uvs if v.uvs is not None else np.zeros((len(v.vertices), 2))
    lines += [f"vt {a:.6f} {b:.6f}" for a, b in uvs]
    if v.normals is not None:
        lines += [f"vn {a:.6f} {b:.6f} {c:.6f}" for a, b, c in v.normals]
        lines += [f"f {a+1}/{a+1}/{a+1} {b+1}/{b+1}/{b+1} {c+1}/{c+1}/{c+1}" for a, b, c in v.faces]
    else:
        lines += [f"f {a+1}/{a+1} {b+1}/{b+1} {c+1}/{c+1}" for a, b, c in v.faces]
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


class StereoRenderer:
    """Stereo endoscope renderer of one scene (see module docstring)."""

    def __init__(self, spec: SceneSpec, *, visuals: list[BodyVisual] | None = None, backend: str | None = None):
        if not isinstance(spec, SceneSpec):
            raise ValueError("StereoRenderer needs a SceneSpec (use core.sim.scenes.load_scene)")
        backend = (backend or os.environ.get("ASSENT_RENDERER", "auto")).lower()
        if backend not in ("auto", "egl", "tiny"):
            raise ValueError(f"renderer backend must be auto, egl or tiny, got {backend!r}")
        self.spec = spec
        self.camera = camera_model(spec)
        self.perceived_camera = perceived_camera_model(spec)
        self._visuals = list(visuals) if visuals is not None else all_visuals(spec)
        self._want = backend
        self.backend: str | None = None      # "egl" or "tiny", known after the first render
        self._client: int | None = None
        self._thread: int | None = None
        self._uids: dict[str, int] = {}
        self._label_of_uid: dict[int, int] = {}
        self._exposure: np.ndarray | None = None
        self._display_noise: np.ndarray | None = None
        self._lut: np.ndarray | None = None
        self._tmp = tempfile.mkdtemp(prefix="assent-render-")
        self._finalizer = weakref.finalize(self, StereoRenderer._cleanup, [None], self._tmp)

    # ------------------------------------------------------------------ lifecycle
    @staticmethod
    def _cleanup(client_box, tmp):
        if client_box[0] is not None:
            with contextlib.suppress(pb.error):
                _silenced(lambda: pb.disconnect(physicsClientId=client_box[0]))
        shutil.rmtree(tmp, ignore_errors=True)

    def close(self) -> None:
        self._finalizer()

    def set_scene(self, spec: SceneSpec, visuals: list[BodyVisual] | None = None) -> None:
        """Switch this renderer to another scene (its client is rebuilt on the next render: the
        EGL plugin keeps textures by id across ``resetSimulation``, so a client is never reused)."""
        if not isinstance(spec, SceneSpec):
            raise ValueError("set_scene needs a SceneSpec")
        if self._client is not None and threading.get_ident() != self._thread:
            raise RuntimeError("StereoRenderer.set_scene called from a thread other than its own")
        self._finalizer()
        self.spec = spec
        self.camera = camera_model(spec)
        self.perceived_camera = perceived_camera_model(spec)
        self._visuals = list(visuals) if visuals is not None else all_visuals(spec)
        self._exposure = None
        self._display_noise = None
        self._lut = None
        self._client = None
        self._uids.clear()
        self._label_of_uid.clear()
        self._tmp = tempfile.mkdtemp(prefix="assent-render-")
        self._finalizer = weakref.finalize(self, StereoRenderer._cleanup, [None], self._tmp)

    def _connect(self) -> None:
        c = pb.connect(pb.DIRECT)
        self._client = c
        self._rendered = False
        self._finalizer.detach()
        self._finalizer = weakref.finalize(self, StereoRenderer._cleanup, [c], self._tmp)
        self._thread = threading.get_ident()
        self.backend = "tiny"
        if self._want in ("auto", "egl"):
            loader = pkgutil.get_loader("eglRenderer")
            plugin = -1
            if loader is not None:
                plugin = _silenced(lambda: pb.loadPlugin(loader.get_filename(), "_eglRendererPlugin",
                                                         physicsClientId=c))
            if plugin >= 0:
                self.backend = "egl"
            elif self._want == "egl":
                raise RuntimeError("the EGL renderer plugin did not load")
        self._build_bodies()

    def _build_bodies(self) -> None:
        c = self._client
        textures: dict[int, int] = {}
        objs: dict[tuple[int, int], str] = {}      # meshes sharing their arrays (the thread's links) share a file
        for k, v in enumerate(self._visuals):
            if v.label == "ecm":
                continue                       # the camera sits inside the scope: never in view
            pos, quat = v.T_link_shape[:3, 3], quat_wxyz_to_xyzw(quat_wxyz_from_R(v.T_link_shape[:3, :3]))
            kw = dict(rgbaColor=list(v.rgba), visualFramePosition=list(pos), visualFrameOrientation=list(quat),
                      physicsClientId=c)
            if v.kind == "box":
                vs = pb.createVisualShape(pb.GEOM_BOX, halfExtents=list(v.half_extents), **kw)
            elif v.kind == "cylinder":
                vs = pb.createVisualShape(pb.GEOM_CYLINDER, radius=v.radius, length=v.length, **kw)
            elif v.kind == "mesh":
                path = objs.get((id(v.vertices), id(v.faces)))
                if path is None:
                    path = objs[(id(v.vertices), id(v.faces))] = os.path.join(self._tmp, f"mesh{k}.obj")
                    _write_obj(path, v)
                vs = pb.createVisualShape(pb.GEOM_MESH, fileName=path, **kw)
            else:
                raise ValueError(f"unknown visual kind {v.kind!r} for {v.key}")
            uid = pb.createMultiBody(baseMass=0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=vs,
                                     physicsClientId=c)
            if v.texture is not None:
                tid = textures.get(id(v.texture))
                if tid is None:
                    png = os.path.join(self._tmp, f"tex{len(textures)}.png")
                    cv2.imwrite(png, np.ascontiguousarray(v.texture[..., ::-1]), [cv2.IMWRITE_PNG_COMPRESSION, 0])
                    tid = textures[id(v.texture)] = pb.loadTexture(png, physicsClientId=c)
                pb.changeVisualShape(uid, -1, textureUniqueId=tid, rgbaColor=[1, 1, 1, 1], physicsClientId=c)
            self._uids[v.key] = uid
            self._label_of_uid[uid] = LABEL_IDS[v.label]

    # ------------------------------------------------------------------ rendering
    def render(self, state: WorldState | None = None) -> StereoFrame:
        """Render ``state`` (default: the scene at rest) from the state's true camera pose."""
        return self._render(state, right_labels=False)[0]

    def render_left(self, state: WorldState | None = None) -> StereoFrame:
        """Only the left image of ``state`` (no right image, depth or segmentation): the live view
        while a step moves, at half the cost of :meth:`render` or less."""
        if state is None:
            state = rest_state(self.spec)
        self._render(state, right_labels=False, pose_only=True)
        T_wc = np.asarray(state.T_world_cam, dtype=float)
        one = lambda: self._render_one(T_wc, with_depth=False)[0]  # noqa: E731
        left = one() if self._rendered else _silenced(one)  # the EGL plugin prints its GL vendor on first use
        self._rendered = True
        left = self._expose(left, state.t, 0, display=True)
        return StereoFrame(left=left, right=None, camera=self.perceived_camera, T_world_cam=T_wc.copy(),
                           t=float(state.t))

    def render_labelled(self, state: WorldState | None = None) -> "LabelledFrame":
        """:meth:`render` plus the right image's segmentation and, in both images, which body is
        seen at each pixel (an index into ``keys``, −1 for none) — ground truth only."""
        frame, extra = self._render(state, right_labels=True)
        return LabelledFrame(frame=frame, segmentation_right=extra[0], body_left=extra[1], body_right=extra[2],
                             keys=tuple(self._uids))

    def _render(self, state: WorldState | None, right_labels: bool, pose_only: bool = False):
        if self._client is None:
            self._connect()
        elif threading.get_ident() != self._thread:
            raise RuntimeError("StereoRenderer used from a thread other than the one that first rendered with it; "
                               "create one renderer per rendering thread and pass it world.snapshot()")
        if state is None:
            state = rest_state(self.spec)
        c = self._client
        missing = [k for k in self._uids if k not in state.link_poses
                   and k.split("/")[0] not in ("background", *PSM_BODIES.values())]
        if missing:
            raise ValueError(f"world state lacks poses for {missing[:4]}…; was it made from another scene?")
        for key, uid in self._uids.items():
            T = state.link_poses.get(key)
            if T is None:                     # no pose for the tool: it is not in this picture
                T = _HIDDEN if key.split("/")[0] in PSM_BODIES.values() else np.eye(4)
            pb.resetBasePositionAndOrientation(uid, list(T[:3, 3]), list(quat_wxyz_to_xyzw(quat_wxyz_from_R(T[:3, :3]))),
                                               physicsClientId=c)
        if pose_only:                         # the bodies are placed; the caller renders
            return None
        T_wc = np.asarray(state.T_world_cam, dtype=float)
        T_right = T_wc.copy()
        T_right[:3, 3] += T_wc[:3, 0] * self.camera.baseline
        if self._rendered:
            left, depth, seg, uid_l = self._render_one(T_wc, with_depth=True)
            right, _, seg_r, uid_r = self._render_one(T_right, with_depth=False, with_seg=right_labels)
        else:                                  # the EGL plugin prints its GL vendor on first use
            left, depth, seg, uid_l = _silenced(lambda: self._render_one(T_wc, with_depth=True))
            right, _, seg_r, uid_r = _silenced(lambda: self._render_one(T_right, with_depth=False,
                                                                        with_seg=right_labels))
            self._rendered = True
        left, right = self._expose(left, state.t, 0), self._expose(right, state.t, 1)
        labels = {k: v for k, v in LABEL_IDS.items()}
        frame = StereoFrame(left=left, right=right, camera=self.perceived_camera, T_world_cam=T_wc.copy(),
                            t=float(state.t), depth=depth, segmentation=seg, labels=labels)
        if not right_labels:
            return frame, None
        index = {uid: i for i, uid in enumerate(self._uids.values())}
        lut = np.full(max(index, default=0) + 2, -1, dtype=np.int32)
        for uid, i in index.items():
            lut[uid] = i
        body_l, body_r = (lut[np.clip(u, -1, len(lut) - 2)] for u in (uid_l, uid_r))
        return frame, (seg_r, body_l, body_r)

    def _render_one(self, T_world_cam: np.ndarray, with_depth: bool, with_seg: bool = False):
        cam, cs = self.camera, self.spec.camera
        view = np.linalg.inv(T_world_cam @ _GL_FROM_CV)
        fov = float(np.degrees(2 * np.arctan(cam.height / 2 / cam.fy)))
        proj = pb.computeProjectionMatrixFOV(fov, cam.width / cam.height, cs.near, cs.far)
        L = self.spec.lighting
        flags = 0 if (with_depth or with_seg) else pb.ER_NO_SEGMENTATION_MASK
        renderer = pb.ER_BULLET_HARDWARE_OPENGL if self.backend == "egl" else pb.ER_TINY_RENDERER
        _, _, rgba, zbuf, seg = pb.getCameraImage(
            cam.width, cam.height, viewMatrix=view.T.reshape(-1).tolist(), projectionMatrix=proj,
            lightDirection=list(L.direction), lightColor=[1, 1, 1], lightAmbientCoeff=L.ambient,
            lightDiffuseCoeff=L.diffuse, lightSpecularCoeff=L.specular, shadow=0, flags=flags, renderer=renderer,
            physicsClientId=self._client)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(cam.height, cam.width, 4)[..., :3]
        if not (with_depth or with_seg):
            return rgb, None, None, None
        seg_uid = np.asarray(seg, dtype=np.int64).reshape(cam.height, cam.width)
        if self._lut is None:
            self._lut = np.zeros(max(self._label_of_uid, default=0) + 2, dtype=np.int32)
            for uid, lab in self._label_of_uid.items():
                self._lut[uid] = lab
        lut = self._lut
        segm = lut[np.clip(seg_uid, -1, len(lut) - 2)]          # −1 (nothing) → lut[−1] = 0
        if not with_depth:
            return rgb, None, segm, seg_uid
        zb = np.asarray(zbuf, dtype=np.float64).reshape(cam.height, cam.width)
        near, far = cs.near, cs.far
        depth = far * near / (far - (far - near) * zb)
        depth = np.where(segm > 0, depth, np.inf)
        return rgb, depth, segm, seg_uid

    def _expose(self, rgb: np.ndarray, t: float, eye: int, display: bool = False) -> np.ndarray:
        """The endoscope's exposure: vignette, tint and gain, blur, then sensor noise — fresh for
        every image perception may see; for a ``display`` image (the live view while a step moves,
        which nothing perceives) a window at a random offset of a fixed field of the same noise,
        a tenth of the cost (the noise was 14 of the live frame's 67 ms)."""
        if self._exposure is None:
            L = self.spec.lighting
            h, w = rgb.shape[:2]
            yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
            r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
            self._exposure = ((1.0 - L.vignette * r2)[..., None] * np.asarray(L.tint, np.float32) * L.gain
                              ).astype(np.float32)
        L = self.spec.lighting
        noise_rng = np.random.default_rng([self.spec.seed & 0x7FFFFFFF, int(round(t * 1e4)), eye])
        out = rgb.astype(np.float32)
        out *= self._exposure
        if L.blur > 0:
            out = cv2.GaussianBlur(out, (0, 0), L.blur)
        if display:
            h, w = rgb.shape[:2]
            if self._display_noise is None:
                field = np.random.default_rng([self.spec.seed & 0x7FFFFFFF, 0x11FE])
                self._display_noise = field.standard_normal((h + DISPLAY_NOISE_PAD, w + DISPLAY_NOISE_PAD, 3),
                                                            dtype=np.float32) * np.float32(L.noise)
            dy, dx = noise_rng.integers(0, DISPLAY_NOISE_PAD + 1, size=2)
            out += self._display_noise[dy:dy + h, dx:dx + w]
        else:
            out += noise_rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(L.noise)
        np.rint(out, out=out)
        np.clip(out, 0, 255, out=out)
        return out.astype(np.uint8)


@dataclass(frozen=True)
class LabelledFrame:
    """A rendered frame with the ground truth of both images (see ``render_labelled``)."""

    frame: StereoFrame
    segmentation_right: np.ndarray     # H×W label ids of the right image (frame.labels)
    body_left: np.ndarray              # H×W index into ``keys`` of the body seen, −1 for none
    body_right: np.ndarray
    keys: tuple[str, ...]              # visual keys ("thread/link3", …)


def render_scene(spec: SceneSpec, backend: str | None = None) -> StereoFrame:
    """One-shot convenience: the scene at rest."""
    r = StereoRenderer(spec, backend=backend)
    try:
        return r.render()
    finally:
        r.close()
