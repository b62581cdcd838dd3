"""Issue 14 parts 1–2: filtered, paged session listings and the analytics across sessions, through
HTTP as the reviewer, on a store filled with known sessions (written through the store's own
writer, as a console writes them): the exact figures, the CSV export of the same rows, and bad
input refused with its reason while nothing changes."""

from __future__ import annotations

import csv
import datetime as dt
import io

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import update

from server.app import create_app
from server.store import SessionRow, SessionStore
from tests.api.conftest import OPERATOR, REVIEWER, fake_settings
from tests.api.test_store_postgres import pg_url  # noqa: F401  (the throwaway PostgreSQL server fixture)

UTC = dt.timezone.utc

#: (task, scene, outcome or None = running, ack latencies s, metrics, created day in December 2026)
KNOWN = [
    ("retraction", "flap-left", "done", [1.0, 3.0],
     {"gain_whole_pp": 10.0, "gain_roi_pp": 20.0, "visible_before_whole": 0.5, "visible_after_whole": 0.6}, 1),
    ("retraction", "flap-left", "done", [2.0], {"gain_whole_pp": 20.0, "gain_roi_pp": 30.0}, 2),
    ("retraction", "flap-left", "failed", [5.0], {"gain_whole_pp": -4.0, "gain_roi_pp": 1.0}, 3),
    ("retraction", "flap-left", None, [], {}, 4),
    ("retraction", "flap-right", "aborted", [], {}, 5),
    ("thread-grasp", "thread-a", "done", [0.5], {"grasped": True, "trials": 2, "e3_mm": 1.5}, 6),
    ("thread-grasp", "thread-a", "failed", [1.5, 2.5], {"grasped": False, "trials": 6, "e3_mm": 2.5}, 7),
    ("suturing", "suture-a", "done", [], {"entry_angle_err_deg": 3.0, "depth_err_mm": 0.4}, 8),
    ("suturing", "suture-a", "done", [], {"entry_angle_err_deg": 5.0, "depth_err_mm": 0.6}, 9),
]


@pytest.fixture(scope="module")
def filled(tmp_path_factory):
    """The data dir of a store holding :data:`KNOWN`, and the ids in that order."""
    root = tmp_path_factory.mktemp("review")
    store = SessionStore(root / "data")
    ids = []
    for task, scene, outcome, lats, metrics, _day in KNOWN:
        sid = store.create_session(task=task, scene=scene, seed=1, versions={})
        store.submit_event(sid, kind="session_started", t=0.0, data={})
        for i, lat in enumerate(lats):
            store.submit_event(sid, kind="ack", t=10.0 + i, step_id=f"s{i}",
                               data={"digest": "d", "source": "key:Space", "latency_s": lat})
        if outcome is not None:
            store.submit_event(sid, kind="metrics", t=20.0, data=metrics)
            store.end_session(sid, outcome=outcome, metrics=metrics)
        ids.append(sid)
    store.flush()
    with store.engine.begin() as c:  # known creation days (the store stamps "now")
        for sid, row in zip(ids, KNOWN):
            c.execute(update(SessionRow).where(SessionRow.id == sid)
                      .values(created_at=dt.datetime(2026, 12, row[5], 12, 0, tzinfo=UTC),
                              # another host's console runs the one still running: not recovered here
                              versions={"console": {"host": "another-console", "pid": 1}}))
    store.close()
    return root, ids


@pytest.fixture(scope="module")
def reviewer(filled):
    root, _ = filled
    app = create_app(fake_settings(root))
    with TestClient(app, headers=REVIEWER) as c:
        yield c


def rows_by(body):
    return {(r["task"], r["scene"]): r for r in body["data"]}


