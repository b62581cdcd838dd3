"""``assent bench stop`` through the real channel: the websocket of a running ``assent serve``.

A console is started as a subprocess (``assent serve --no-viser`` on a free loopback port, a
temporary store, fresh operator and reviewer tokens; or ``--ws-url`` names one already running,
with ``ASSENT_OPERATOR_TOKEN``). Load: ``--ws-watchers`` clients (reviewer token) that read
everything, and one client that completes the handshake and then never reads a byte. A
controlling client (operator token) starts real retraction sessions over REST, acknowledges the
approach over the websocket, and in the retract step repeatedly presses the pedal (heartbeats
every 100 ms), waits until the state stream shows the tool moving, then stops it one of three
ways, chosen at random: **release** (a ``pedal`` release), **close** (the websocket is closed),
**heartbeat** (heartbeats stop; the stop instant is the last heartbeat sent). Each session ends
with an emergency stop while the tool moves (``--ws-estops`` sessions at least, the trials shared
among them).

The halt instant is read back from the session's ``halt`` event (server clock, ``time.monotonic``,
the same clock as this process on one machine): the tool has halted one control period after the
last tick that moved it (``t_last_motion``; each tick streams one period's motion, and nothing moves
between ticks). ``…_hold_ms_…``: the tick that commanded the hold plus one period instead, an upper
bound that also counts a late tick's lateness while the tool already stood still. The emergency
stop: its ``estop`` event plus one period. Figures:

- ``ws_release_halt_ms_p99``  (target ≤ 2 control periods + 20 ms); ``ws_release_delivery_ms_p99``:
  its part in the socket, to the server's receipt (the ``pedal`` event's ``t_command``)
- ``ws_close_halt_ms_p99``
- ``ws_heartbeat_halt_ms_max`` (target ≤ heartbeat timeout + 1 period), from the last heartbeat sent
  (``_server``: from the last one the server received, i.e. without its delivery)
- ``ws_estop_halt_ms_p99``    (target ≤ 50 ms)
- ``ws_state_gap_ms_p99``     (target ≤ 250 ms): gaps between state messages at the controller
- ``ws_watchers_connected`` / ``ws_stuck_client_disconnected``: the load held.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import secrets
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

KINDS = ("release", "close", "heartbeat")
REPO = Path(__file__).resolve().parents[2]


def _die_with_parent() -> None:
    """In the console's child process: SIGTERM when the bench dies, even by SIGKILL (no orphans)."""
    import ctypes
    import signal

    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Controller:
    """The controlling page: one websocket, its state stream and heartbeats."""

    def __init__(self, url: str, headers: dict):
        self.url, self.headers = url, headers
        self.ws = None
        self.state: dict | None = None
        self.last_state_t: float | None = None
        self.gaps: list[float] = []
        self.gap_times: list[float] = []
        self.phase_of_gap: list[str] = []
        self.replies: asyncio.Queue = asyncio.Queue()
        self.beating = False
        self.t_last_beat: float | None = None
        self._tasks: list[asyncio.Task] = []

    async def open(self) -> None:
        from websockets.asyncio.client import connect

        self.ws = await connect(self.url, additional_headers=self.headers, max_size=None)
        self.last_state_t = None
        self._tasks = [asyncio.create_task(self._read()), asyncio.create_task(self._beat())]
        await self.send({"type": "take_control"})

    async def close(self) -> None:
        for t in self._tasks:
            t.cancel()
        await self.ws.close()

    async def send(self, msg: dict) -> None:
        await self.ws.send(json.dumps(msg))

    async def _read(self) -> None:
        async for m in self.ws:
            if isinstance(m, bytes):
                continue
            msg = json.loads(m)
            if msg["type"] == "state":
                now = time.monotonic()
                if self.last_state_t is not None:
                    self.gaps.append(now - self.last_state_t)
                    self.gap_times.append(now)
                self.last_state_t = now
                self.state = msg
                snap = msg.get("snapshot") or {}
                self.phase_of_gap.append(str(snap.get("phase")))
            elif msg["type"] in ("refused", "ack", "estop"):
                await self.replies.put(msg)

    async def _beat(self) -> None:
        while True:
            if self.beating:
                self.t_last_beat = time.monotonic()  # before the send: a stop decided meanwhile sees it
                await self.send({"type": "heartbeat"})
            await asyncio.sleep(0.1)

    def snap(self) -> dict:
        return (self.state or {}).get("snapshot") or {}

    def session_id(self) -> str | None:
        return ((self.state or {}).get("session") or {}).get("id")

    def step(self, step_id: str) -> dict | None:
        snap = self.snap()
        return next((s for s in snap.get("steps", []) if s["id"] == step_id), None)

    async def until(self, pred, timeout: float, what: str):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            v = pred()
            if v:
                return v
            await asyncio.sleep(0.01)
        raise TimeoutError(f"bench stop --ws: timed out waiting for {what}")


