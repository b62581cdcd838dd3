"""The viser 3D view: PSM, ECM, tissue, background, the endoscope frustum with the live left image,
and the plan (CT, CB, GP, approach point, direction arrow, final position).

viser (pinned 1.1.1) listens on 127.0.0.1 only, on an internal port; the console serves its
client and proxies its websocket (``server.routers.viser_proxy``). Scene nodes are created once
per session from ``world.visuals()`` and then only moved, from ``supervisor.world_state()``, by an
updater thread at ~20 Hz (never the control thread). Images go to the client as JPEG. The share
button (it needs the internet) is hidden. Each session is recorded with
``server.get_scene_serializer()`` and stored with the session for replay
(``/viser/?playbackPath=…``).
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from core.geometry.se3 import quat_wxyz_from_R

if TYPE_CHECKING:
    from .live import LiveSession

log = logging.getLogger(__name__)

PLAN_COLORS = {"CT": (255, 196, 0), "CB": (60, 200, 120), "GP": (255, 80, 80),
               "approach": (90, 170, 255), "final": (230, 120, 255)}


def _rgb(rgba: Any) -> tuple[int, int, int]:
    c = np.asarray(rgba, dtype=float).reshape(-1)[:3]
    if c.max() <= 1.0:
        c = c * 255
    return tuple(int(round(x)) for x in np.clip(c, 0, 255))


def _wxyz_pos(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    T = np.asarray(T, dtype=float)
    return quat_wxyz_from_R(T[:3, :3]), T[:3, 3].copy()


class View3D:
    """One ViserServer for the console; :meth:`attach` shows (and records) a live session."""

    def __init__(self, *, rate_hz: float = 20.0, image_width: int = 320):
        import viser

        self.server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        self.server.gui.configure_theme(show_share_button=False, dark_mode=True, show_logo=False,
                                        brand_color=(56, 189, 248))
        with contextlib.suppress(AttributeError):
            self.server.gui.main_panel.minimize()  # the console's own panels carry the controls
        self.server.scene.set_up_direction("+z")
        self.rate_hz, self.image_width = rate_hz, image_width
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._nodes: dict[str, Any] = {}
        self._lock = threading.Lock()
        self.updates = 0

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    # ------------------------------------------------------------ sessions
    def attach(self, live: "LiveSession") -> None:
        """Show ``live`` (called on its control thread before the first tick) and record it."""
        self.detach()
        sup = live.supervisor
        stop = threading.Event()
        with self._lock:
            self.server.scene.reset()
            self._nodes = {}
            self._plan_digest = None
            self._frame_id = None
            self._state = None
            serializer = self.server.get_scene_serializer()
            self._build_bodies(sup)
            self._aim(sup)
            thread = threading.Thread(target=self._run, args=(sup, serializer, stop), name="view3d", daemon=True)
            self._stop, self._thread = stop, thread
            thread.start()

        def finish(_live) -> bytes | None:  # end hook (control thread): stop this updater, return the recording
            stop.set()
            thread.join(timeout=5)
            try:
                return serializer.serialize()
            except Exception:
                log.exception("viser recording failed")
                return None

        live.add_end_hook(finish)
        if hasattr(live, "add_checkpoint_hook"):  # crash safety: the recording so far, every few seconds
            live.add_checkpoint_hook(lambda _live: self._checkpoint(serializer), self.checkpoint_period_s)

    #: seconds between checkpoints of the live session's recording (crash recovery)
    checkpoint_period_s = 10.0

    def _checkpoint(self, serializer) -> bytes:
        """The recording so far, without ending it: a copy of the serializer's messages serialised
        on its own (viser's ``serialize()`` may only be called once, at the end)."""
        handler = serializer._handler
        with self._lock, handler._record_lock:
            snap = type(serializer)(handler, serializer._filter)
            snap._time = serializer._time
            snap._messages = list(serializer._messages)
            snap._binary_buffers = list(serializer._binary_buffers)
            handler._record_handles.append(snap)
        return snap.serialize()

    def detach(self) -> None:
        self._stop.set()
        t = self._thread
        if t is not None and t is not threading.current_thread():
            t.join(timeout=5)
        self._thread = None

    def close(self) -> None:
        self.detach()
        self.server.stop()

    # ------------------------------------------------------------ scene
    def _build_bodies(self, sup: Any) -> None:
        """One node per ``BodyVisual`` (``/world/<body>/<link>`` at the link's pose), its shape at
        ``T_link_shape`` inside; textured meshes keep their texture."""
        scene = self.server.scene
        world = getattr(sup, "world", None)
        visuals = list(world.visuals()) if world is not None and hasattr(world, "visuals") else []
        for v in visuals:
            name = "/world/" + "/".join("".join(c if c.isalnum() or c in "-_" else "_" for c in part)
                                        for part in v.key.split("/"))
            rgba = np.asarray(v.rgba, dtype=float).reshape(-1)
            color = _rgb(rgba)
            opacity = float(rgba[3]) if rgba.size == 4 and rgba[3] < 1 else None
            frame = scene.add_frame(name, show_axes=False)
            wxyz, pos = _wxyz_pos(v.T_link_shape)
            shape = f"{name}/shape"
            if v.kind == "box" and v.half_extents is not None:
                scene.add_box(shape, color=color, dimensions=tuple(2.0 * float(x) for x in v.half_extents),
                              opacity=opacity, wxyz=wxyz, position=pos)
            elif v.kind == "cylinder" and v.radius is not None:
                scene.add_cylinder(shape, radius=float(v.radius), height=float(v.length), color=color,
                                   opacity=opacity, wxyz=wxyz, position=pos)
            elif v.kind == "mesh" and v.vertices is not None:
                self._add_mesh(shape, v, color, opacity, wxyz, pos)
            else:
                continue
            self._nodes[v.key] = frame
        self._frustum = None
        self._plan_root = scene.add_frame("/plan", show_axes=False, visible=False)

    def _aim(self, sup: Any) -> None:
        """Point the viewers at where the endoscope looks, from above and to the side of it."""
        T = np.asarray(getattr(sup.world_state(), "T_world_cam", np.eye(4)), dtype=float)
        p, z = T[:3, 3], T[:3, 2]
        s = -p[2] / z[2] if abs(z[2]) > 1e-6 else 0.1
        target = p + s * z if s > 0 else p + 0.1 * z
        eye = target + np.array([0.11, -0.17, 0.13])
        self.server.initial_camera.look_at = tuple(target)
        self.server.initial_camera.position = tuple(eye)
        for client in self.server.get_clients().values():
            client.camera.look_at, client.camera.position = target, eye

    def _add_mesh(self, name: str, v: Any, color, opacity, wxyz, pos) -> None:
        scene = self.server.scene
        V, F = np.asarray(v.vertices, np.float32), np.asarray(v.faces, np.uint32)
        if v.texture is not None and v.uvs is not None:
            import trimesh
            from PIL import Image

            tex = np.asarray(v.texture, np.uint8)
            if max(tex.shape[:2]) > 256:  # keep what goes to the browser small
                import cv2

                tex = cv2.resize(tex, (256, 256), interpolation=cv2.INTER_AREA)
            mesh = trimesh.Trimesh(vertices=V, faces=F, process=False,
                                   visual=trimesh.visual.TextureVisuals(uv=np.asarray(v.uvs, float),
                                                                        image=Image.fromarray(tex)))
            scene.add_mesh_trimesh(name, mesh, wxyz=wxyz, position=pos)
        else:
            scene.add_mesh_simple(name, vertices=V, faces=F, color=color, opacity=opacity, wxyz=wxyz,
                                  position=pos, side="double")

    def _update(self, sup: Any) -> None:
        state = sup.world_state()
        poses = getattr(state, "link_poses", {})
        if state is not self._state:
            self._state = state
            for key, frame in self._nodes.items():
                T = poses.get(key)
                if T is not None:
                    frame.wxyz, frame.position = _wxyz_pos(T)
        frame_ = sup.latest_frame()
        if frame_ is not None and id(frame_) != self._frame_id:
            self._frame_id = id(frame_)
            self._show_frame(frame_)
        plan = getattr(sup.snapshot(), "plan", None)
        digest = plan.get("digest") if isinstance(plan, dict) else None
        if digest != self._plan_digest:
            self._plan_digest = digest
            self._show_plan(plan, frame_)

    def _show_frame(self, frame: Any) -> None:
        import cv2

        cam = frame.camera
        img = np.asarray(frame.left)
        h = int(round(img.shape[0] * self.image_width / img.shape[1]))
        small = cv2.resize(img, (self.image_width, h), interpolation=cv2.INTER_AREA)
        wxyz, pos = _wxyz_pos(frame.T_world_cam)
        if self._frustum is None:
            fov = 2.0 * math.atan(cam.height / (2.0 * cam.fy))
            self._frustum = self.server.scene.add_camera_frustum(
                "/endoscope", fov=fov, aspect=cam.width / cam.height, scale=0.03, color=(120, 180, 255),
                image=small, format="jpeg", jpeg_quality=80, wxyz=wxyz, position=pos, thickness=0.0008)
        else:
            self._frustum.image = small
            self._frustum.wxyz, self._frustum.position = wxyz, pos

    def _show_plan(self, plan: dict | None, frame: Any) -> None:
        scene = self.server.scene
        if not plan or frame is None:
            self._plan_root.visible = False
            return
        wxyz, pos = _wxyz_pos(frame.T_world_cam)  # plan points are in the left camera frame
        self._plan_root.wxyz, self._plan_root.position = wxyz, pos
        pts = {"CT": plan.get("p_CT_cam_m"), "CB": plan.get("p_CB_cam_m"), "GP": plan.get("p_GP_cam_m")}
        for k, T_key in (("approach", "T_cam_approach"), ("final", "T_cam_final")):
            T = plan.get(T_key)
            if T is not None:
                pts[k] = np.asarray(T, dtype=float)[:3, 3]
        for k, p in pts.items():
            if p is None:
                continue
            scene.add_icosphere(f"/plan/{k}", radius=0.0015, color=PLAN_COLORS[k], position=np.asarray(p, float))
            scene.add_label(f"/plan/{k}/label", k, position=(0.0, 0.0, -0.003))
        if "approach" in pts and "final" in pts:
            contact = plan.get("T_cam_contact")
            start = np.asarray(contact, float)[:3, 3] if contact is not None else pts["approach"]
            path = np.array([[pts["approach"], start], [start, pts["final"]]], dtype=np.float32)
            scene.add_line_segments("/plan/path", points=path, colors=(90, 170, 255), thickness=0.0006)
            scene.add_arrows("/plan/direction", points=np.array([[start, pts["final"]]], np.float32),
                             colors=(230, 120, 255), shaft_radius=0.0007, head_radius=0.0018, head_length=0.004)
        self._plan_root.visible = True

    def _run(self, sup: Any, serializer, stop: threading.Event) -> None:
        period = 1.0 / self.rate_hz
        last = time.perf_counter()
        while not stop.is_set():
            t0 = time.perf_counter()
            try:
                with self._lock:
                    self._update(sup)
                    now = time.perf_counter()
                    serializer.insert_sleep(now - last)
                    last = now
                self.updates += 1
            except Exception:
                log.exception("3D view update failed")
            stop.wait(max(0.0, period - (time.perf_counter() - t0)))