def test_analytics_exact_figures_per_gesture_and_scene(reviewer):
    r = reviewer.get("/api/v1/analytics")
    assert r.status_code == 200, r.text
    rows = rows_by(r.json())
    left = rows[("retraction", "flap-left")]
    assert (left["sessions"], left["ended"], left["running"], left["succeeded"]) == (4, 3, 1, 2)
    assert left["success_rate"] == pytest.approx(2 / 3)
    assert left["acks"] == 4
    assert left["ack_latency_median_s"] == pytest.approx(2.5)            # of 1, 2, 3, 5
    assert left["ack_latency_p90_s"] == pytest.approx(3 + 0.7 * 2)       # linear: index 2.7
    assert left["visible_gain_whole_pp_mean"] == pytest.approx(26 / 3)
    assert left["visible_gain_whole_pp_median"] == pytest.approx(10.0)
    assert left["visible_gain_whole_pp_n"] == 3
    assert left["visible_gain_roi_pp_mean"] == pytest.approx(17.0)
    assert left["visible_before_whole_mean"] == pytest.approx(0.5) and left["visible_before_whole_n"] == 1
    assert left["outcomes"] == "done:2;failed:1;running:1"
    allr = rows[("retraction", None)]
    assert allr["scope"] == "gesture" and allr["sessions"] == 5 and allr["success_rate"] == pytest.approx(0.5)
    assert rows[("retraction", "flap-right")]["ack_latency_median_s"] is None
    th = rows[("thread-grasp", "thread-a")]
    assert th["success_rate"] == pytest.approx(0.5)
    assert th["ack_latency_median_s"] == pytest.approx(1.5)
    assert th["ack_latency_p90_s"] == pytest.approx(1.5 + 0.8 * 1.0)
    assert th["grasp_success_mean"] == pytest.approx(0.5)
    assert th["trials_mean"] == pytest.approx(4.0) and th["e3_mm_mean"] == pytest.approx(2.0)
    su = rows[("suturing", "suture-a")]   # errors against ground truth, whatever the gesture names them
    assert su["entry_angle_err_deg_mean"] == pytest.approx(4.0) and su["depth_err_mm_mean"] == pytest.approx(0.5)
    assert "visible_gain_whole_pp_mean" not in su
    units = {c["name"]: c["unit"] for c in r.json()["columns"]}
    assert units["depth_err_mm_mean"] == "mm" and units["entry_angle_err_deg_mean"] == "deg"
    assert units["ack_latency_p90_s"] == "s" and units["visible_gain_whole_pp_mean"] == "pp"


def test_analytics_filters_and_csv_of_the_same_rows(reviewer):
    j = reviewer.get("/api/v1/analytics", params={"gesture": "retraction", "from": "2026-12-02", "to": "2026-12-03"})
    assert j.status_code == 200, j.text
    rows = rows_by(j.json())
    assert set(rows) == {("retraction", "flap-left"), ("retraction", None)}
    left = rows[("retraction", "flap-left")]
    assert left["sessions"] == 2 and left["success_rate"] == pytest.approx(0.5)   # days 2 and 3 inclusive
    assert left["ack_latency_median_s"] == pytest.approx(3.5)
    c = reviewer.get("/api/v1/analytics", params={"gesture": "retraction", "from": "2026-12-02", "to": "2026-12-03",
                                                  "format": "csv"})
    assert c.status_code == 200 and c.headers["content-type"].startswith("text/csv")
    table = list(csv.DictReader(io.StringIO(c.text)))
    assert len(table) == len(j.json()["data"])
    assert list(table[0]) == [col["name"] for col in j.json()["columns"]]
    for got, want in zip(table, j.json()["data"]):
        for k, v in want.items():
            if v is None:
                assert got[k] == ""
            elif isinstance(v, float):
                assert float(got[k]) == v
            else:
                assert got[k] == str(v)
    only = rows_by(reviewer.get("/api/v1/analytics", params={"outcome": "done"}).json())
    assert only[("suturing", None)]["sessions"] == 2 and only[("retraction", None)]["success_rate"] == 1.0