async def _watcher(url: str, headers: dict, stop, counts: list) -> None:
    from websockets.asyncio.client import connect

    try:
        async with connect(url, additional_headers=headers, max_size=None) as ws:
            counts[0] += 1
            while not stop.is_set():
                try:
                    await asyncio.wait_for(ws.recv(), 0.5)
                    counts[1] += 1
                except asyncio.TimeoutError:
                    continue
    except Exception:  # noqa: BLE001 - counted as not connected
        counts[2] += 1


def _watchers_main(url: str, headers: dict, n: int, stop, out) -> None:
    """Child process: ``n`` watching clients that read everything, until ``stop`` is set (another
    process than the controller's, as 100 browsers would be: their reading does not starve it)."""
    async def main():
        counts = [0, 0, 0]
        tasks = [asyncio.create_task(_watcher(url, headers, stop, counts)) for _ in range(n)]
        await asyncio.gather(*tasks, return_exceptions=True)
        out.put(counts)

    asyncio.run(main())


def _stuck_client(port: int, token: str) -> socket.socket:
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    s.connect(("127.0.0.1", port))
    s.sendall((f"GET /api/v1/live HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
               "Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n"
               f"Authorization: Bearer {token}\r\n\r\n").encode())
    return s


def _stuck_closed(s: socket.socket) -> bool:
    """The server closed the never-reading client (its FIN or RST is queued behind the data)."""
    s.setblocking(False)
    try:
        while True:
            b = s.recv(1 << 20)
            if not b:
                return True
    except BlockingIOError:
        return False
    except OSError:
        return True


