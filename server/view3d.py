"""The viser 3D view: the rig's bodies, the endoscope frustum with the live left image, and the
plan's 3D primitives (points, polylines, arrows, frames of its view, mapped from the left camera
frame to the world with ``T_world_cam``; primitives with pixels only stay on the image). When the
gesture asks for a click, a click in the 3D view becomes one: viser's click ray meets the scene's
measured depth (SGBM disparity of the latest frame, Z = f·b/d; its ground-truth depth where the
disparity has no match) and the hit is projected into the left image.

viser (pinned 1.1.1) listens on 127.0.0.1 only, on an internal port; the console serves its
client and proxies its websocket (``server.routers.viser_proxy``). Scene nodes are created once
per session from ``rig.visuals()`` and then only moved, from ``supervisor.world_state()``, by an
updater thread at ~30 Hz (never the control thread); a plan's nodes are created once per plan
and hidden when there is no plan. Images go to the client as JPEG. The share
button (it needs the internet) is hidden. Each session is recorded with
``server.get_scene_serializer()`` and stored with the session for replay
(``/viser/?playbackPath=…``); a ``replay_started`` event gives the recording's time 0 on the
session's clock (the review page's timeline ↔ replay clock).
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

def _node_name(id_: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in str(id_)) or "_"


def plan_nodes(view: dict) -> list[dict]:
    """The 3D view's nodes of a plan view (``PlanView.to_json()``), in the left camera frame (m):
    ``sphere`` (a point), ``segments`` (a polyline: N×2×3), ``arrow`` (start, end), ``frame`` (4×4).
    Primitives given in pixels only, and masks, have no place in 3D and are left out."""
    nodes = []
    for p in (view or {}).get("primitives", []):
        t, xyz = p.get("type"), p.get("xyz_cam")
        base = {"id": _node_name(p.get("id")), "label": p.get("label", ""),
                "color": tuple(int(c) for c in (p.get("color") or (255, 255, 255))[:3])}
        if t == "point" and xyz is not None:
            nodes.append({**base, "kind": "sphere", "position": np.asarray(xyz, float)})
        elif t == "polyline" and xyz is not None:
            P = np.asarray(xyz, float)
            pairs = [(P[i], P[i + 1]) for i in range(len(P) - 1)] + ([(P[-1], P[0])] if p.get("closed") else [])
            nodes.append({**base, "kind": "segments", "points": np.asarray(pairs, np.float32)})
        elif t == "arrow" and xyz is not None:
            nodes.append({**base, "kind": "arrow", "points": np.asarray(xyz, np.float32).reshape(1, 2, 3)})
        elif t == "frame":
            nodes.append({**base, "kind": "frame", "T": np.asarray(p["T_cam"], float),
                          "size": float(p.get("size_m", 0.005))})
    return nodes


def click_pixel(frame: Any, ray_origin_world: Any, ray_direction_world: Any) -> np.ndarray | None:
    """The left-image pixel where a 3D-view click ray meets the scene in ``frame`` (see the module
    docstring), or None when it meets nothing."""
    from core.perception.stereo import compute_disparity
    from core.tasks.view import ray_pixel

    T_cam_world = np.linalg.inv(np.asarray(frame.T_world_cam, dtype=float))
    o = T_cam_world[:3, :3] @ np.asarray(ray_origin_world, float) + T_cam_world[:3, 3]
    d = T_cam_world[:3, :3] @ np.asarray(ray_direction_world, float)
    cam = frame.camera
    try:
        measured = cam.depth_from_disparity(compute_disparity(frame.left, frame.right, cam))
    except (ValueError, TypeError):
        measured = None
    for depth in (measured, getattr(frame, "depth", None)):
        if depth is not None:
            uv = ray_pixel(o, d, depth, cam)
            if uv is not None:
                return uv
    return None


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

    def __init__(self, *, rate_hz: float = 30.0, image_width: int = 320):
        import viser

        self.server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        self.server.gui.configure_theme(show_share_button=False, dark_mode=True, show_logo=False,
                                        brand_color=(56, 189, 248))
        with contextlib.suppress(AttributeError):
            self.server.gui.main_panel.minimize()  # the console's own panels carry the controls
        self.server.scene.set_up_direction("+z")
        self._light()
        self.rate_hz, self.image_width = rate_hz, image_width
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._nodes: dict[str, Any] = {}
        self._sent: dict[str, np.ndarray] = {}  # the pose last sent per node
        self._state: Any = None
        self._frame_id: int | None = None
        self._plan_digest: str | None = None
        self._T_plan: np.ndarray | None = None
        self._plan_handles: list[Any] = []
        self._live: Any = None
        self._clicks_on = False
        self._lock = threading.Lock()
        self.updates = 0

    def _light(self) -> None:
        """viser's default lights without their shadows: each shadow-casting light renders a
        shadow map every frame, which on software WebGL cost ~100 ms of the page's main thread per
        frame even for a small view (``assent bench page``)."""
        self.server.scene.configure_default_lights(enabled=True, cast_shadow=False)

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
            self._set_clicks(False)
            self.server.scene.reset()
            self._light()
            self._nodes = {}
            self._sent = {}
            self._plan_handles = []
            self._live = live
            self._plan_digest = None
            self._T_plan = None
            self._frame_id = None
            self._state = None
            serializer = self.server.get_scene_serializer()
            self._build_bodies(sup)
            self._aim(sup)
            thread = threading.Thread(target=self._run, args=(sup, serializer, stop), name="view3d", daemon=True)
            self._stop, self._thread = stop, thread
            thread.start()
        # the recording's time 0 on the session's clock: the review page maps its timeline onto the replay
        store = getattr(live, "store", None)
        if store is not None and hasattr(sup, "now"):
            try:
                store.submit_event(live.session_id, kind="replay_started", t=float(sup.now()),
                                   data={"recording": "viser", "note": "the viser recording's time 0"})
            except Exception:
                log.exception("could not record the replay's start")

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
        rig = getattr(sup, "rig", None)
        visuals = list(rig.visuals()) if rig is not None and hasattr(rig, "visuals") else []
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
            # only the links that moved since they were last sent, their quaternions in one call:
            # at 30 Hz this thread competes for the GIL with the control thread
            keys = [k for k in self._nodes if poses.get(k) is not None
                    and not np.array_equal(self._sent.get(k), poses[k])]
            if keys:
                Ts = np.asarray([poses[k] for k in keys], dtype=float)
                quats = quat_wxyz_from_R(Ts[:, :3, :3])
                for k, T, q in zip(keys, Ts, quats):
                    frame = self._nodes[k]
                    frame.wxyz, frame.position = q, T[:3, 3].copy()
                    self._sent[k] = T
        frame_ = sup.latest_frame()
        if frame_ is not None and id(frame_) != self._frame_id:
            self._frame_id = id(frame_)
            self._show_frame(frame_)
        snap = sup.snapshot()
        plan = getattr(snap, "plan", None)
        digest = plan.get("digest") if isinstance(plan, dict) else None
        if digest != self._plan_digest:
            self._plan_digest = digest
            self._show_plan(getattr(snap, "view", None) if digest else None)
        self._place_plan(frame_, state)
        inp = getattr(snap, "input", None)
        self._set_clicks(bool(inp) and inp.get("kind") == "click")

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

    def _show_plan(self, view: dict | None) -> None:
        """A new plan: remove the last plan's nodes, create this one's (once) under ``/plan``."""
        scene = self.server.scene
        for h in self._plan_handles:
            with contextlib.suppress(Exception):
                h.remove()
        self._plan_handles = []
        handles: list = []  # published whole, once every node exists (readers never see a part)
        nodes = plan_nodes(view) if view else []
        try:
            for n in nodes:
                name = f"/plan/{n['id']}"
                if n["kind"] == "sphere":
                    h = scene.add_icosphere(name, radius=0.0015, color=n["color"], position=n["position"])
                    label_at = n["position"] + np.array([0.0, 0.0, -0.003])
                elif n["kind"] == "segments":
                    h = scene.add_line_segments(name, points=n["points"], colors=n["color"], thickness=0.0006)
                    label_at = None
                elif n["kind"] == "arrow":
                    h = scene.add_arrows(name, points=n["points"], colors=n["color"], shaft_radius=0.0007,
                                         head_radius=0.0018, head_length=0.004)
                    label_at = None
                else:
                    wxyz, pos = _wxyz_pos(n["T"])
                    h = scene.add_frame(name, axes_length=n["size"], axes_radius=n["size"] / 20, wxyz=wxyz, position=pos)
                    label_at = pos
                handles.append(h)
                if label_at is not None and n["label"]:
                    handles.append(scene.add_label(f"/plan/{n['id']}_label", n["label"], position=label_at))
        finally:  # a node that failed to be added leaves the others removable
            self._plan_handles = handles
        self._plan_root.visible = bool(nodes)

    def _place_plan(self, frame: Any, state: Any) -> None:
        """Keep ``/plan`` (the left camera frame) at the camera's pose in the world."""
        T = getattr(frame, "T_world_cam", None) if frame is not None else getattr(state, "T_world_cam", None)
        if T is None:
            return
        T = np.asarray(T, dtype=float)
        if self._T_plan is None or not np.array_equal(T, self._T_plan):
            self._T_plan = T.copy()
            self._plan_root.wxyz, self._plan_root.position = _wxyz_pos(T)

    # ------------------------------------------------------------ clicks in the 3D view
    def _set_clicks(self, on: bool) -> None:
        """Listen for scene clicks only while the gesture asks for a click (viser's orbit controls
        are untouched otherwise)."""
        if on == self._clicks_on:
            return
        if on:
            self.server.scene.on_click()(self._on_click)
        else:
            with contextlib.suppress(Exception):
                self.server.scene.remove_click_callback(self._on_click)
        self._clicks_on = on

    def _on_click(self, event: Any) -> None:
        """viser's click → the pixel of the left image it points at → the gesture's click input."""
        from .console import relay_answer

        live = self._live
        sup = getattr(live, "supervisor", None)
        frame = sup.latest_frame() if sup is not None else None
        if live is None or frame is None:
            return
        source = f"viser:{getattr(event, 'client_id', '?')}"
        uv = click_pixel(frame, event.ray_origin, event.ray_direction)
        if uv is None:
            live.notify({"type": "input_result", "session_id": live.session_id, "kind": "click", "source": source,
                         "result": "refused", "reason": "the click in the 3D view meets no measured surface"})
            return
        try:
            fut = sup.submit_input("click", (float(uv[0]), float(uv[1])), source)
        except Exception as e:  # noqa: BLE001 - InputRefused: no click awaited any more
            live.notify({"type": "input_result", "session_id": live.session_id, "kind": "click", "source": source,
                         "result": "refused", "reason": getattr(e, "reason", str(e))})
            return
        relay_answer(fut, live.notify, session_id=live.session_id, kind="click", source=source)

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
