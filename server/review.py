"""Review across sessions: the filters of a listing, and the analytics per gesture and scene.

:func:`parse_filter` turns a request's query (``task``/``gesture``, ``scene``, ``outcome``,
``from``, ``to``) into a :class:`~server.store.SessionFilter`, refusing unknown names and bad values
with :class:`FilterError` (the API answers 422 with its message; nothing is read).

:func:`analytics` aggregates the matching sessions per (gesture, scene) — and per gesture over all
its scenes — into flat rows (the same rows ``?format=csv`` exports, :func:`to_csv`):

- ``sessions``, ``ended``, ``running``, ``succeeded`` (outcome ``done`` or ``completed``),
  ``success_rate`` = succeeded / ended, ``outcomes`` (``outcome:count;…``);
- the acknowledgements' latency (s): ``acks``, ``ack_latency_median_s``, ``ack_latency_p90_s``
  (numpy's linear percentile);
- the gesture's own figures (:data:`GESTURE_FIGURES`; each as ``<name>_mean``, ``<name>_median``
  and ``<name>_n``, over the sessions that recorded it): the visible-background gain of a
  retraction (paper 003, percentage points) and its before/after fractions; a thread grasp's success,
  trials and E3 against ground truth (paper 002, mm); and, for any gesture, every metric whose
  name says it is an error against ground truth (``…_err``, ``…_error``, ``…_err_mm`` …), such as the
  suture parameter errors of paper 001.
"""

from __future__ import annotations

import csv
import datetime as dt
import io
import math
import re
from collections.abc import Iterable, Mapping

import numpy as np

from .store import SessionFilter

#: query names a filtered listing / the analytics accept (``gesture`` is another name of ``task``)
FILTERS = ("task", "gesture", "scene", "outcome", "from", "to")
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.:-]{0,127}")
_OUTCOME = re.compile(r"[a-z][a-z0-9_]{0,63}")
#: outcomes that count as a success
SUCCESS = frozenset({"done", "completed"})

#: the gesture's own figures: (name in the rows, metric key, unit, what it is)
GESTURE_FIGURES: dict[str, tuple[tuple[str, str, str, str], ...]] = {
    "retraction": (
        ("visible_gain_whole_pp", "gain_whole_pp", "pp", "visible background gain, whole image (paper 003)"),
        ("visible_gain_roi_pp", "gain_roi_pp", "pp", "visible background gain, central ROI (paper 003)"),
        ("visible_before_whole", "visible_before_whole", "fraction", "visible background before, whole image"),
        ("visible_after_whole", "visible_after_whole", "fraction", "visible background after, whole image"),
        ("visible_before_roi", "visible_before_roi", "fraction", "visible background before, central ROI"),
        ("visible_after_roi", "visible_after_roi", "fraction", "visible background after, central ROI"),
    ),
    "thread-grasp": (
        ("grasp_success", "grasped", "fraction", "sessions whose grasp SIMI confirmed a grasp (paper 002)"),
        ("trials", "trials", "", "grasp trials tried (paper 002 Alg. 2)"),
        ("e3_mm", "e3_mm", "mm", "E3: grasp point vs ground truth (paper 002)"),
        ("grasp_time_s", "grasp_time_s", "s", "click to confirmed grasp"),
    ),
}
#: a metric that is an error against ground truth (any gesture): its mean, median and count are reported
ERROR_METRIC = re.compile(r"(^|_)(err|error|errors)(_[a-z0-9]+)?$")
_COMMON = ("task", "scene", "scope", "sessions", "ended", "running", "succeeded", "success_rate", "outcomes",
           "acks", "ack_latency_median_s", "ack_latency_p90_s")


class FilterError(ValueError):
    """A query the listing or the analytics refuse (the message says which name or value and why)."""


def _time(name: str, text: str, *, end: bool) -> dt.datetime:
    """An ISO 8601 date or date-time as UTC. A date alone means its whole day: ``from`` its start,
    ``to`` the start of the next day (exclusive)."""
    if len(text) > 40:
        raise FilterError(f"{name}: at most 40 characters (an ISO 8601 date YYYY-MM-DD or date-time)")
    try:
        if re.fullmatch(r"\d{4}-\d{2}-\d{2}", text):
            day = dt.date.fromisoformat(text)
            t = dt.datetime(day.year, day.month, day.day, tzinfo=dt.timezone.utc)
            return t + dt.timedelta(days=1) if end else t
        t = dt.datetime.fromisoformat(text.replace("Z", "+00:00").replace("z", "+00:00"))
        if t.tzinfo is None:
            t = t.replace(tzinfo=dt.timezone.utc)
        return t.astimezone(dt.timezone.utc)
    except (ValueError, OverflowError):
        raise FilterError(f"{name}: {text[:40]!r} is not an ISO 8601 date (YYYY-MM-DD) or date-time "
                          "(YYYY-MM-DDTHH:MM[:SS][+HH:MM], UTC when no offset is given)") from None


