"""The session store: SQLAlchemy 2 over SQLite (WAL) by default, any database URL otherwise.

Layout (design notes, Sessions):

- ``sessions``: one row per session — task, scene, seed, software and model versions (the model
  file's sha256), created/ended (UTC), outcome, metrics, the viser recording's path. The row is
  updated when the session ends; nothing else is.
- ``events``: append-only. Every supervisor event (session_started, detection, plan, step_state,
  ack, ack_refused, pedal, estop, abort, trace, metrics, session_ended, …) becomes one row with a
  per-session sequence number; rows are never updated or deleted.
- ``frames``: images that came with an event (camera frames, flap masks), written as PNG/JPEG
  files next to the database (``<data-dir>/frames/<session>/…``) and referenced by path.

Writes go through one writer thread fed by a queue (:meth:`SessionStore.submit_event`), so the
control thread never waits on the disk or the database. Reads happen on the caller's thread.

The audit log cannot silently lose an event: a failed write is retried (the failing job stays at
the head of the queue, so the order is kept) with a bounded back-off until it succeeds;
:meth:`SessionStore.health` says so meanwhile (``/healthz``, the page's banner) and health
listeners are told at each change (the console sets the Supervisor's ``audit_log`` interlock, so
nothing moves while events cannot be written). What is still unwritten when the store is closed
is dumped to ``<data-dir>/unwritten-events-<time>.jsonl`` and logged, never dropped quietly.
Frame and recording files are written atomically (temporary file, fsync, rename). Strings are fitted
to their columns (PostgreSQL refuses longer ones) and NUL characters replaced (PostgreSQL refuses
them). On start-up :meth:`SessionStore.recover_interrupted` marks the sessions a crash left
``running`` as ``interrupted``, ended at their last event's time.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import logging
import os
import queue
import re
import socket
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
from sqlalchemy import (
    JSON,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    create_engine,
    event,
    func,
    make_url,
    select,
)
from sqlalchemy.engine import Connection, Engine
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column

log = logging.getLogger(__name__)


class StoreError(RuntimeError):
    """The store cannot be opened or written (message names the path and why)."""


class Base(DeclarativeBase):
    """Declarative base of the session store's tables."""


class SessionRow(Base):
    __tablename__ = "sessions"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    task: Mapped[str] = mapped_column(String(64))
    scene: Mapped[str] = mapped_column(String(128))
    seed: Mapped[int] = mapped_column(Integer)
    versions: Mapped[dict] = mapped_column(JSON, default=dict)  # software, model path + sha256
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))
    ended_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True), nullable=True)
    status: Mapped[str] = mapped_column(String(32), default="running")  # running | ended (outcome interrupted after a crash)
    outcome: Mapped[str | None] = mapped_column(String(64), nullable=True)
    metrics: Mapped[dict] = mapped_column(JSON, default=dict)
    recording_path: Mapped[str | None] = mapped_column(Text, nullable=True)


class EventRow(Base):
    __tablename__ = "events"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id"), index=True)
    seq: Mapped[int] = mapped_column(Integer)
    kind: Mapped[str] = mapped_column(String(64), index=True)
    t: Mapped[float] = mapped_column(Float)  # supervisor time, s
    wall_time: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True))
    step_id: Mapped[str | None] = mapped_column(String(64), nullable=True)
    data: Mapped[dict] = mapped_column(JSON, default=dict)


#: indexes the review reads need (a session's events in order, by kind; a filtered, dated page of
#: sessions). Created with the tables on a new store and added by :func:`_migrate` to an older one.
REVIEW_INDEXES = (
    Index("ix_events_session_seq", EventRow.session_id, EventRow.seq),
    Index("ix_events_session_kind_seq", EventRow.session_id, EventRow.kind, EventRow.seq),
    Index("ix_sessions_created_at", SessionRow.created_at),
    Index("ix_sessions_task_scene_created", SessionRow.task, SessionRow.scene, SessionRow.created_at),
)


