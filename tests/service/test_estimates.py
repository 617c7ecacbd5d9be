"""POST /v1/fields:estimate: tracks as JSON or files become stored fields."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest

from tests.service.conftest import assert_problem, field_body

DATA = Path(__file__).resolve().parents[3] / "shared" / "data" / "pedestrians"


def lane_tracks(count=12, speed=1.0):
    tracks = []
    for k in range(count):
        y = 1.0 + 0.5 * (k % 6)
        direction = 1 if k < count // 2 else -1
        x0 = 1.0 if direction > 0 else 9.0
        t = [0.4 * i for i in range(20)]
        tracks.append({"id": f"p{k}", "t": t, "x": [x0 + direction * speed * ti for ti in t],
                       "y": [y] * 20})
    return tracks


def test_json_tracks_become_a_stored_field(client):
    body = {"tracks": lane_tracks(), "cell_size": 0.5, "name": "lanes",
            "bounds": [0, 0, 10, 5]}
    r = client.post("/v1/fields:estimate", json=body)
    assert r.status_code == 201, r.text
    out = r.json()
    assert out["name"] == "lanes" and out["bounds"] == [0, 0, 10, 5]
    assert out["estimate"]["tracks"] == 12 and out["estimate"]["velocity_samples"] == 12 * 19
    again = client.post("/v1/fields:estimate", json=body)
    assert again.status_code == 200 and again.json()["id"] == out["id"]
    grids = client.get(f"/v1/fields/{out['id']}", params={"include": "grids"}).json()
    assert len(grids["support"]) == len(grids["density"])
    plan = client.post(f"/v1/fields/{out['id']}/plan",
                       json={"start": [1, 4.5], "goal": [9, 4.5], "roadmap": {"samples": 500}})
    assert plan.status_code == 200, plan.text


@pytest.mark.parametrize("tracks, pointer, words", [
    ([{"id": 1, "t": [0], "x": [1], "y": [1]}], "/tracks/0", "at least 2"),
    ([{"id": 1, "t": [0, 0], "x": [1, 2], "y": [1, 1]}], "/tracks/0", "same time"),
    ([{"id": 1, "t": [1, 0], "x": [1, 2], "y": [1, 1]}], "/tracks/0", "not increasing"),
    ([{"id": 1, "t": [0, 1], "x": [1, 2], "y": [1]}], "/tracks/0", "same length"),
])
def test_bad_tracks_get_422_naming_the_track(client, tracks, pointer, words):
    p = assert_problem(client.post("/v1/fields:estimate", json={"tracks": tracks}), 422,
                       "invalid_tracks", pointer)
    assert words in p["detail"]
    assert client.get("/v1/fields").json()["items"] == []


def test_nan_and_unknown_keys_are_rejected(client):
    raw = '{"tracks": [{"id": 1, "t": [0, 1], "x": [1, NaN], "y": [1, 1]}]}'
    r = client.post("/v1/fields:estimate", content=raw,
                    headers={"content-type": "application/json"})
    assert_problem(r, 422, "validation_error", "/tracks/0/x/1")
    p = assert_problem(client.post("/v1/fields:estimate", json={
        "tracks": lane_tracks(2), "colour": "red"}), 422, "validation_error", "/colour")
    assert "colour" in p["detail"] or "Extra" in p["detail"]


def test_files_csv_and_frames(client):
    csv = "time_s,person,x_m,y_m\n0,a,1,1\n0.5,a,1.5,1\n1.0,a,2,1\n0,b,5,3\n0.5,b,4.5,3\n"
    r = client.post("/v1/fields:estimate?cell_size=0.5&name=csv", content=csv,
                    headers={"content-type": "text/csv"})
    assert r.status_code == 201, r.text
    assert_problem(client.post("/v1/fields:estimate", content="t,x,y\n0,1,1\n",
                               headers={"content-type": "text/csv"}), 422, "invalid_tracks")
    frames = "0 1 1.0 1.0\n10 1 1.4 1.0\n20 1 1.8 1.0\n"
    assert_problem(client.post("/v1/fields:estimate", content=frames,
                               headers={"content-type": "text/plain"}), 422,
                   pointer="/frame_interval")
    ok = client.post("/v1/fields:estimate?frame_interval=0.4", content=frames,
                     headers={"content-type": "text/plain"})
    assert ok.status_code == 201, ok.text
    assert_problem(client.post("/v1/fields:estimate", content=b"\x00",
                               headers={"content-type": "image/png"}), 415)


BOM = "\ufeff".encode()  # EF BB BF: how spreadsheets and Windows editors start UTF-8 text

#: The same four tracks in every text form an estimate takes: (content type, query, body).
TEXT_FORMS = {
    "csv": ("text/csv", {}, "id,t,x,y\n" + "".join(
        f"{k},{0.4 * i:g},{1 + 0.5 * i:g},{1 + k:g}\n" for k in range(4) for i in range(6))),
    "csv-headerless": ("text/csv", {"header": "false"}, "".join(
        f"{0.4 * i:g},{k},{1 + 0.5 * i:g},{1 + k:g}\n" for k in range(4) for i in range(6))),
    "frames": ("text/plain", {"frame_interval": 0.4}, "".join(
        f"{10 * i} {k} {1 + 0.5 * i:g} {1 + k:g}\n" for k in range(4) for i in range(6))),
    "json": ("application/json", {}, json.dumps({"tracks": [
        {"id": k, "t": [0.4 * i for i in range(6)], "x": [1 + 0.5 * i for i in range(6)],
         "y": [1.0 + k] * 6} for k in range(4)]})),
}


@pytest.mark.parametrize("form", TEXT_FORMS)
def test_text_starting_with_a_byte_order_mark_estimates_the_same_field(client, form):
    """A UTF-8 byte-order mark before the text is an encoding mark, not data: the upload
    is accepted and gives the field the same text without it gives (same id)."""
    kind, query, text = TEXT_FORMS[form]
    query = {"cell_size": 0.5} | query
    headers = {"content-type": kind}
    marked = client.post("/v1/fields:estimate", params=query, content=BOM + text.encode(),
                         headers=headers)
    assert marked.status_code == 201, marked.text
    plain = client.post("/v1/fields:estimate", params=query, content=text.encode(),
                        headers=headers)
    assert plain.status_code == 200, plain.text
    assert plain.json()["id"] == marked.json()["id"]


def test_a_field_upload_starting_with_a_byte_order_mark_is_the_same_field(client):
    """JSON text may start with a byte-order mark (RFC 8259 8.1 lets a parser ignore it)."""
    body = json.dumps(field_body("blob", name="marked")).encode()
    marked = client.post("/v1/fields", content=BOM + body,
                         headers={"content-type": "application/json"})
    assert marked.status_code == 201, marked.text
    plain = client.post("/v1/fields", content=body, headers={"content-type": "application/json"})
    assert plain.status_code == 200 and plain.json()["id"] == marked.json()["id"]
    plan = json.dumps({"start": [1, 1], "goal": [9, 9], "roadmap": {"samples": 300}}).encode()
    r = client.post(f"/v1/fields/{marked.json()['id']}/plan", content=BOM + plan,
                    headers={"content-type": "application/json"})
    assert r.status_code == 200, r.text


@pytest.mark.skipif(not DATA.exists(), reason=f"pedestrian data not found at {DATA}")
def test_a_real_scene_file(make_client):
    client = make_client(max_grid_cells=10_000)
    text = (DATA / "zara1" / "crowds_zara01.txt").read_text()
    r = client.post("/v1/fields:estimate?frame_interval=0.4&name=zara1", content=text,
                    headers={"content-type": "text/plain"})
    assert r.status_code == 201, r.text
    est = r.json()["estimate"]
    assert est["tracks"] == 148 and est["bandwidth"] > 0


# -- observation time: pooled sessions -----------------------------------------------------
SEVEN_HOURS = 7 * 3600.0


def later(tracks, seconds, prefix):
    return [dict(t, id=f"{prefix}{t['id']}", t=[ti + seconds for ti in t["t"]])
            for t in tracks]


def density(client, out):
    grids = client.get(f"/v1/fields/{out['id']}", params={"include": "grids"}).json()
    return np.asarray(grids["density"])


def test_the_same_tracks_twice_seven_hours_apart_give_the_same_density(client):
    body = {"cell_size": 0.5, "bounds": [0, 0, 10, 5], "bandwidth": 1.0}
    once = client.post("/v1/fields:estimate", json=body | {"tracks": lane_tracks()})
    twice = client.post("/v1/fields:estimate", json=body | {
        "tracks": lane_tracks() + later(lane_tracks(), SEVEN_HOURS, "copy-")})
    assert once.status_code == 201 and twice.status_code == 201, twice.text
    a, b = once.json()["estimate"], twice.json()["estimate"]
    assert a["duration"] == pytest.approx(8.0)
    np.testing.assert_allclose(a["observed"], [[-0.2, 7.8]])
    assert b["duration"] == pytest.approx(16.0)
    np.testing.assert_allclose(b["observed"], [[-0.2, 7.8], [SEVEN_HOURS - 0.2,
                                                             SEVEN_HOURS + 7.8]])
    np.testing.assert_allclose(density(client, twice.json()), density(client, once.json()),
                               rtol=1e-9, atol=1e-12)


def test_given_observed_intervals_override_the_inference_over_http(client):
    body = {"cell_size": 0.5, "bounds": [0, 0, 10, 5], "bandwidth": 1.0,
            "tracks": lane_tracks()}
    inferred = client.post("/v1/fields:estimate", json=body).json()
    given = client.post("/v1/fields:estimate", json=body | {
        "observed": [[8.0, 16.0], [-0.2, 7.8]]}).json()
    np.testing.assert_allclose(given["estimate"]["observed"], [[-0.2, 7.8], [8.0, 16.0]])
    assert given["estimate"]["duration"] == pytest.approx(16.0)
    np.testing.assert_allclose(density(client, given), density(client, inferred) / 2,
                               rtol=1e-9, atol=1e-12)


def test_csv_and_frames_files_pool_sessions_and_take_observed_as_query(client):
    rows = [(t, k, x, y) for k, track in enumerate(lane_tracks())
            for t, x, y in zip(track["t"], track["x"], track["y"])]
    session = "".join(f"{t},{k},{x},{y}\n" for t, k, x, y in rows)
    copy = "".join(f"{t + SEVEN_HOURS},{k},{x},{y}\n" for t, k, x, y in rows)
    query = "cell_size=0.5&bandwidth=1.0&header=false"
    csv = {"content-type": "text/csv"}
    once = client.post(f"/v1/fields:estimate?{query}", content=session, headers=csv).json()
    twice = client.post(f"/v1/fields:estimate?{query}", content=session + copy,
                        headers=csv).json()
    assert len(twice["estimate"]["observed"]) == 2
    np.testing.assert_allclose(density(client, twice), density(client, once), rtol=1e-9,
                               atol=1e-12)
    # A max_gap longer than the pause bridges it; given intervals override the inference.
    bridged = client.post(f"/v1/fields:estimate?{query}&max_gap=1e9", content=session + copy,
                        headers=csv).json()
    assert bridged["estimate"]["duration"] == pytest.approx(SEVEN_HOURS + 8.0)
    given = client.post(f"/v1/fields:estimate?{query}&observed=-0.2,7.8&observed="
                        f"{SEVEN_HOURS - 0.2},{SEVEN_HOURS + 7.8}&observed=100,108",
                        content=session + copy, headers=csv).json()
    assert given["estimate"]["duration"] == pytest.approx(24.0)
    np.testing.assert_allclose(density(client, given), density(client, once) * 2 / 3,
                               rtol=1e-9, atol=1e-12)
    # ETH/UCY frames: the same file again 7 hours later (0.4 s per 10 frame ids).
    frames = "".join(f"{round(t / 0.4) * 10} {k} {x} {y}\n" for t, k, x, y in rows)
    later_frames = "".join(f"{round((t + SEVEN_HOURS) / 0.4) * 10} {k} {x} {y}\n"
                           for t, k, x, y in rows)
    plain = {"content-type": "text/plain"}
    query = "cell_size=0.5&bandwidth=1.0&frame_interval=0.4"
    f1 = client.post(f"/v1/fields:estimate?{query}", content=frames, headers=plain).json()
    f2 = client.post(f"/v1/fields:estimate?{query}", content=frames + later_frames,
                     headers=plain).json()
    assert f2["estimate"]["duration"] == pytest.approx(2 * f1["estimate"]["duration"])
    np.testing.assert_allclose(density(client, f2), density(client, f1), rtol=1e-9,
                               atol=1e-12)


@pytest.mark.parametrize("observed, code, pointer", [
    ([[1.0, 0.0]], "validation_error", "/observed/0"),
    ([[0.0, 1.0], [2.0]], "validation_error", "/observed/1"),
    ([], "validation_error", "/observed"),
    ([[0.0, 1.0]] * 10_001, "validation_error", "/observed"),
    ([[500.0, 600.0]], "invalid_tracks", "/observed"),
])
def test_bad_observed_intervals_are_422_with_a_pointer(client, observed, code, pointer):
    body = {"tracks": lane_tracks(), "observed": observed}
    assert_problem(client.post("/v1/fields:estimate", json=body), 422, code, pointer)


@pytest.mark.parametrize("query, code", [("observed=abc", "validation_error"),
                                         ("observed=1,2,3", "validation_error"),
                                         ("observed=5,1", "invalid_parameter"),
                                         ("observed=0,inf", "invalid_parameter"),
                                         ("max_gap=0", "validation_error")])
def test_bad_observed_query_parameters_are_422(client, query, code):
    csv = "t,id,x,y\n0,a,1,1\n0.5,a,1.5,1\n1.0,a,2,1\n"
    assert_problem(client.post(f"/v1/fields:estimate?{query}", content=csv,
                               headers={"content-type": "text/csv"}), 422, code)


# -- cost bounds and cancellation -----------------------------------------------------------
@pytest.mark.parametrize("bandwidth", [5e-324, 1e-10, 0.04])
def test_tiny_bandwidths_are_422_naming_the_minimum(client, bandwidth):
    body = {"tracks": lane_tracks(), "cell_size": 0.5, "bounds": [0, 0, 10, 5],
            "bandwidth": bandwidth}
    p = assert_problem(client.post("/v1/fields:estimate", json=body), 422,
                       "invalid_parameter", "/bandwidth")
    assert "0.05 m" in p["detail"]
    assert client.get("/v1/fields").json()["items"] == []


def test_a_wide_kernel_is_413_naming_the_limit_and_what_to_change(make_client):
    client = make_client(max_kernel_work=10_000)
    body = {"tracks": lane_tracks(), "cell_size": 0.5, "bounds": [0, 0, 15, 15],
            "bandwidth": 10.0}  # 31 x 31 cells, kernel radius 80 cells
    p = assert_problem(client.post("/v1/fields:estimate", json=body), 413, "limit_exceeded",
                       "/bandwidth")
    assert p["limit"] == "grid cells x kernel radius (cells)"
    assert p["maximum"] == 10_000 and p["actual"] == 31 * 31 * 80
    assert "cell_size" in p["detail"] and "bounds" in p["detail"]
    body["bandwidth"] = 1.0  # radius 8 cells: 7,688
    assert client.post("/v1/fields:estimate", json=body).status_code == 201


def test_an_estimate_answered_504_stops_its_thread(make_client, monkeypatch, allow_5xx):
    """Python cannot kill a thread: the pool cancels the estimate's token when it answers
    504, and the estimate stops at its next smoothing instead of running on for nobody."""
    import core.estimate.tracks
    from core import CancelledError

    client = make_client(request_timeout=0.3)
    smoothing, answered, stopped = threading.Event(), threading.Event(), threading.Event()
    calls, outcome = [], []
    real_moments = core.estimate.tracks._moments

    def moments(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:  # hold the first smoothing until the client has its 504
            smoothing.set()
            assert answered.wait(30), "the 504 never came"
        try:
            result = real_moments(*args, **kwargs)
        except BaseException as exc:
            outcome.append(exc)
            stopped.set()
            raise
        return result

    monkeypatch.setattr(core.estimate.tracks, "_moments", moments)
    body = {"tracks": lane_tracks(), "cell_size": 0.5, "bounds": [0, 0, 10, 5]}  # CV: 41 runs
    r = client.post("/v1/fields:estimate", json=body)
    assert smoothing.is_set()
    assert_problem(r, 504, "timeout")
    answered.set()
    assert stopped.wait(30), "the estimate ran on after its 504"
    assert isinstance(outcome[0], CancelledError) and len(calls) == 1
    assert client.get("/v1/fields").json()["items"] == []
