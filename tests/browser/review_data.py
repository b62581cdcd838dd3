"""Known sessions for the review page's browser test, written into a console's data dir through
the real :class:`server.store.SessionStore` (events as the supervisor emits them, key frames as
image files, end of session with its metrics) and a real viser recording of the tool moving along
the recorded trace (viser's own scene serializer, as ``server.view3d`` records a live session).

The retraction session ``reviewed`` runs 0–6.2 s (its recording starts at 0.3 s): approach (acknowledged after 1.25 s, by key),
retract (hold to run, a halt at 4 s), a refused acknowledgement, a fault; the tool moves along x
by 10 mm per second from x = 0 at t = 1 s to x = 50 mm at t = 6 s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from server.store import SessionStore

TRACE_DT = 0.05


def tool_x_mm(t: float) -> float:
    """The tool's x in the world (mm) at supervisor time ``t`` (s) in the reviewed session."""
    return 10.0 * min(max(t - 1.0, 0.0), 5.0)


def _T(x_m: float) -> list:
    T = np.eye(4)
    T[:3, 3] = [x_m, 0.01, 0.05]
    return T.tolist()


#: the session time (s) at which the viser recording starts (its time 0), as ``replay_started`` records
REPLAY_START = 0.3


def _recording(trace_t: list[float]) -> bytes:
    """A viser recording started at :data:`REPLAY_START`: a tool box at the traced poses, one sleep
    per trace period."""
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        server.scene.set_up_direction("+z")
        ser = server.get_scene_serializer()
        server.scene.add_grid("/grid", width=0.2, height=0.2, cell_size=0.01)
        tool = server.scene.add_box("/world/psm1/tool", dimensions=(0.004, 0.004, 0.02), color=(220, 220, 220),
                                    position=(0.0, 0.01, 0.05))
        last = REPLAY_START
        for t in trace_t:
            ser.insert_sleep(t - last)
            last = t
            tool.position = (tool_x_mm(t) * 1e-3, 0.01, 0.05)
        ser.insert_sleep(0.2)
        return ser.serialize()
    finally:
        server.stop()


def fill(data_dir: Path) -> dict:
    """Write the known sessions; returns their ids: ``reviewed`` (retraction, with a recording) and
    the others (thread grasps on another scene, failed)."""
    store = SessionStore(data_dir)
    ids: dict[str, str] = {}
    try:
        for i in range(3):  # thread-grasp sessions: one done, two failed
            sid = store.create_session(task="thread-grasp", scene="thread-a", seed=i, versions={})
            store.submit_event(sid, kind="session_started", t=0.0, data={"task": "thread-grasp"})
            store.submit_event(sid, kind="ack", t=1.0, step_id="approach",
                               data={"digest": "t", "source": "click", "latency_s": 0.5 + i})
            m = {"grasped": i == 0, "trials": 2 + i, "e3_mm": 1.0 + i}
            store.submit_event(sid, kind="metrics", t=2.0, data=m)
            store.end_session(sid, outcome="done" if i == 0 else "failed", metrics=m)
            ids[f"thread{i}"] = sid
        sid = store.create_session(task="retraction", scene="flap-left", seed=7, versions={"software": "test"})
        ev = lambda kind, t, step=None, images=None, **d: store.submit_event(  # noqa: E731
            sid, kind=kind, t=t, step_id=step, data=d, images=images)
        rng = np.random.default_rng(1)
        ev("session_started", 0.0, task="retraction", scene="flap-left", seed=7)
        ev("replay_started", REPLAY_START, recording="viser")
        ev("detection", 0.2, images={"left": rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)}, found=True)
        ev("metrics", 0.3, visible_before_whole=0.42, visible_before_roi=0.30)
        view = {"primitives": [], "figures": [{"label": "grasp depth", "value": 4.2, "unit": "mm", "digits": 1},
                                              {"label": "retraction length", "value": 18.0, "unit": "mm", "digits": 0}]}
        ev("plan", 0.4, digest="abc123", plan={"GP": [320, 200]}, view=view)
        for st in ("approach", "retract"):
            ev("step_state", 0.4, st, **{"from": None, "to": "planned", "reason": None})
        ev("step_state", 0.5, "approach", **{"from": "planned", "to": "awaiting_ack", "reason": None})
        ev("ack_refused", 1.0, "approach", reason="the digest is not the plan's", digest="old")
        ev("ack", 1.75, "approach", digest="abc123", source="key:Space", latency_s=1.25)
        ev("step_state", 1.75, "approach", **{"from": "awaiting_ack", "to": "executing", "reason": None})
        trace_t = [round(1.0 + k * TRACE_DT, 6) for k in range(int(5.0 / TRACE_DT) + 1)]
        for t in trace_t:
            step = "approach" if t < 3.0 else "retract"
            if abs(t - 3.0) < 1e-9:
                ev("step_state", 3.0, "approach", **{"from": "executing", "to": "done", "reason": None})
                ev("step_state", 3.0, "retract", **{"from": "planned", "to": "executing", "reason": None})
            ev("trace", t, step, T_world_tool=_T(tool_x_mm(t) * 1e-3), T_cam_tool_estimate=_T(tool_x_mm(t) * 1e-3),
               jaw=0.3, moving=True, pedal_held=True)
            if abs(t - 4.0) < 1e-9:
                ev("halt", 4.0, "retract", reason="pedal released", source="key:Space")
                ev("fault", 4.1, None, robot="endoscope view", reason="render took 2 s")
        ev("step_state", 6.0, "retract", **{"from": "executing", "to": "done", "reason": None})
        after = {"visible_before_whole": 0.42, "visible_before_roi": 0.30, "visible_after_whole": 0.61,
                 "visible_after_roi": 0.55, "gain_whole_pp": 19.0, "gain_roi_pp": 25.0}
        ev("metrics", 6.1, images={"after_left": rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)}, **after)
        ev("session_ended", 6.2, outcome="done")
        store.end_session(sid, outcome="done", metrics=after, recording=_recording(trace_t))
        store.flush()
        ids["reviewed"] = sid
    finally:
        store.close()
    return ids