class FrameRow(Base):
    __tablename__ = "frames"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    session_id: Mapped[str] = mapped_column(ForeignKey("sessions.id"), index=True)
    event_seq: Mapped[int] = mapped_column(Integer)
    name: Mapped[str] = mapped_column(String(64))
    path: Mapped[str] = mapped_column(Text)  # relative to the data dir
    media_type: Mapped[str] = mapped_column(String(32))
    t: Mapped[float] = mapped_column(Float)


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def jsonable(x: Any) -> Any:
    """Plain JSON types from numpy arrays/scalars, dataclasses, tuples, paths."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if np.isfinite(v) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if hasattr(x, "__dataclass_fields__"):
        return {f: jsonable(getattr(x, f)) for f in x.__dataclass_fields__}
    if isinstance(x, Path):
        return str(x)
    if x is None or isinstance(x, (str, int, bool)):
        return x
    return str(x)


@dataclass(kw_only=True)
class _EventJob:
    session_id: str
    kind: str
    t: float
    step_id: str | None
    data: dict
    images: dict[str, np.ndarray]
    wall_time: dt.datetime
    seq: int | None = None      # given once, on the first attempt: a retried write keeps it
    frames: list = field(default_factory=list)   # (name, rel path, media type) of files already written


def _clean(x: Any) -> Any:
    """NUL characters replaced in every string (PostgreSQL refuses them in text and JSON)."""
    if isinstance(x, str):
        return x.replace("\x00", "\ufffd") if "\x00" in x else x
    if isinstance(x, dict):
        return {_clean(k): _clean(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_clean(v) for v in x]
    return x


def fit(value: str | None, column) -> str | None:
    """``value`` cut to the column's length (with a trailing '…') and NUL-free."""
    if value is None:
        return None
    value = _clean(str(value))
    n = getattr(column.type, "length", None)
    if n is not None and len(value) > n:
        value = value[: n - 1] + "…"
    return value


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a reader (or a crash) sees the old file or the new one,
    never a part: a temporary file in the same folder, fsync, rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


_STOP = object()


def _append_only(c: Connection) -> None:
    """Make the database itself refuse UPDATE and DELETE on ``events`` (append-only).

    SQLite: BEFORE UPDATE / DELETE triggers that abort. PostgreSQL: one trigger function raising
    an exception, fired before every UPDATE or DELETE row and before TRUNCATE (which skips row
    triggers). Both are created idempotently, so every console opening the store may run this.
    """
    if c.dialect.name == "sqlite":
        for op in ("UPDATE", "DELETE"):
            c.exec_driver_sql(
                f"CREATE TRIGGER IF NOT EXISTS events_no_{op.lower()} BEFORE {op} ON events "
                "BEGIN SELECT RAISE(ABORT, 'events are append-only'); END")
    elif c.dialect.name == "postgresql":
        c.exec_driver_sql(
            "CREATE OR REPLACE FUNCTION assent_events_append_only() RETURNS trigger AS $$ "
            "BEGIN RAISE EXCEPTION USING MESSAGE = 'events are append-only (' || TG_OP || ' refused)'; "
            "END $$ LANGUAGE plpgsql")
        c.exec_driver_sql("DROP TRIGGER IF EXISTS events_append_only ON events")
        c.exec_driver_sql("CREATE TRIGGER events_append_only BEFORE UPDATE OR DELETE ON events "
                          "FOR EACH ROW EXECUTE FUNCTION assent_events_append_only()")
        c.exec_driver_sql("DROP TRIGGER IF EXISTS events_no_truncate ON events")
        c.exec_driver_sql("CREATE TRIGGER events_no_truncate BEFORE TRUNCATE ON events "
                          "FOR EACH STATEMENT EXECUTE FUNCTION assent_events_append_only()")


def _migrate(c: Connection) -> None:
    """Bring an existing store up to this version's schema, idempotently: ``create_all`` creates
    missing tables (with their indexes) but leaves the indexes of existing tables alone, so the
    review indexes (:data:`REVIEW_INDEXES`) are created here when missing."""
    for ix in REVIEW_INDEXES:
        ix.create(c, checkfirst=True)


def _console_id() -> dict:
    """Which console process runs a session (several consoles may share one PostgreSQL store)."""
    return {"host": socket.gethostname(), "pid": os.getpid()}


def _left_by_a_dead_console(versions: dict) -> bool:
    """A running session whose console process no longer exists (a crash): on another host we
    cannot tell, so only that host's console recovers it."""
    who = versions.get("console") if isinstance(versions, dict) else None
    if not isinstance(who, dict) or "pid" not in who:
        return True
    if who.get("host") != socket.gethostname():
        return False
    pid = int(who["pid"])
    if pid == os.getpid():
        return True  # an earlier process that had our pid: it is gone
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def _describe(e: BaseException) -> str:
    """A short reason for a failed write (the driver's message, without SQL or parameters)."""
    orig = getattr(e, "orig", None)
    text = str(orig if orig is not None else e).strip().splitlines()
    return f"{type(orig or e).__name__}: {text[0] if text else ''}"[:300]


