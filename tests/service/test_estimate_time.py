"""POST /v1/fields:estimate with ``slice`` (and ``period``): time-dependent fields from
tracks, through HTTP and ``crowdpath estimate --slice``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from service.cli import main as cli_main
from tests.service.conftest import assert_problem

BOUNDS = [0, 0, 10, 5]


def crossing_tracks(seconds: float = 200.0, swap_at: float | None = None,
                    every: float = 1.0) -> list[dict]:
    """Walkers entering every ``every`` s on two lanes (y = 1.5 and 3.5), 1 m/s across
    x in [1, 9] and sampled every 0.4 s; the lower lane flows +x and the upper -x, both
    reversed for walkers entering after ``swap_at`` s."""
    tracks = []
    for k in range(int(seconds / every)):
        start = k * every
        for lane, y in enumerate((1.5, 3.5)):
            direction = 1 if lane == 0 else -1
            if swap_at is not None and start >= swap_at:
                direction = -direction
            t = [start + 0.4 * i for i in range(21)]
            x0 = 1.0 if direction > 0 else 9.0
            tracks.append({"id": f"w{k}-{lane}", "t": t,
                           "x": [x0 + direction * 0.4 * i for i in range(21)],
                           "y": [y + 0.05 * np.sin(k + i) for i in range(21)]})
    return tracks


def grids_of(client, field_id: str) -> dict:
    r = client.get(f"/v1/fields/{field_id}", params={"include": "grids"})
    assert r.status_code == 200, r.text
    return r.json()


def node(bounds, shape, x, y):
    ny, nx = shape
    return (round((y - bounds[1]) / (bounds[3] - bounds[1]) * (ny - 1)),
            round((x - bounds[0]) / (bounds[2] - bounds[0]) * (nx - 1)))


def test_tracks_stationary_in_time_give_slices_equal_to_the_static_estimate(client):
    # From 10 s on the stream is steady (before, the first walkers are still on their way).
    body = {"tracks": crossing_tracks(), "cell_size": 0.5, "bounds": BOUNDS,
            "bandwidth": 0.75, "window": [10, 200]}
    static = client.post("/v1/fields:estimate", json=body)
    timed = client.post("/v1/fields:estimate", json=body | {"slice": 50})
    assert static.status_code == 201 and timed.status_code == 201, timed.text
    est = timed.json()["estimate"]
    assert est["slice"] == 47.5  # 190 s observed: 4 windows
    assert len(est["slices"]) == 4 and all(s["fallback"] is None for s in est["slices"])
    assert est["static_bandwidth"] == est["bandwidth"] == 0.75
    assert timed.json()["time_range"] == [est["slices"][0]["time"], est["slices"][-1]["time"]]
    s, t = grids_of(client, static.json()["id"]), grids_of(client, timed.json()["id"])
    assert len(t["times"]) == 4 and np.asarray(t["density"]).shape == (4, 11, 21)
    assert np.asarray(t["support"]).shape == (4, 11, 21)
    inner = (slice(2, 9), slice(4, 17))  # away from the lanes' ends and the bounds
    # (between the lanes a window that cuts tracks at its ends tips the mix by ~0.06 m/s)
    for name, atol in (("velocity_x", 0.1), ("velocity_y", 0.05), ("density", 0.02)):
        ref = np.asarray(s[name])[inner]
        for k in range(4):
            np.testing.assert_allclose(np.asarray(t[name])[k][inner], ref, atol=atol,
                                       err_msg=f"{name}, slice {k}")


def test_lanes_that_swap_halfway_are_recovered_with_their_direction_in_each_half(client):
    body = {"tracks": crossing_tracks(seconds=200, swap_at=100), "cell_size": 0.5,
            "bounds": BOUNDS, "slice": 50}
    r = client.post("/v1/fields:estimate", json=body)
    assert r.status_code == 201, r.text
    g = grids_of(client, r.json()["id"])
    times, vx = np.asarray(g["times"]), np.asarray(g["velocity_x"])
    lower, upper = node(BOUNDS, vx.shape[1:], 5, 1.5), node(BOUNDS, vx.shape[1:], 5, 3.5)
    assert len(times) == 4
    for k, t in enumerate(times):
        sign = 1 if t < 100 else -1
        assert vx[k][lower] == pytest.approx(sign, abs=0.15), (k, t)
        assert vx[k][upper] == pytest.approx(-sign, abs=0.15), (k, t)
    # The static field of the same tracks cannot tell: its lanes nearly cancel.
    static = client.post("/v1/fields:estimate", json={k: v for k, v in body.items()
                                                      if k != "slice"}).json()
    svx = np.asarray(grids_of(client, static["id"])["velocity_x"])
    assert abs(svx[lower]) < 0.3 and abs(svx[upper]) < 0.3
    # A plan departing in the first half rides the lower lane east; later, the upper one.
    plans = [client.post(f"/v1/fields/{r.json()['id']}/plan", json={
        "start": [1.5, 2.5], "goal": [8.5, 2.5], "roadmap": {"samples": 800},
        "depart_at": depart}) for depart in (float(times[0]), float(times[-1]))]
    assert all(p.status_code == 200 for p in plans), plans[0].text
    ys = [np.mean(np.asarray(p.json()["path"])[:, 1]) for p in plans]
    assert ys[0] < 2.5 < ys[1]


@pytest.mark.parametrize("value, status, code", [
    (0, 422, "validation_error"), (-10, 422, "validation_error"),
    ("ten", 422, "validation_error"), (1e12, 422, "validation_error"),
    (150, 422, "invalid_parameter"),  # more than half of the 208 s span: one slice
    (0.001, 413, "limit_exceeded"),  # 200,000 slices
    (5e-324, 413, "limit_exceeded"),  # span / slice overflows
])
def test_bad_slice_values_are_refused_naming_slice(client, value, status, code):
    body = {"tracks": crossing_tracks(seconds=200, every=4.0), "cell_size": 0.5,
            "bounds": BOUNDS, "bandwidth": 0.75, "slice": value}
    p = assert_problem(client.post("/v1/fields:estimate", json=body), status, code, "/slice")
    assert "slice" in p["detail"]
    assert client.get("/v1/fields").json()["items"] == []


def test_bad_slice_in_a_file_query_is_named(client):
    csv = "t,id,x,y\n" + "".join(f"{0.4 * i},{k},{1 + 0.4 * i},{1 + k}\n"
                                 for k in range(3) for i in range(20))
    for value in ("0", "-1", "x"):
        assert_problem(client.post("/v1/fields:estimate", params={"slice": value},
                                   content=csv, headers={"content-type": "text/csv"}),
                       422, "validation_error", "/slice")


def test_period_needs_a_slice_and_wraps_the_phase(client):
    tracks = crossing_tracks(seconds=200, every=4.0)
    base = {"cell_size": 0.5, "bounds": BOUNDS, "bandwidth": 0.75}
    p = assert_problem(client.post("/v1/fields:estimate",
                                   json=base | {"tracks": tracks, "period": 400}),
                       422, "invalid_parameter", "/period")
    assert "slice" in p["detail"]
    # The same recording a "day" (400 s) later pools with it by phase.
    later = [t | {"id": t["id"] + "-next", "t": [v + 400 for v in t["t"]]} for t in tracks]
    r = client.post("/v1/fields:estimate",
                    json=base | {"tracks": tracks + later, "slice": 100, "period": 400})
    assert r.status_code == 201, r.text
    out = r.json()
    assert out["period"] == 400 and out["slices"] == 4
    assert out["time_range"] == [50.0, 350.0]
    slices = out["estimate"]["slices"]
    assert slices[0]["tracks"] == 2 * 50  # 50 walkers a day start in [0, 100): both days
    # Phases [300, 400) were never recorded (0.2 s of a sample's half step at most): static.
    assert slices[3]["tracks"] == 0 and slices[3]["fallback"] in ("velocity", "all")
    assert slices[3]["duration"] < 1


def test_csv_file_with_slice_gives_a_time_dependent_field(client):
    tracks = crossing_tracks(seconds=200, swap_at=100, every=2.0)
    csv = "id,t,x,y\n" + "".join(f"{tr['id']},{t},{x},{y}\n" for tr in tracks
                                 for t, x, y in zip(tr["t"], tr["x"], tr["y"]))
    r = client.post("/v1/fields:estimate", params={"slice": 100, "cell_size": 0.5},
                    content=csv, headers={"content-type": "text/csv"})
    assert r.status_code == 201, r.text
    assert r.json()["slices"] == 2 and r.json()["estimate"]["slice"] > 0


def test_cli_estimate_with_slice_writes_an_uploadable_time_dependent_field(client, tmp_path):
    tracks = crossing_tracks(seconds=200, swap_at=100, every=2.0)
    src = tmp_path / "tracks.json"
    src.write_text(json.dumps({"tracks": tracks}))
    out = tmp_path / "field.json"
    assert cli_main(["estimate", str(src), "--out", str(out), "--slice", "50",
                     "--bandwidth", "0.75"]) == 0
    body = json.loads(out.read_text())
    assert len(body["times"]) == 4 and np.asarray(body["velocity_x"]).ndim == 3
    r = client.post("/v1/fields", json=body)
    assert r.status_code == 201, r.text
    assert r.json()["slices"] == 4
    assert cli_main(["estimate", str(src), "--out", str(out), "--period", "400"]) == 2
