"""``assent bench review``: review reads at scale (issue 14 part 5), on SQLite and PostgreSQL.

A fresh store gets ``--sessions`` sessions (default 1 000; retraction and thread-grasp sessions on
six scenes over 30 days, each with its session_started, plan, step_state, ack, metrics and
session_ended events) and one *big* session with ``--events`` events (default 10 000: mostly 20 Hz
``trace`` events of the tool pose, with the steps, acknowledgements, pedal and halt events in
between), written in bulk straight into the tables (the reads are what is measured). Then, each
``--repeats`` times (default 100, after a warm-up):

- ``get_session_ms``: ``GET /api/v1/sessions/{id}``'s read of the big session
  (:func:`server.store.sessions_summary`: the row, its steps, plans, acknowledgements, metrics
  and frames);
- ``timeline_ms``: the big session's whole event list (the review page's timeline,
  ``GET …/events``), for information;
- ``list_sessions_ms``: a page of 50, newest first (``GET /api/v1/sessions?limit=50``), and
  ``list_filtered_ms`` the same page filtered by gesture and date;
- ``analytics_ms``: ``GET /api/v1/analytics`` over the whole store, for information;
- ``baseline_ms``: the read of a small session (a few events), in the same run: each figure is
  also given as a ratio to it.

The p95 and median of each are reported; targets are ``get_session_ms_p95`` and
``list_sessions_ms_p95`` ≤ 50 ms. PostgreSQL: ``--database-url`` names a server (its tables must be
empty or the bench's own); without one a throwaway cluster is started from the PostgreSQL binaries
(``initdb``/``pg_ctl`` on PATH, or under ``/usr/lib/postgresql/*/bin``, or ``--pg-bin``) in a
temporary directory on a free loopback port and removed afterwards. ``--no-postgres`` skips it.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import glob
import os
import shutil
import socket
import subprocess
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np
from sqlalchemy import insert

from core.bench.common import add_json_argument, report

from .review import analytics, parse_filter
from .store import EventRow, SessionRow, SessionStore, sessions_summary

TARGET_MS = 50.0
SCENES = (("retraction", "flap-left"), ("retraction", "flap-right"), ("retraction", "flap-wide"),
          ("thread-grasp", "thread-a"), ("thread-grasp", "thread-b"), ("thread-grasp", "thread-c"))


def add_arguments(parser) -> None:
    parser.add_argument("--sessions", type=int, default=1000, help="sessions in the store (default 1000)")
    parser.add_argument("--events", type=int, default=10000, help="events of the big session (default 10000)")
    parser.add_argument("--repeats", type=int, default=100, help="timed reads of each kind (default 100)")
    parser.add_argument("--seed", type=int, default=14, help="seed of the generated sessions")
    parser.add_argument("--database-url", default=None,
                        help="a PostgreSQL URL to use instead of a throwaway cluster (postgresql+psycopg://…)")
    parser.add_argument("--pg-bin", default=None, help="folder of initdb and pg_ctl (default: PATH, /usr/lib/postgresql/*/bin)")
    parser.add_argument("--no-postgres", action="store_true", help="SQLite only")
    add_json_argument(parser)


# ------------------------------------------------------------------------------------ the store
def _events_of(sid: str, t0: dt.datetime, rng: np.random.Generator, task: str, outcome: str, n_trace: int) -> list[dict]:
    """A session's events in the shape the supervisor writes them."""
    evs: list[tuple[str, str | None, dict]] = [("session_started", None, {"task": task, "seed": 1})]
    steps = ("approach", "retract") if task == "retraction" else ("approach", "trial-0", "return-0", "pull-up")
    evs.append(("plan", None, {"digest": uuid.uuid4().hex[:16], "plan": {"steps": list(steps)},
                               "view": {"primitives": [], "figures": []}}))
    p = rng.normal([0.0, 0.0, 0.05], 0.01)
    per_step = max(1, n_trace // len(steps))
    for st in steps:
        evs.append(("step_state", st, {"from": "planned", "to": "awaiting_ack", "reason": None}))
        evs.append(("ack", st, {"digest": "d", "source": "key:Space", "latency_s": float(rng.gamma(2.0, 0.8))}))
        evs.append(("step_state", st, {"from": "awaiting_ack", "to": "executing", "reason": None}))
        for i in range(per_step):
            p = p + rng.normal(0.0, 2e-4, 3)
            T = np.eye(4)
            T[:3, 3] = p
            evs.append(("trace", st, {"T_world_tool": T.tolist(), "T_cam_tool_estimate": T.tolist(), "jaw": 0.3,
                                      "moving": True, "pedal_held": True}))
            if i and i % 500 == 0:
                evs.append(("pedal", st, {"pressed": False, "source": "key:Space"}))
                evs.append(("halt", st, {"reason": "pedal released", "source": "key:Space"}))
                evs.append(("pedal", st, {"pressed": True, "source": "key:Space"}))
        evs.append(("step_state", st, {"from": "executing", "to": "done", "reason": None}))
    evs.append(("metrics", None, {"gain_whole_pp": float(rng.normal(20, 5))} if task == "retraction"
                else {"grasped": bool(rng.random() < 0.8), "trials": int(rng.integers(1, 7)),
                      "e3_mm": float(rng.gamma(2.0, 0.7))}))
    evs.append(("session_ended", None, {"outcome": outcome}))
    return [dict(session_id=sid, seq=i + 1, kind=k, t=0.05 * i, wall_time=t0 + dt.timedelta(seconds=0.05 * i),
                 step_id=st, data=d) for i, (k, st, d) in enumerate(evs)]


def fill(store: SessionStore, *, sessions: int, big_events: int, seed: int) -> tuple[str, str]:
    """``sessions`` small sessions and one big one with ``big_events`` events, in bulk; returns the
    ids of the big session and of a small one."""
    rng = np.random.default_rng(seed)
    start = dt.datetime(2026, 11, 1, tzinfo=dt.timezone.utc)
    rows, events = [], []
    big = small = None
    for i in range(sessions + 1):
        task, scene = SCENES[i % len(SCENES)]
        sid = f"b{seed:03d}{i:07d}"
        created = start + dt.timedelta(seconds=float(rng.uniform(0, 30 * 86400)))
        outcome = str(rng.choice(["done", "done", "done", "failed", "aborted"]))
        metrics = {"gain_whole_pp": float(rng.normal(20, 5))} if task == "retraction" else {"grasped": outcome == "done"}
        rows.append(dict(id=sid, task=task, scene=scene, seed=i, versions={"software": "bench"}, created_at=created,
                         ended_at=created + dt.timedelta(minutes=3), status="ended", outcome=outcome, metrics=metrics,
                         recording_path=None))
        if i == sessions:  # the big one
            big = sid
            evs = _events_of(sid, created, rng, task, outcome, big_events)
            excess, keep = len(evs) - big_events, []
            for e in reversed(evs):  # exactly big_events: drop the last trace events over the count
                if excess > 0 and e["kind"] == "trace":
                    excess -= 1
                    continue
                keep.append(e)
            evs = keep[::-1]
            for k, e in enumerate(evs):
                e["seq"] = k + 1
        else:
            evs = _events_of(sid, created, rng, task, outcome, 4)
            small = small or sid
        events.extend(evs)
    with store.engine.begin() as c:
        c.execute(insert(SessionRow), rows)
        for k in range(0, len(events), 5000):
            c.execute(insert(EventRow), events[k:k + 5000])
    return big, small


def _p(values: list[float]) -> dict:
    a = np.asarray(values)
    return {"p95": float(np.percentile(a, 95)), "median": float(np.median(a))}


def measure(store: SessionStore, big: str, small: str, repeats: int) -> dict:
    """p95 and median (ms) of each read (module docstring), with ratios to the baseline."""
    where = parse_filter([("task", "retraction"), ("from", "2026-11-05"), ("to", "2026-11-25")])
    reads = {
        "baseline": lambda: sessions_summary(store, small),
        "get_session": lambda: sessions_summary(store, big),
        "timeline": lambda: store.events(big, limit=100000),
        "list_sessions": lambda: store.list_sessions(offset=0, limit=50),
        "list_filtered": lambda: store.list_sessions(offset=50, limit=50, where=where),
        "analytics": lambda: analytics(*store.analytics_input()),
    }
    got = sessions_summary(store, big)
    n_events = len(store.events(big, limit=100000))
    times: dict[str, list[float]] = {k: [] for k in reads}
    for fn in reads.values():  # warm-up (connections, caches)
        fn()
    for _ in range(repeats):  # interleaved: load on the machine hits every read alike
        for k, fn in reads.items():
            t0 = time.perf_counter()
            fn()
            times[k].append((time.perf_counter() - t0) * 1e3)
    base = _p(times["baseline"])["median"]
    out = {"events_in_big_session": n_events, "steps_in_big_session": len(got["steps"])}
    for k, v in times.items():
        s = _p(v)
        out[f"{k}_ms_p95"], out[f"{k}_ms_median"] = s["p95"], s["median"]
        if k != "baseline":
            out[f"{k}_vs_baseline"] = s["median"] / base if base > 0 else float("nan")
    return out


def run_on(url: str | None, data_dir: Path, args) -> dict:
    store = SessionStore(data_dir, url)
    try:
        t0 = time.perf_counter()
        big, small = fill(store, sessions=args.sessions, big_events=args.events, seed=args.seed)
        fill_s = time.perf_counter() - t0
        if store.engine.dialect.name == "postgresql":
            with store.engine.begin() as c:
                c.exec_driver_sql("ANALYZE")
        res = measure(store, big, small, args.repeats)
        res["fill_s"] = fill_s
        res["database"] = store.engine.dialect.name
        return res
    finally:
        store.close()


# ------------------------------------------------------------------------------------ PostgreSQL
def _pg_bin(given: str | None) -> Path:
    if given:
        return Path(given)
    for tool in ("initdb", "pg_ctl"):  # a symlink on PATH: the folder it points into has the rest
        found = shutil.which(tool)
        if found and (Path(found).resolve().parent / "initdb").is_file():
            return Path(found).resolve().parent
    cands = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    if cands:
        return Path(cands[-1]).parent
    raise SystemExit("bench review: PostgreSQL's initdb/pg_ctl not found (PATH, /usr/lib/postgresql/*/bin); "
                     "give --pg-bin, --database-url, or --no-postgres")


@contextlib.contextmanager
def throwaway_postgres(bindir: Path):
    """A PostgreSQL server in a temporary directory on a free loopback port (trust auth, fsync off:
    a benchmark's data), its URL while the block runs; stopped and removed afterwards."""
    root = Path(tempfile.mkdtemp(prefix="assent-bench-pg-"))
    as_pg = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
    if as_pg:
        shutil.chown(root, "postgres", "postgres")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    data = root / "data"

    def run(*cmd: str) -> None:
        r = subprocess.run([*as_pg, *cmd], capture_output=True, text=True, timeout=120)
        if r.returncode != 0:
            raise SystemExit(f"bench review: {' '.join(cmd)} failed: {r.stderr or r.stdout}")

    run(str(bindir / "initdb"), "-D", str(data), "-U", "postgres", "-A", "trust", "-E", "UTF8", "--no-sync")
    run(str(bindir / "pg_ctl"), "-D", str(data), "-l", str(root / "server.log"), "-w", "-t", "60",
        "-o", f"-h 127.0.0.1 -p {port} -k {root} -c fsync=off -c full_page_writes=off", "start")
    try:
        yield f"postgresql+psycopg://postgres@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run([*as_pg, str(bindir / "pg_ctl"), "-D", str(data), "-m", "fast", "-w", "stop"],
                       capture_output=True, timeout=120)
        shutil.rmtree(root, ignore_errors=True)


