"""A stereo renderer in its own process, so that rendering never stalls the control thread.

pybullet never releases Python's GIL: a ``getCameraImage`` on the perception worker *thread*
would freeze the control thread for the whole render (tens to hundreds of milliseconds), and a
pedal release during it would be applied only afterwards. :class:`RenderProcess` runs a
:class:`~core.sim.render.StereoRenderer` (its own pybullet client) in a spawned child process; the
worker thread that calls :meth:`RenderProcess.render` waits on a pipe, which releases the GIL, so
the control thread keeps its period. World states go over the socket as plain data and come back
as ``StereoFrame``s.
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import threading
from multiprocessing.connection import Connection

#: Mesa llvmpipe's rasteriser threads in the render process (``LP_NUM_THREADS``, unless the
#: environment sets it): one. Two took the same wall time for a 640×480 image at rest but 45 % more
#: CPU (77 against 54 ms a live frame), which a loaded 2-core machine takes from the control loop and
#: the surgeon's page.
RASTER_THREADS = "1"


def _payload(state) -> dict:
    """A ``WorldState`` as picklable keyword arguments of ``WorldState.make``."""
    return {"t": float(state.t), "link_poses": {k: v.copy() for k, v in state.link_poses.items()},
            "joints": {k: v.copy() for k, v in state.joints.items()}, "jaws": dict(state.jaws),
            "T_world_cam": state.T_world_cam.copy()}


def _serve(conn, spec, visuals, backend) -> None:
    from core.sim.bodies import WorldState
    from core.sim.render import StereoRenderer

    try:
        renderer = StereoRenderer(spec, visuals=visuals, backend=backend)
    except Exception as exc:  # noqa: BLE001 - reported to the parent
        conn.send(("error", f"renderer failed to start: {exc!r}"))
        return
    conn.send(("ready", None))
    try:
        while True:
            try:
                kind, body = conn.recv()
            except EOFError:
                break
            if kind == "close":
                break
            try:
                render = renderer.render_left if kind == "render_left" else renderer.render
                conn.send(("frame", render(WorldState.make(**body))))
            except Exception as exc:  # noqa: BLE001 - reported to the parent
                conn.send(("error", repr(exc)))
    finally:
        renderer.close()


class RenderProcess:
    """``StereoRenderer(spec, visuals=...)`` in a child process; same ``render(state)`` / ``close()``.

    The child is ``python -m core.tasks.render_process FD`` (it never re-imports the caller's main
    module), connected through a private socket pair inherited as file descriptor FD.
    """

    def __init__(self, spec, *, visuals=None, backend: str | None = None, start_timeout: float = 120.0) -> None:
        self._lock = threading.Lock()
        mine, theirs = socket.socketpair()
        self._proc = subprocess.Popen([sys.executable, "-m", "core.tasks.render_process", str(theirs.fileno())],
                                      pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                      env={"LP_NUM_THREADS": RASTER_THREADS, **os.environ})
        theirs.close()
        self._conn = Connection(mine.detach())
        self._conn.send((spec, visuals, backend))
        if not self._conn.poll(start_timeout):
            self.close()
            raise RuntimeError(f"render process did not start within {start_timeout:.0f} s")
        try:
            kind, body = self._conn.recv()
        except EOFError:
            kind, body = "error", f"render process exited with {self._proc.wait()}"
        if kind != "ready":
            self.close()
            raise RuntimeError(body)

    def render(self, state):
        return self._ask("render", state)

    def render_left(self, state):
        """Only the left image (``StereoRenderer.render_left``): the live view while a step moves."""
        return self._ask("render_left", state)

    def _ask(self, kind: str, state):
        with self._lock:
            if self._proc is None:
                raise RuntimeError("render process is closed")
            self._conn.send((kind, _payload(state)))
            try:
                kind, body = self._conn.recv()
            except EOFError:
                raise RuntimeError("render process died") from None
        if kind != "frame":
            raise RuntimeError(f"render failed: {body}")
        return body

    def close(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        with contextlib.suppress(OSError, ValueError, AttributeError):
            self._conn.send(("close", None))
            self._conn.close()
        try:
            proc.wait(5.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(2.0)


def main(argv: list[str]) -> int:
    from core.tasks import priority

    # its own priority, not that of the thread that started it (and before the GL driver starts
    # its rasteriser threads, which inherit it)
    if priority.enabled():
        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, 0, priority.RENDER_NICE)
    conn = Connection(int(argv[0]))
    spec, visuals, backend = conn.recv()
    _serve(conn, spec, visuals, backend)
    conn.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
