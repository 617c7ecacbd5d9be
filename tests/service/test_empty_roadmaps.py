"""Roadmaps that come out empty, and fields with no area: a 422 saying what to change.

A roadmap with vertices but no edges is a normal outcome of parameters that do not suit a
field (500 samples along a corridor a million metres long lie 2 km apart; r_n is 169 m):
it is refused where it is built, in the server or in a build worker alike, with a problem
naming ``samples`` and the remedies, and no worker dies of it. Bounds whose area underflows
are refused at upload, naming ``/bounds``. The worker's hand-off of a roadmap's arrays takes
zero-size arrays too, whatever a build gives it.
"""

from __future__ import annotations

import json
import os
import socket
import time
import types

import numpy as np
import pytest

from tests.service.conftest import assert_problem, field_body, npz_bytes, plan_body, upload

#: The corridor: 1e6 m x 1 m. 500 samples leave no two within r_n of each other.
STRIP = field_body("uniform", shape=(3, 3), bounds=(0, 0, 1e6, 1))
#: The picture's field of the issue: a billion metres long, a nanometre wide.
NEEDLE = field_body("uniform", shape=(3, 3), bounds=(0, 0, 1e9, 1e-9))


@pytest.fixture(params=[0, 1], ids=["in-process", "worker"])
def builds(request, make_client):
    """A client building in the serving process, then one building in a worker process."""
    return make_client(build_processes=request.param)


def refused_for_no_edges(response, pointer: str) -> dict:
    problem = assert_problem(response, 422, "invalid_parameter", pointer)
    assert "no edges" in problem["detail"] and "samples" in problem["detail"], problem
    assert "radius_factor" in problem["detail"], problem
    return problem


def test_a_plan_on_a_roadmap_without_edges_is_422_saying_what_to_change(builds):
    fid = upload(builds, STRIP)
    r = builds.post(f"/v1/fields/{fid}/plan",
                    json=plan_body((1, 0.5), (9e5, 0.5), samples=500))
    refused_for_no_edges(r, "/roadmap/samples")
    # Nothing died: the same server builds the next roadmap (with the remedy named).
    again = builds.post(f"/v1/fields/{fid}/plan", json=plan_body(
        (1, 0.5), (9e5, 0.5), samples=500, roadmap={"connection": "k_nearest"}))
    assert again.status_code == 200, again.text


def test_a_picture_with_a_plan_on_a_roadmap_without_edges_is_422(builds):
    fid = upload(builds, NEEDLE)
    r = builds.get(f"/v1/fields/{fid}/render.png",
                   params={"start": "1e8,5e-10", "goal": "9e8,5e-10", "samples": 300})
    refused_for_no_edges(r, "/samples")
    assert builds.get(f"/v1/fields/{fid}/render.png").status_code == 200  # no plan: drawn


def test_an_explicit_build_without_edges_fails_with_the_problem(builds):
    fid = upload(builds, STRIP)
    r = builds.post(f"/v1/fields/{fid}/roadmaps", json={"samples": 500})
    if r.status_code in (200, 202):
        job = r.json()
        for _ in range(600):
            job = builds.get(job["href"]).json()
            if job["status"] in ("ready", "failed"):
                break
            time.sleep(0.05)
        assert job["status"] == "failed", job
        assert job["error"]["code"] == "invalid_parameter", job
        assert "no edges" in job["error"]["detail"], job
    else:
        assert_problem(r, 422, "invalid_parameter")


@pytest.mark.parametrize("bounds", [[0, 0, 1e-300, 1e-300], [0, 0, 1, 1e-300],
                                    [0, 0, 5e-324, 1]])
def test_bounds_of_no_area_are_refused_at_upload_naming_them(client, bounds):
    body = field_body("uniform", shape=(3, 3)) | {"bounds": bounds}
    problem = assert_problem(client.post("/v1/fields", json=body), 422, "invalid_field",
                             "/bounds")
    assert "area" in problem["detail"], problem
    arrays = {"bounds": np.asarray(bounds, dtype=np.float64)}
    arrays.update({k: np.asarray(v) for k, v in body.items() if k != "bounds"})
    r = client.post("/v1/fields", content=npz_bytes(arrays),
                    headers={"content-type": "application/octet-stream"})
    assert_problem(r, 422, "invalid_field", "/bounds")
    assert client.get("/v1/fields").json()["items"] == []


def test_the_hand_off_takes_zero_size_arrays():
    """The worker writes a roadmap's arrays into a memfd and the server maps them: arrays
    with no element (an edgeless roadmap's edges and arcs) used to stop the worker
    (memoryview: cannot cast view with zeros in shape or strides)."""
    from service.build_workers import _shared_copy, _Worker

    arrays = {"vertices": np.arange(10.0).reshape(5, 2),
              "edges": np.zeros((0, 2), dtype=np.int32),
              "arc_target": np.zeros(0, dtype=np.int32),
              "indptr": np.arange(7, dtype=np.int64),
              "arc_length": np.zeros(0)}
    for chosen in (arrays, {k: v for k, v in arrays.items() if v.size == 0}):
        fd, layout, size = _shared_copy(chosen)
        ours, theirs = socket.socketpair()
        try:
            socket.send_fds(theirs, [b"m"], [fd])
            received = _Worker._receive_arrays(types.SimpleNamespace(sock=ours), layout, size)
        finally:
            os.close(fd)
            ours.close()
            theirs.close()
        assert received.keys() == chosen.keys()
        for name, array in chosen.items():
            assert received[name].dtype == array.dtype and received[name].shape == array.shape
            np.testing.assert_array_equal(received[name], array)


def test_the_strip_is_a_field_the_service_takes(client):
    """The corridor itself is a field like any other: only the roadmap was wrong for it."""
    r = client.post("/v1/fields", json=STRIP)
    assert r.status_code == 201, r.text
    assert json.loads(r.text)["bounds"] == [0, 0, 1e6, 1]