def test_listing_filters_and_paging(reviewer, filled):
    _, ids = filled
    r = reviewer.get("/api/v1/sessions", params={"task": "retraction", "limit": 2})
    body = r.json()
    assert r.status_code == 200 and body["count"] == 5
    assert [s["id"] for s in body["data"]] == [ids[4], ids[3]]                 # newest first
    page2 = reviewer.get("/api/v1/sessions", params={"task": "retraction", "limit": 2, "offset": 2}).json()
    assert [s["id"] for s in page2["data"]] == [ids[2], ids[1]]
    assert [s["id"] for s in reviewer.get("/api/v1/sessions", params={"outcome": "running"}).json()["data"]] == [ids[3]]
    got = reviewer.get("/api/v1/sessions", params={"scene": "thread-a", "to": "2026-12-06"}).json()
    assert [s["id"] for s in got["data"]] == [ids[5]]
    got = reviewer.get("/api/v1/sessions", params={"from": "2026-12-08T12:00:00Z"}).json()
    assert {s["id"] for s in got["data"]} == {ids[7], ids[8]}
    got = reviewer.get("/api/v1/sessions", params={"from": "2026-12-08T13:00:00+01:00"}).json()  # = 12:00 UTC
    assert {s["id"] for s in got["data"]} == {ids[7], ids[8]}


@pytest.mark.parametrize("path", ["/api/v1/sessions", "/api/v1/analytics"])
@pytest.mark.parametrize(("params", "says"), [
    ({"colour": "red"}, "unknown filter 'colour'"),
    ({"task": "retraction", "sort": "x", "colour": "y"}, "unknown filters 'colour', 'sort'"),
    ({"from": "yesterday"}, "from: 'yesterday' is not an ISO 8601 date"),
    ({"to": "2026-13-01"}, "to: '2026-13-01' is not an ISO 8601 date"),
    ({"from": "2026-12-05", "to": "2026-12-04"}, "must be before"),
    ({"outcome": "Done!"}, "outcome:"),
    ({"task": "retraction", "gesture": "thread-grasp"}, "differ"),
])
def test_bad_filters_are_refused_with_the_reason(reviewer, path, params, says):
    r = reviewer.get(path, params=params)
    assert r.status_code == 422, r.text
    assert says in str(r.json()["detail"])


@pytest.mark.parametrize("params", [{"offset": -1}, {"limit": 0}, {"limit": 1001}, {"offset": "x"}])
def test_bad_paging_is_refused(reviewer, params):
    r = reviewer.get("/api/v1/sessions", params=params)
    assert r.status_code == 422
    loc = r.json()["detail"][0]["loc"]
    assert loc[-1] == next(iter(params))


def test_reviewer_changes_nothing(reviewer, filled):
    """Every state-changing request of the review's reviewer is refused (403) and the store is as
    it was: sessions, outcomes and events."""
    _, ids = filled
    before = reviewer.get("/api/v1/sessions", params={"limit": 100}).json()
    events = reviewer.get(f"/api/v1/sessions/{ids[0]}/events").json()
    for method, url, body in [
        ("POST", "/api/v1/sessions", {"task": "reach", "scene": "reach-a", "seed": 1}),
        ("POST", f"/api/v1/sessions/{ids[3]}/acknowledge", {"step_id": "s0", "digest": "d"}),
        ("POST", f"/api/v1/sessions/{ids[3]}/abort", {}),
        ("POST", f"/api/v1/sessions/{ids[3]}/click", {"uv": [1, 2]}),
        ("DELETE", f"/api/v1/sessions/{ids[0]}", None),
        ("PUT", f"/api/v1/sessions/{ids[0]}", {"outcome": "done"}),
        ("POST", "/api/v1/analytics", {}),
    ]:
        r = reviewer.request(method, url, json=body)
        assert r.status_code == 403, (method, url, r.status_code)
    assert reviewer.get("/api/v1/sessions", params={"limit": 100}).json() == before
    assert reviewer.get(f"/api/v1/sessions/{ids[0]}/events").json() == events


def test_operator_sees_the_same_analytics(reviewer):
    """The analytics only read: the operator's and the reviewer's answers are the same rows."""
    assert reviewer.get("/api/v1/analytics", headers=OPERATOR).json() == reviewer.get("/api/v1/analytics").json()


