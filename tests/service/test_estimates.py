"""POST /v1/fields:estimate: tracks as JSON or files become stored fields."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from tests.service.conftest import assert_problem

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


@pytest.mark.skipif(not DATA.exists(), reason=f"pedestrian data not found at {DATA}")
def test_a_real_scene_file(make_client):
    client = make_client(max_grid_cells=10_000)
    text = (DATA / "zara1" / "crowds_zara01.txt").read_text()
    r = client.post("/v1/fields:estimate?frame_interval=0.4&name=zara1", content=text,
                    headers={"content-type": "text/plain"})
    assert r.status_code == 201, r.text
    est = r.json()["estimate"]
    assert est["tracks"] == 148 and est["bandwidth"] > 0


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
    import core.estimate
    from core import CancelledError

    client = make_client(request_timeout=0.3)
    smoothing, answered, stopped = threading.Event(), threading.Event(), threading.Event()
    calls, outcome = [], []
    real_moments = core.estimate._moments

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

    monkeypatch.setattr(core.estimate, "_moments", moments)
    body = {"tracks": lane_tracks(), "cell_size": 0.5, "bounds": [0, 0, 10, 5]}  # CV: 41 runs
    r = client.post("/v1/fields:estimate", json=body)
    assert smoothing.is_set()
    assert_problem(r, 504, "timeout")
    answered.set()
    assert stopped.wait(30), "the estimate ran on after its 504"
    assert isinstance(outcome[0], CancelledError) and len(calls) == 1
    assert client.get("/v1/fields").json()["items"] == []