def run(args) -> int:
    details: dict = {"sessions": args.sessions, "events_in_big_session": args.events, "repeats": args.repeats,
                     "target_ms": TARGET_MS}
    with tempfile.TemporaryDirectory(prefix="assent-bench-review-") as tmp:
        details["sqlite"] = run_on(None, Path(tmp) / "sqlite", args)
        if not args.no_postgres:
            if args.database_url:
                details["postgresql"] = run_on(args.database_url, Path(tmp) / "pg", args)
            else:
                with throwaway_postgres(_pg_bin(args.pg_bin)) as url:
                    details["postgresql"] = run_on(url, Path(tmp) / "pg", args)
    summary = {}
    for db in ("sqlite", "postgresql"):
        if db in details:
            d = details[db]
            for k in ("get_session_ms_p95", "list_sessions_ms_p95", "list_filtered_ms_p95", "timeline_ms_p95",
                      "analytics_ms_p95", "baseline_ms_median", "get_session_vs_baseline"):
                summary[f"{db}_{k}"] = d[k]
    summary["meets_target"] = all(details[db][k] <= TARGET_MS for db in ("sqlite", "postgresql") if db in details
                                  for k in ("get_session_ms_p95", "list_sessions_ms_p95"))
    report("review", summary, details, args.json)
    return 0 if summary["meets_target"] else 1