def parse_filter(query: Iterable[tuple[str, str]], *, also: Iterable[str] = ()) -> SessionFilter:
    """The :class:`SessionFilter` of a query's ``(name, value)`` pairs. Names in ``also`` (e.g. the
    paging's ``offset``/``limit``) are left to the caller; any other unknown name, a repeated
    name, or a bad value raises :class:`FilterError`."""
    allowed = set(FILTERS) | set(also)
    pairs = list(query)
    unknown = sorted({k for k, _ in pairs if k not in allowed})
    if unknown:
        shown = ", ".join(repr(k[:40]) for k in unknown[:10])
        raise FilterError(f"unknown filter{'s' if len(unknown) > 1 else ''} {shown}; "
                          f"known: {', '.join(sorted(allowed))}")
    got: dict[str, str] = {}
    for k, v in pairs:
        if k in got and k in FILTERS:
            raise FilterError(f"{k}: given more than once")
        got[k] = v
    task = got.get("task")
    if "gesture" in got:
        if task is not None and task != got["gesture"]:
            raise FilterError("gesture and task name the same filter and differ")
        task = got["gesture"]
    for k, v in (("task", task), ("scene", got.get("scene"))):
        if v is not None and not _NAME.fullmatch(v):
            raise FilterError(f"{k}: 1–128 characters of A–Z, a–z, 0–9, '_', '.', ':' and '-' "
                              "(starting with a letter or digit)")
    outcome = got.get("outcome")
    if outcome is not None and not _OUTCOME.fullmatch(outcome):
        raise FilterError("outcome: 1–64 characters of a–z, 0–9 and '_' (e.g. done, failed, aborted, running)")
    start = _time("from", got["from"], end=False) if "from" in got else None
    stop = _time("to", got["to"], end=True) if "to" in got else None
    if start is not None and stop is not None and start >= stop:
        raise FilterError(f"from ({got['from'][:40]}) must be before to ({got['to'][:40]})")
    return SessionFilter(task=task, scene=got.get("scene"), outcome=outcome, created_from=start, created_before=stop)


def _number(v) -> float | None:
    if isinstance(v, bool):
        return float(v)
    if isinstance(v, (int, float)) and math.isfinite(float(v)):
        return float(v)
    return None


def _stats(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    a = np.asarray(values, dtype=float)
    return float(a.mean()), float(np.median(a))


def _figures_of(task: str, metrics_list: list[Mapping]) -> dict[str, tuple[str, str, str]]:
    """Row name → (metric key, unit, description) of the figures reported for these sessions."""
    out = {name: (key, unit, what) for name, key, unit, what in GESTURE_FIGURES.get(task, ())}
    known = {key for key, _, _ in out.values()}
    for m in metrics_list:
        for k, v in m.items():
            if k not in known and k not in out and ERROR_METRIC.search(k) and _number(v) is not None:
                unit = "mm" if k.endswith("_mm") else "deg" if k.endswith("_deg") else "rad" if k.endswith("_rad") else ""
                out[k] = (k, unit, f"{k} (error against ground truth)")
    return out


def _row(task: str, scene: str | None, sessions: list[dict], latencies: list[float]) -> tuple[dict, dict]:
    ended = [s for s in sessions if s["status"] != "running"]
    ok = sum(1 for s in ended if s["outcome"] in SUCCESS)
    counts: dict[str, int] = {}
    for s in sessions:
        key = "running" if s["status"] == "running" else (s["outcome"] or "ended")
        counts[key] = counts.get(key, 0) + 1
    lat = np.asarray(latencies, dtype=float)
    row = {"task": task, "scene": scene, "scope": "scene" if scene is not None else "gesture",
           "sessions": len(sessions), "ended": len(ended), "running": len(sessions) - len(ended), "succeeded": ok,
           "success_rate": ok / len(ended) if ended else None,
           "outcomes": ";".join(f"{k}:{counts[k]}" for k in sorted(counts)),
           "acks": int(lat.size),
           "ack_latency_median_s": float(np.median(lat)) if lat.size else None,
           "ack_latency_p90_s": float(np.percentile(lat, 90)) if lat.size else None}
    figures = _figures_of(task, [s["metrics"] for s in sessions])
    for name, (key, _unit, _what) in figures.items():
        vals = [x for x in (_number(s["metrics"].get(key)) for s in sessions) if x is not None]
        mean, median = _stats(vals)
        row.update({f"{name}_mean": mean, f"{name}_median": median, f"{name}_n": len(vals)})
    return row, figures


def analytics(sessions: list[dict], acks: list[dict]) -> dict:
    """Rows per (gesture, scene) and per gesture (``scope``), with a description of every column
    (name, unit); see the module docstring. ``sessions``/``acks`` as
    :meth:`server.store.SessionStore.analytics_input` returns them."""
    lat_of: dict[str, list[float]] = {}
    for a in acks:
        v = _number(a.get("latency_s"))
        if v is not None and not isinstance(a.get("latency_s"), bool):
            lat_of.setdefault(a["session_id"], []).append(v)
    groups: dict[tuple[str, str | None], list[dict]] = {}
    for s in sessions:
        groups.setdefault((s["task"], s["scene"]), []).append(s)
        groups.setdefault((s["task"], None), []).append(s)
    rows, units = [], {}
    for (task, scene) in sorted(groups, key=lambda k: (k[0], k[1] is None, k[1] or "")):
        members = groups[(task, scene)]
        row, figures = _row(task, scene, members, [x for s in members for x in lat_of.get(s["id"], [])])
        rows.append(row)
        for name, (_key, unit, what) in figures.items():
            units.setdefault(name, (unit, what))
    columns = [{"name": c, "unit": "s" if c.endswith("_s") else "fraction" if c == "success_rate" else ""}
               for c in _COMMON]
    for name, (unit, what) in units.items():
        for suffix, d in (("mean", "mean"), ("median", "median"), ("n", "sessions that recorded it")):
            columns.append({"name": f"{name}_{suffix}", "unit": unit if suffix != "n" else "",
                            "description": f"{what}: {d}"})
    return {"data": rows, "count": len(rows), "columns": columns}


def to_csv(result: dict) -> str:
    """The analytics rows as CSV: one header line (the column names), one line per row; an empty
    cell where a row has no such figure."""
    names = [c["name"] for c in result["columns"]]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    for row in result["data"]:
        w.writerow(["" if row.get(n) is None else (repr(row[n]) if isinstance(row[n], float) else row[n])
                    for n in names])
    return buf.getvalue()