def display_url(url: str) -> str:
    """The database URL as it may be shown: the password replaced by ``***``."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # unparsable: still never show what could be a password
        return re.sub(r"(://[^:/@]*):[^@]*@", r"\1:***@", url)


def _sqlite_path(url: str) -> Path | None:
    if url.startswith("sqlite:///"):
        p = url[len("sqlite:///"):]
        return Path(p) if p and p != ":memory:" else None
    return None


class SessionStore:
    """Sessions, append-only events and frame files.

    ``data_dir`` holds the frame and recording files, and the SQLite database unless
    ``database_url`` names another database (e.g. ``postgresql+psycopg://…``). Raises
    :class:`StoreError` naming the path and the reason when the location is unusable.
    """

    def __init__(self, data_dir: str | Path, database_url: str | None = None):
        self.data_dir = Path(data_dir)
        try:
            self.data_dir.mkdir(parents=True, exist_ok=True)
            probe = self.data_dir / ".write-probe"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as e:
            raise StoreError(f"data directory {str(self.data_dir)!r} is unusable: {e.strerror or e}") from e
        self.url = database_url or f"sqlite:///{(self.data_dir / 'assent.db').resolve()}"
        self.engine = self._open(self.url)
        self._queue: queue.Queue = queue.Queue()
        self._seq: dict[str, int] = {}
        self._seq_lock = threading.Lock()
        self.write_errors: list[str] = []
        #: retry back-off of a failed write (s): doubles from the first to the last value
        self.retry_delays = (0.05, 2.0)
        self._failing_since: float | None = None
        self._last_error: str | None = None
        self._retries = 0
        self._written = 0
        self._health_listeners: list[Callable[[bool, str | None], None]] = []
        self._closing = threading.Event()
        self._writer = threading.Thread(target=self._write_loop, name="store-writer", daemon=True)
        self._writer.start()

    # ----------------------------------------------------------------- opening
    @staticmethod
    def _open(url: str) -> Engine:
        path = _sqlite_path(url)
        if path is not None:
            if path.exists() and path.is_dir():
                raise StoreError(f"database path {str(path)!r} is a directory, not a file")
            if not path.parent.is_dir():
                raise StoreError(f"database path {str(path)!r}: directory {str(path.parent)!r} does not exist")
        try:
            engine = create_engine(url, future=True, pool_pre_ping=True)
            if engine.dialect.name == "sqlite":

                @event.listens_for(engine, "connect")
                def _pragmas(dbapi_conn, _record):  # WAL: readers never block the writer
                    cur = dbapi_conn.cursor()
                    cur.execute("PRAGMA journal_mode=WAL")
                    cur.execute("PRAGMA synchronous=NORMAL")
                    cur.execute("PRAGMA foreign_keys=ON")
                    cur.close()

            with engine.begin() as c:
                if engine.dialect.name == "postgresql":  # consoles sharing a store: one at a time
                    c.exec_driver_sql("SELECT pg_advisory_xact_lock(hashtext('assent-store-schema'))")
                Base.metadata.create_all(c)
                _migrate(c)
                _append_only(c)
        except StoreError:
            raise
        except Exception as e:  # sqlalchemy wraps OS and driver errors; say which location and why
            where = str(path) if path is not None else display_url(url)
            reason = str(getattr(e, "orig", None) or e).strip()
            if isinstance(e, ModuleNotFoundError):
                reason += " (install the database driver, e.g. pip install 'assent[postgres]')"
            raise StoreError(f"cannot open the session database {where!r}: {reason}") from e
        return engine

    def journal_mode(self) -> str | None:
        if self.engine.dialect.name != "sqlite":
            return None
        with self.engine.connect() as c:
            return c.exec_driver_sql("PRAGMA journal_mode").scalar()

    # ----------------------------------------------------------------- sessions
    def create_session(self, *, task: str, scene: str, seed: int, versions: dict) -> str:
        sid = uuid.uuid4().hex[:12]
        with Session(self.engine) as s, s.begin():
            s.add(SessionRow(id=sid, task=fit(task, SessionRow.task), scene=fit(scene, SessionRow.scene),
                             seed=int(seed), versions=_clean(jsonable({**versions, "console": _console_id()})),
                             created_at=utcnow(), status="running", metrics={}))
        with self._seq_lock:
            self._seq[sid] = 0
        return sid

    def recover_interrupted(self) -> list[dict]:
        """Sessions a crash left ``running``: ended now as ``interrupted``, at the time of their last
        event (the creation time when they have none), with a ``session_interrupted`` event appended.
        Call before any session of this process starts. Returns ``[{id, ended_at, last_seq}]``."""
        out = []
        with Session(self.engine) as s, s.begin():
            rows = s.scalars(select(SessionRow).where(SessionRow.status == "running")).all()
            for row in rows:
                if not _left_by_a_dead_console(row.versions or {}):
                    continue
                last = s.scalars(select(EventRow).where(EventRow.session_id == row.id)
                                 .order_by(EventRow.seq.desc()).limit(1)).first()
                when = last.wall_time if last is not None else row.created_at
                if when is not None and when.tzinfo is None:
                    when = when.replace(tzinfo=dt.timezone.utc)
                seq = last.seq if last is not None else 0
                s.add(EventRow(session_id=row.id, seq=seq + 1, kind="session_interrupted",
                               t=last.t if last is not None else 0.0, wall_time=utcnow(), step_id=None,
                               data={"last_event_seq": seq, "last_event_time": when.isoformat(),
                                     "reason": "the console stopped without ending the session (crash or kill)"}))
                row.status, row.outcome, row.ended_at = "ended", "interrupted", when
                out.append({"id": row.id, "ended_at": when.isoformat(), "last_seq": seq})
        if out:
            log.warning("marked %d session(s) left running by a crash as interrupted: %s",
                        len(out), ", ".join(o["id"] for o in out))
        return out

    def checkpoint_recording(self, session_id: str, recording: bytes) -> None:
        """Queue a checkpoint of the session's viser recording (replaces the file atomically; the
        session row names it from the first checkpoint on, so it survives a crash)."""
        self._queue.put(("recording", session_id, bytes(recording)))

    # ----------------------------------------------------------------- health
    def health(self) -> dict:
        """``{"ok", "pending", "failing_since_s", "last_error", "retries", "written"}`` of the audit log."""
        since = self._failing_since
        return {"ok": since is None, "pending": self._queue.qsize(),
                "failing_for_s": None if since is None else round(time.monotonic() - since, 3),
                "last_error": self._last_error if since is not None else None,
                "retries": self._retries, "written": self._written}

    def add_health_listener(self, fn: Callable[[bool, str | None], None]) -> None:
        """``fn(ok, reason)`` on the writer thread whenever writing starts failing or recovers."""
        self._health_listeners.append(fn)

    def _set_health(self, ok: bool, reason: str | None) -> None:
        changed = (self._failing_since is None) != ok
        if ok:
            self._failing_since = None
        elif self._failing_since is None:
            self._failing_since = time.monotonic()
        self._last_error = reason
        if changed:
            for fn in list(self._health_listeners):
                try:
                    fn(ok, reason)
                except Exception:
                    log.exception("store health listener failed")

    def end_session(self, session_id: str, *, outcome: str, metrics: dict, recording: bytes | None = None) -> None:
        """Queue the end of a session (after every event queued before it)."""
        self._queue.put(("end", session_id, outcome, jsonable(metrics), recording, utcnow()))

    def submit_event(self, session_id: str, *, kind: str, t: float, step_id: str | None = None,
                     data: dict | None = None, images: dict[str, np.ndarray] | None = None) -> None:
        """Queue one event (never blocks; the writer thread encodes images and writes rows)."""
        self._queue.put(_EventJob(session_id=session_id, kind=kind, t=float(t), step_id=step_id,
                                  data=dict(data or {}), images=dict(images or {}), wall_time=utcnow()))

    def flush(self, timeout: float = 30.0) -> None:
        """Wait until everything queued so far is written."""
        done = threading.Event()
        self._queue.put(("call", done.set))
        if not done.wait(timeout):
            raise TimeoutError("session store writer did not catch up")

    def close(self, timeout: float = 30.0) -> None:
        """Write what is queued and stop the writer. If the database still refuses writes after
        ``timeout`` seconds, what is left is dumped to ``unwritten-events-<time>.jsonl`` (logged)."""
        self._queue.put(_STOP)
        self._writer.join(timeout=timeout)
        if self._writer.is_alive():
            self._closing.set()
            self._writer.join(timeout=10)
        self.engine.dispose()

    # ----------------------------------------------------------------- writer thread
    def _write_loop(self) -> None:
        while True:
            job = self._queue.get()
            if job is _STOP:
                return
            if isinstance(job, tuple) and job[0] == "call":
                job[1]()
                continue
            delay = self.retry_delays[0]
            while True:
                try:
                    self._write_job(job)
                    self._written += 1
                    if self._failing_since is not None:
                        log.warning("session store: writing again after %d retries", self._retries)
                    self._set_health(True, None)
                    break
                except Exception as e:  # retried: the job stays at the head of the queue
                    reason = _describe(e)
                    if self._failing_since is None:
                        log.error("session store write failed (%s); retrying until it succeeds", reason)
                    self.write_errors.append(reason)
                    del self.write_errors[:-100]
                    self._retries += 1
                    self._set_health(False, reason)
                    if self._closing.wait(delay):
                        self._dump_unwritten(job)
                        return
                    delay = min(2 * delay, self.retry_delays[1])

    def _write_job(self, job) -> None:
        if isinstance(job, _EventJob):
            self._write_event(job)
        elif job[0] == "end":
            self._write_end(*job[1:])
        elif job[0] == "recording":
            self._write_recording(*job[1:])

    def _dump_unwritten(self, first) -> None:
        """Closing while the database refuses writes: everything unwritten goes to a JSONL file."""
        jobs = [first]
        while True:
            try:
                j = self._queue.get_nowait()
            except queue.Empty:
                break
            if j is not _STOP and not (isinstance(j, tuple) and j[0] == "call"):
                jobs.append(j)
        path = self.data_dir / f"unwritten-events-{utcnow().strftime('%Y%m%dT%H%M%S')}.jsonl"
        lines = []
        for j in jobs:
            if isinstance(j, _EventJob):
                lines.append({"session_id": j.session_id, "kind": j.kind, "t": j.t, "step_id": j.step_id,
                              "wall_time": j.wall_time.isoformat(), "data": jsonable(j.data)})
            elif j[0] == "end":
                lines.append({"session_id": j[1], "kind": "session_row_end", "outcome": j[2], "metrics": j[3]})
        try:
            write_atomic(path, "".join(json.dumps(x) + "\n" for x in lines).encode())
            log.error("session store closed while the database refused writes: %d unwritten jobs saved to %s",
                      len(lines), path)
        except OSError as e:
            log.error("session store closed while the database refused writes; %d jobs LOST (%s): %s",
                      len(lines), e, lines)

    def _next_seq(self, sid: str) -> int:
        with self._seq_lock:
            if sid not in self._seq:  # a session of an earlier run (e.g. recovered): continue its numbering
                with Session(self.engine) as s:
                    self._seq[sid] = int(s.scalar(select(func.max(EventRow.seq))
                                                  .where(EventRow.session_id == sid)) or 0)
            n = self._seq[sid] + 1
            self._seq[sid] = n
            return n

    def _write_event(self, job: _EventJob) -> None:
        if job.seq is None:
            job.seq = self._next_seq(job.session_id)
        seq = job.seq
        if not job.frames:  # files first (atomic each); a retry does not write them again
            job.frames = [(name, *self._write_image(job.session_id, seq, name, img))
                          for name, img in job.images.items()]
            job.images = {}
        frames = [FrameRow(session_id=job.session_id, event_seq=seq, name=fit(name, FrameRow.name), path=rel,
                           media_type=media, t=job.t) for name, rel, media in job.frames]
        data = _clean(jsonable(job.data))
        if frames:
            data = {**data, "frames": [f.name for f in frames]}
        with Session(self.engine) as s, s.begin():
            s.add(EventRow(session_id=job.session_id, seq=seq, kind=fit(job.kind, EventRow.kind), t=job.t,
                           wall_time=job.wall_time, step_id=fit(job.step_id, EventRow.step_id), data=data))
            s.add_all(frames)

    def _write_image(self, sid: str, seq: int, name: str, img: np.ndarray) -> tuple[str, str]:
        import cv2

        img = np.asarray(img)
        folder = self.data_dir / "frames" / sid
        folder.mkdir(parents=True, exist_ok=True)
        safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in name)
        if img.dtype == bool or img.ndim == 2:  # masks and label images: lossless PNG
            arr = img.astype(np.uint8) * 255 if img.dtype == bool else img.astype(np.uint8)
            rel = Path("frames") / sid / f"{seq:06d}_{safe}.png"
            ok, buf = cv2.imencode(".png", arr)
            media = "image/png"
        else:  # camera images: JPEG
            rel = Path("frames") / sid / f"{seq:06d}_{safe}.jpg"
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, 90])
            media = "image/jpeg"
        if not ok:
            raise ValueError(f"could not encode image {name!r} of shape {img.shape}")
        write_atomic(self.data_dir / rel, buf.tobytes())
        return rel.as_posix(), media

    def _write_recording(self, sid: str, recording: bytes) -> None:
        rec_rel = f"recordings/{sid}.viser"
        write_atomic(self.data_dir / rec_rel, recording)
        with Session(self.engine) as s, s.begin():
            row = s.get(SessionRow, sid)
            if row is not None and row.recording_path != rec_rel:
                row.recording_path = rec_rel

    def _write_end(self, sid: str, outcome: str, metrics: dict, recording: bytes | None, when) -> None:
        rec_rel = None
        if recording is not None:
            rec_rel = f"recordings/{sid}.viser"
            write_atomic(self.data_dir / rec_rel, recording)
        with Session(self.engine) as s, s.begin():
            row = s.get(SessionRow, sid)
            if row is None:
                raise KeyError(sid)
            if row.status != "running":  # e.g. marked interrupted by a later start-up: keep that
                return
            row.ended_at, row.status, row.outcome = when, "ended", fit(outcome, SessionRow.outcome)
            row.metrics = _clean(metrics)
            if rec_rel:
                row.recording_path = rec_rel

    # ----------------------------------------------------------------- reads
    def list_sessions(self, *, offset: int = 0, limit: int = 100,
                      where: SessionFilter | None = None) -> tuple[list[dict], int]:
        """A page of sessions, newest first, and how many match ``where`` in all."""
        with Session(self.engine) as s:
            count = s.scalar(_filtered(select(func.count()).select_from(SessionRow), where)) or 0
            rows = s.scalars(_filtered(select(SessionRow), where)
                             .order_by(SessionRow.created_at.desc(), SessionRow.id)
                             .offset(offset).limit(limit)).all()
            return [self._session_dict(r) for r in rows], int(count)

    def analytics_input(self, where: SessionFilter | None = None) -> tuple[list[dict], list[dict]]:
        """What the analytics aggregate: the matching sessions (``id, task, scene, status, outcome,
        metrics``) and their acknowledgements (``session_id, latency_s, source``)."""
        with Session(self.engine) as s:
            cols = (SessionRow.id, SessionRow.task, SessionRow.scene, SessionRow.status, SessionRow.outcome,
                    SessionRow.metrics)
            sessions = [dict(id=r[0], task=r[1], scene=r[2], status=r[3], outcome=r[4], metrics=r[5] or {})
                        for r in s.execute(_filtered(select(*cols), where).order_by(SessionRow.created_at))]
            q = (select(EventRow.session_id, EventRow.data).join(SessionRow, SessionRow.id == EventRow.session_id)
                 .where(EventRow.kind == "ack"))
            acks = []
            for sid, data in s.execute(_filtered(q, where)):
                data = data or {}
                acks.append(dict(session_id=sid, latency_s=data.get("latency_s", data.get("latency")),
                                 source=data.get("source")))
            return sessions, acks

    def get_session(self, session_id: str) -> dict | None:
        with Session(self.engine) as s:
            row = s.get(SessionRow, session_id)
            return None if row is None else self._session_dict(row)

    def events(self, session_id: str, *, kinds: list[str] | None = None, after_seq: int = 0,
               limit: int = 10000) -> list[dict]:
        with Session(self.engine) as s:  # plain rows, not ORM objects: a long timeline reads faster
            q = (select(EventRow.seq, EventRow.kind, EventRow.t, EventRow.wall_time, EventRow.step_id, EventRow.data)
                 .where(EventRow.session_id == session_id, EventRow.seq > after_seq))
            if kinds:
                q = q.where(EventRow.kind.in_(kinds))
            rows = s.execute(q.order_by(EventRow.seq).limit(limit)).all()
            return [dict(seq=r[0], kind=r[1], t=r[2], wall_time=r[3].isoformat(), step_id=r[4], data=r[5])
                    for r in rows]

    def frames(self, session_id: str) -> list[dict]:
        with Session(self.engine) as s:
            rows = s.scalars(select(FrameRow).where(FrameRow.session_id == session_id)
                             .order_by(FrameRow.id)).all()
            return [dict(id=r.id, event_seq=r.event_seq, name=r.name, media_type=r.media_type, t=r.t,
                         path=r.path) for r in rows]

    def frame_file(self, session_id: str, frame_id: int) -> tuple[Path, str] | None:
        with Session(self.engine) as s:
            r = s.get(FrameRow, frame_id)
            if r is None or r.session_id != session_id:
                return None
            return self.data_dir / r.path, r.media_type

    def recording_file(self, session_id: str) -> Path | None:
        row = self.get_session(session_id)
        if row is None or not row["recording_path"]:
            return None
        return self.data_dir / row["recording_path"]

    @staticmethod
    def _session_dict(r: SessionRow) -> dict:
        return dict(id=r.id, task=r.task, scene=r.scene, seed=r.seed, versions=r.versions or {},
                    created_at=r.created_at.isoformat(),
                    ended_at=r.ended_at.isoformat() if r.ended_at else None,
                    status=r.status, outcome=r.outcome, metrics=r.metrics or {},
                    recording_path=r.recording_path)


@dataclass(frozen=True, kw_only=True)
class SessionFilter:
    """Which sessions a listing or the analytics cover: the gesture (``task``), the scene, the
    outcome (``running`` for sessions that have not ended), created at or after ``created_from``
    and before ``created_before`` (UTC). ``None`` matches everything."""

    task: str | None = None
    scene: str | None = None
    outcome: str | None = None
    created_from: dt.datetime | None = None
    created_before: dt.datetime | None = None


def _filtered(q, where: SessionFilter | None):
    if where is None:
        return q
    if where.task is not None:
        q = q.where(SessionRow.task == where.task)
    if where.scene is not None:
        q = q.where(SessionRow.scene == where.scene)
    if where.outcome == "running":
        q = q.where(SessionRow.status == "running")
    elif where.outcome is not None:
        q = q.where(SessionRow.outcome == where.outcome)
    if where.created_from is not None:
        q = q.where(SessionRow.created_at >= where.created_from)
    if where.created_before is not None:
        q = q.where(SessionRow.created_at < where.created_before)
    return q


def sessions_summary(store: SessionStore, session_id: str) -> dict | None:
    """A session with its steps (last state and plan), acknowledgements (source, latency) and
    metrics, built from the append-only events."""
    sess = store.get_session(session_id)
    if sess is None:
        return None
    evs = store.events(session_id, kinds=["step_state", "plan", "ack", "ack_refused", "metrics",
                                          "detection", "session_ended", "estop", "abort"])
    steps: dict[str, dict] = {}
    acks, refused, plans = [], [], []
    last_digest = None
    metrics = dict(sess["metrics"])
    for e in evs:
        d, sid = e["data"], e["step_id"]
        if e["kind"] == "step_state" and sid:
            st = steps.setdefault(sid, {"id": sid, "digest": last_digest, "history": []})
            for k in ("name", "kind", "digest"):
                if k in d:
                    st[k] = d[k]
            st["state"] = d.get("to", d.get("state", st.get("state")))
            if d.get("reason"):
                st["reason"] = d["reason"]
            st["history"].append({"state": st["state"], "t": e["t"]})
        elif e["kind"] == "plan":
            plans.append({"t": e["t"], "step_id": sid, **d})
            last_digest = d.get("digest")
        elif e["kind"] == "ack":
            acks.append({"t": e["t"], "step_id": sid, "source": d.get("source"),
                         "latency_s": d.get("latency_s", d.get("latency")), "digest": d.get("digest")})
        elif e["kind"] == "ack_refused":
            refused.append({"t": e["t"], "step_id": sid, **d})
        elif e["kind"] == "metrics":
            metrics.update({k: v for k, v in d.items() if k != "frames"})
    return {**sess, "steps": list(steps.values()), "plans": plans, "acknowledgements": acks,
            "refused_acknowledgements": refused, "metrics": metrics,
            "frames": [{k: v for k, v in f.items() if k != "path"} for f in store.frames(session_id)]}