async def _run(args, base: str, op_token: str, rv_token: str, port: int) -> dict:
    import httpx

    rng = np.random.default_rng(args.seed)
    ws_url = base.replace("http", "ws", 1) + "/api/v1/live"
    op = {"Authorization": f"Bearer {op_token}"}
    rv = {"Authorization": f"Bearer {rv_token}"} if rv_token else op
    import multiprocessing

    mp = multiprocessing.get_context("spawn")
    stop_watchers, out = mp.Event(), mp.Queue()
    watchers = mp.Process(target=_watchers_main, args=(ws_url, rv, args.ws_watchers, stop_watchers, out), daemon=True)
    watchers.start()
    stuck = _stuck_client(port, op_token)
    ctl = _Controller(ws_url, op)
    await ctl.open()
    http = httpx.AsyncClient(base_url=base, headers=op, timeout=600)
    trials: list[dict] = []
    estops: list[dict] = []
    sessions: list[dict] = []
    period_s = None
    scenes = ("flap-left", "flap-right", "flap-bottom")
    i = 0
    try:
        n_estops = max(int(getattr(args, "ws_estops", 1)), 1)
        per_session = max(1, -(-args.ws_trials // n_estops))   # trials per session, so that the e-stops come too
        while (len(trials) < args.ws_trials or len(estops) < n_estops) and i < 30 + n_estops:
            scene, seed = scenes[i % 3], args.seed + i
            i += 1
            r = await http.post("/api/v1/sessions", json={"task": "retraction", "scene": scene, "seed": seed})
            if r.status_code != 201:
                raise RuntimeError(f"bench stop --ws: could not start a session: {r.status_code} {r.text[:200]}")
            sid = r.json()["id"]
            await ctl.until(lambda: ctl.session_id() == sid and ((ctl.step("approach") or {}).get("state")
                                                                 == "awaiting_ack" or ctl.snap().get("finished")),
                            600, "a plan")
            if ctl.snap().get("finished"):
                sessions.append({"id": sid, "scene": scene, "seed": seed, "reached_retraction": False})
                continue
            period_s = (ctl.state.get("period") or {}).get("target_ms", 5.0) / 1e3
            digest = ctl.step("approach")["digest"]
            await ctl.send({"type": "ack", "step_id": "approach", "digest": digest, "session_id": sid})
            await ctl.until(lambda: (ctl.step("retract") or {}).get("state") == "awaiting_ack"
                            or ctl.snap().get("finished"), 300, "the approach")
            n0 = len(trials)
            while len(trials) < args.ws_trials and len(trials) - n0 < per_session and not ctl.snap().get("finished"):
                kind = KINDS[int(rng.integers(len(KINDS)))]
                ctl.beating = True
                await asyncio.sleep(0.15)
                await ctl.send({"type": "pedal", "pressed": True, "source": "bench", "session_id": sid})
                try:
                    await ctl.until(lambda: ctl.snap().get("moving") or ctl.snap().get("finished"),
                                    10, "the tool moving")
                except TimeoutError:
                    break
                if ctl.snap().get("finished") or (ctl.step("retract") or {}).get("state") != "executing":
                    break
                await asyncio.sleep(float(rng.uniform(0.05, 0.2)))
                if kind == "release":
                    t0 = time.monotonic()
                    await ctl.send({"type": "pedal", "pressed": False, "source": "bench"})
                elif kind == "close":
                    t0 = time.monotonic()
                    await ctl.close()
                else:
                    ctl.beating = False
                    t0 = ctl.t_last_beat if ctl.t_last_beat is not None else time.monotonic()
                trials.append({"session": sid, "kind": kind, "t_stop": t0})
                await asyncio.sleep(max(0.3, args.ws_heartbeat_timeout + 0.2) if kind == "heartbeat" else 0.3)
                if kind == "close":
                    await ctl.open()
                    await ctl.until(lambda: ctl.state is not None, 10, "the state stream again")
                else:
                    await ctl.send({"type": "pedal", "pressed": False, "source": "bench"})
            # the emergency stop ends the session, while the tool moves
            if not ctl.snap().get("finished"):
                ctl.beating = True
                await asyncio.sleep(0.15)
                await ctl.send({"type": "pedal", "pressed": True, "source": "bench", "session_id": sid})
                with contextlib.suppress(TimeoutError):
                    await ctl.until(lambda: ctl.snap().get("moving") or ctl.snap().get("finished"), 10, "the tool moving")
                await asyncio.sleep(float(rng.uniform(0.05, 0.2)))
                moving = bool(ctl.snap().get("moving"))
                t0 = time.monotonic()
                await ctl.send({"type": "estop", "session_id": sid})
                estops.append({"session": sid, "t_stop": t0, "moving": moving})
            ctl.beating = False
            await ctl.until(lambda: ctl.snap().get("finished"), 120, "the session to end")
            sessions.append({"id": sid, "scene": scene, "seed": seed, "reached_retraction": True,
                             "trials": len(trials) - n0})
        # read the halt instants back from the store
        await asyncio.sleep(1.0)
        events: dict[str, list] = {}
        for s in sessions:
            r = await http.get(f"/api/v1/sessions/{s['id']}/events",
                               params=[("kind", k) for k in ("halt", "estop", "heartbeat_lost", "connection_lost", "pedal",
                                                             "step_state")])
            events[s["id"]] = r.json()["data"]
        # the never-reading client is found out MAX_STALL_S after its buffers filled, which a short
        # run may not have reached: wait for the console to count one client less (without reading it)
        end = time.monotonic() + 40.0
        while time.monotonic() < end:
            r = await http.get("/api/v1/live/status")
            if (r.json().get("control") or {}).get("clients", 0) <= args.ws_watchers + 1:
                break
            await asyncio.sleep(0.5)
        # then its connection is closed (after the server's close handshake times out)
        end = time.monotonic() + 20.0
        while not _stuck_closed(stuck) and time.monotonic() < end:
            await asyncio.sleep(0.5)
    finally:
        stop_watchers.set()
        stuck_closed = _stuck_closed(stuck)
        stuck.close()
        try:
            counts = await asyncio.to_thread(out.get, True, 60)  # connected, messages, failed
        except Exception:  # noqa: BLE001 - the watchers process died
            counts = [0, 0, args.ws_watchers]
        watchers.join(10)
        with_ctl = ctl.ws is not None
        if with_ctl:
            await ctl.close()
        await http.aclose()
    period_s = period_s or 0.005
    for t in trials:
        kinds = ("halt",) if t["kind"] != "close" else ("halt", "connection_lost")
        cands = [e for e in events.get(t["session"], []) if e["kind"] in kinds
                 and t["t_stop"] - 0.05 <= e["t"] <= t["t_stop"] + 3.0]
        # the tick that commanded the hold, plus one period: an upper bound of the halt
        t["hold_ms"] = (min(e["t"] for e in cands) - t["t_stop"] + period_s) * 1e3 if cands else None
        # the tool halted: the end of the last tick that moved it (a late tick that holds has not
        # moved it since); not before the stop itself
        moved = [e["data"]["t_last_motion"] for e in cands if e["kind"] == "halt"
                 and (e.get("data") or {}).get("t_last_motion") is not None]
        t["halt_ms"] = max(min(moved) + period_s - t["t_stop"], 0.0) * 1e3 if moved else t["hold_ms"]
        # no halt because the retraction had reached its end of line (the step done) before the stop
        t["line_ended"] = t["halt_ms"] is None and any(
            e["kind"] == "step_state" and (e.get("data") or {}).get("to") == "done"
            and (e.get("data") or {}).get("kind") == "hold_to_run" and t["t_stop"] - 1.0 <= e["t"] <= t["t_stop"] + 0.05
            for e in events.get(t["session"], []))
        if t["kind"] == "release":  # where the time went: the socket (to the server's receipt), then the tick
            rel = [e for e in events.get(t["session"], []) if e["kind"] == "pedal" and not (e.get("data") or {}).get("pressed")
                   and (e.get("data") or {}).get("t_command") is not None and t["t_stop"] - 0.05 <= e["data"]["t_command"]]
            if rel:
                first = min(rel, key=lambda e: e["data"]["t_command"])
                t["delivery_ms"] = (first["data"]["t_command"] - t["t_stop"]) * 1e3
        if t["kind"] == "heartbeat":  # the server's side: the age of the last heartbeat it had received
            lost = [e for e in events.get(t["session"], []) if e["kind"] == "heartbeat_lost"
                    and t["t_stop"] - 0.05 <= e["t"] <= t["t_stop"] + 3.0 and (e.get("data") or {}).get("age_s") is not None]
            t["server_halt_ms"] = (lost[0]["data"]["age_s"] + period_s) * 1e3 if lost else None
    for e in estops:
        cands = [x["t"] for x in events.get(e["session"], []) if x["kind"] == "estop" and x["t"] >= e["t_stop"] - 0.05]
        e["halt_ms"] = (min(cands) - e["t_stop"] + period_s) * 1e3 if cands else None

    def stat(kind, fn, key="halt_ms"):
        v = [t[key] for t in trials if t["kind"] == kind and t.get(key) is not None]
        return float(fn(v)) if v else float("nan")

    gaps = np.array(ctl.gaps) * 1e3 if ctl.gaps else np.array([np.nan])
    dl = [t["delivery_ms"] for t in trials if t.get("delivery_ms") is not None]
    est = [e["halt_ms"] for e in estops if e["halt_ms"] is not None]
    missing = sum(1 for t in trials if t["halt_ms"] is None) + sum(1 for e in estops if e["halt_ms"] is None)
    return {
        "ws_release_halt_ms_p99": stat("release", lambda v: np.percentile(v, 99)),
        # the release's delivery through the socket, to the server's receipt (the rest is the tick)
        "ws_release_delivery_ms_p99": float(np.percentile(dl, 99)) if dl else float("nan"),
        "ws_close_halt_ms_p99": stat("close", lambda v: np.percentile(v, 99)),
        "ws_heartbeat_halt_ms_max": stat("heartbeat", np.max),
        # from the last heartbeat the server received (the above less its delivery through the socket)
        "ws_heartbeat_halt_ms_max_server": float(max((t["server_halt_ms"] for t in trials if t.get("server_halt_ms")
                                                      is not None), default=float("nan"))),
        # the same, to the tick that commanded the hold plus one period (an upper bound: a tick
        # that runs late adds its lateness, while the tool already stood still)
        "ws_release_hold_ms_p99": stat("release", lambda v: np.percentile(v, 99), "hold_ms"),
        "ws_heartbeat_hold_ms_max": stat("heartbeat", np.max, "hold_ms"),
        "ws_estop_halt_ms_p99": float(np.percentile(est, 99)) if est else float("nan"),
        "ws_state_gap_ms_p99": float(np.nanpercentile(gaps, 99)),
        "ws_state_gap_ms_max": float(np.nanmax(gaps)),
        "ws_trials": {k: sum(1 for t in trials if t["kind"] == k) for k in KINDS} | {"estop": len(estops)},
        "ws_estops_while_moving": sum(1 for e in estops if e.get("moving")),
        "ws_trials_without_halt_event": missing,
        "ws_trials_line_ended": sum(1 for t in trials if t.get("line_ended")),  # of those: nothing moved any more
        "ws_control_period_ms": period_s * 1e3,
        "ws_heartbeat_timeout_ms": args.ws_heartbeat_timeout * 1e3,
        "ws_watchers_connected": counts[0], "ws_watcher_failures": counts[2],
        "ws_watcher_messages": counts[1], "ws_stuck_client_disconnected": bool(stuck_closed),
        "ws_state_gap_ms_p99_in_retract": _gap_p99(ctl, "executing", "awaiting_ack"),
        "_details": {"sessions": sessions, "trials": trials[:60], "estops": estops,
                     "largest_state_gaps": sorted(({"gap_ms": g * 1e3, "phase": p} for g, p in
                                                   zip(ctl.gaps, ctl.phase_of_gap[1:])), key=lambda d: -d["gap_ms"])[:20]},
    }


def _gap_p99(ctl: _Controller, *phases: str) -> float:
    """State gaps while the session is past perception (a plan shown, steps running)."""
    g = [g for g, p in zip(ctl.gaps, ctl.phase_of_gap[1:]) if p in phases]
    return float(np.percentile(np.array(g) * 1e3, 99)) if g else float("nan")


def run_ws(args) -> dict:
    """Start (or reach) a console and measure; returns the figures (``_details`` for the JSON)."""
    import httpx

    proc = None
    if args.ws_url:
        base = args.ws_url.rstrip("/")
        op = os.environ.get("ASSENT_OPERATOR_TOKEN")
        if not op:
            raise SystemExit("assent bench stop --ws-url: set ASSENT_OPERATOR_TOKEN to that console's operator token")
        rv = os.environ.get("ASSENT_REVIEWER_TOKEN")
        port = int(base.rsplit(":", 1)[1])
    else:
        port = _free_port()
        base = f"http://127.0.0.1:{port}"
        op, rv = secrets.token_urlsafe(32), secrets.token_urlsafe(32)
        data = tempfile.mkdtemp(prefix="assent-bench-stop-")
        env = {**os.environ, "ASSENT_OPERATOR_TOKEN": op, "ASSENT_REVIEWER_TOKEN": rv}
        cmd = [sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--data-dir", data, "--no-viser",
               "--heartbeat-timeout", str(args.ws_heartbeat_timeout)]
        if args.model:
            cmd += ["--model", str(args.model)]
        log = open(Path(data) / "server.log", "wb")
        proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT,
                                preexec_fn=_die_with_parent if sys.platform == "linux" else None)
    try:
        end = time.monotonic() + 120
        while True:
            try:
                if httpx.get(base + "/healthz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if proc is not None and proc.poll() is not None:
                raise SystemExit(f"assent bench stop --ws: the console exited ({proc.returncode})")
            if time.monotonic() > end:
                raise SystemExit("assent bench stop --ws: the console did not start")
            time.sleep(0.2)
        return asyncio.run(_run(args, base, op, rv, port))
    finally:
        if proc is not None:
            proc.terminate()
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