def test_an_older_store_gets_the_review_indexes(tmp_path):
    """Migration: a store made before the review indexes existed gets them when opened, its rows kept."""
    from sqlalchemy import inspect

    from server.store import REVIEW_INDEXES

    store = SessionStore(tmp_path)
    sid = store.create_session(task="retraction", scene="flap-left", seed=1, versions={})
    store.close()
    with store.engine.begin() as c:
        for ix in REVIEW_INDEXES:
            c.exec_driver_sql(f"DROP INDEX {ix.name}")
    names = lambda s: {i["name"] for t in ("events", "sessions") for i in inspect(s.engine).get_indexes(t)}  # noqa: E731
    assert not names(store) & {ix.name for ix in REVIEW_INDEXES}
    again = SessionStore(tmp_path)
    try:
        assert {ix.name for ix in REVIEW_INDEXES} <= names(again)
        assert again.get_session(sid)["scene"] == "flap-left"
    finally:
        again.close()


def test_filters_and_analytics_on_postgresql(pg_url, tmp_path):  # noqa: F811
    """The same filters and figures on PostgreSQL (timestamptz comparisons, JSON metrics)."""
    store = SessionStore(tmp_path / "pg", database_url=pg_url)
    try:
        ids = []
        for day, outcome, lat, gain in ((10, "done", 1.0, 10.0), (11, "failed", 3.0, 30.0), (12, "done", 2.0, 20.0)):
            sid = store.create_session(task="retraction", scene=f"pg-{tmp_path.name}"[:100], seed=1, versions={})
            store.submit_event(sid, kind="ack", t=1.0, step_id="approach",
                               data={"digest": "d", "source": "api", "latency_s": lat})
            store.end_session(sid, outcome=outcome, metrics={"gain_whole_pp": gain})
            ids.append((sid, day))
        store.flush()
        with store.engine.begin() as c:
            for sid, day in ids:
                c.execute(update(SessionRow).where(SessionRow.id == sid)
                          .values(created_at=dt.datetime(2026, 11, day, 23, 30, tzinfo=UTC)))
        from server.review import analytics, parse_filter

        scene = f"pg-{tmp_path.name}"[:100]
        where = parse_filter([("scene", scene), ("from", "2026-11-11"), ("to", "2026-11-12T23:59:59+00:00")])
        rows, count = store.list_sessions(where=where)
        assert count == 2 and [r["id"] for r in rows] == [ids[2][0], ids[1][0]]
        # 23:30 UTC on the 10th is 00:30 on the 11th at +01:00: included from 2026-11-11T00:00+01:00
        assert store.list_sessions(where=parse_filter([("scene", scene), ("from", "2026-11-11T00:00:00+01:00")]))[1] == 3
        got = {(r["task"], r["scene"]): r for r in analytics(*store.analytics_input(where))["data"]}
        row = got[("retraction", scene)]
        assert row["success_rate"] == pytest.approx(0.5) and row["ack_latency_median_s"] == pytest.approx(2.5)
        assert row["visible_gain_whole_pp_mean"] == pytest.approx(25.0)
    finally:
        store.close()


def test_bench_store_has_the_sessions_and_events_it_says(tmp_path):
    """``assent bench review`` measures the store it claims: N sessions + one, the big one with
    exactly the asked number of events, read back whole and summarised (steps, acknowledgements)."""
    from server.bench_review import fill
    from server.store import sessions_summary

    store = SessionStore(tmp_path)
    try:
        big, small = fill(store, sessions=30, big_events=777, seed=3)
        assert store.list_sessions(limit=1)[1] == 31
        evs = store.events(big, limit=100000)
        assert len(evs) == 777 and [e["seq"] for e in evs] == list(range(1, 778))
        s = sessions_summary(store, big)
        assert [st["state"] for st in s["steps"]] == ["done"] * len(s["steps"]) and len(s["acknowledgements"]) == len(s["steps"])
        assert len(store.events(small)) < 40
    finally:
        store.close()
