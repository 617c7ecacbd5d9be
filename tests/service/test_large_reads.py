"""Reading a field's data: JSON for small fields, in the heavy pool; .npz for any field.

``include=grids`` answers JSON many times the size of the grids, so it is encoded in the heavy
pool (bounded threads and queue) and refused over ``max_json_grid_cells`` with a 413 that
points to ``grids.npz``, the compressed archive in the upload's own form.
"""

from __future__ import annotations

import io
import json
import threading

import numpy as np
import pytest

from tests.service.conftest import (
    BLOCK,
    assert_problem,
    field_body,
    grids,
    upload,
    upload_npz,
)


def record_reading_threads(client, monkeypatch) -> list[str]:
    """The names of the threads that read a field's grids from the store, in order."""
    store = client.app.state.runtime.raw_store
    names: list[str] = []

    def recording(read):
        def reading(*args, **kwargs):
            names.append(threading.current_thread().name)
            return read(*args, **kwargs)
        return reading

    for method in ("get_field", "get_field_archive"):
        monkeypatch.setattr(store, method, recording(getattr(store, method)))
    return names


def test_include_grids_over_the_json_limit_answers_413_pointing_to_the_npz(make_client):
    client = make_client(max_json_grid_cells=120)
    small = upload(client, field_body("blob", shape=(10, 12)))  # 120 cells: at the limit
    large = upload(client, field_body("blob", shape=(11, 11)))  # 121 cells: over it
    assert client.get(f"/v1/fields/{small}", params={"include": "grids"}).status_code == 200
    problem = assert_problem(client.get(f"/v1/fields/{large}", params={"include": "grids"}),
                             413, "limit_exceeded", "/include")
    assert problem["maximum"] == 120 and problem["actual"] == 121
    assert problem["npz"] == f"/v1/fields/{large}/grids.npz"
    assert "120" in problem["detail"] and "grids.npz" in problem["detail"]
    assert client.get(f"/v1/fields/{large}").status_code == 200  # metadata: no limit
    assert client.get(problem["npz"]).status_code == 200


def test_include_grids_is_encoded_in_the_heavy_pool_and_unchanged(client, monkeypatch):
    body = field_body("vortex", obstacles=BLOCK, name="v")
    fid = upload(client, body)
    threads = record_reading_threads(client, monkeypatch)
    answer = client.get(f"/v1/fields/{fid}", params={"include": "grids"})
    assert answer.status_code == 200 and answer.headers["content-type"] == "application/json"
    assert threads and all(name.startswith("heavy") for name in threads), threads
    out = answer.json()
    for name in ("density", "velocity_x", "velocity_y", "variance"):
        np.testing.assert_array_equal(np.asarray(out[name]), np.asarray(body[name]))
    assert out["obstacles"][0]["type"] == "Polygon" and out["name"] == "v"
    again = client.get(f"/v1/fields/{fid}", params={"include": "grids"},
                       headers={"If-None-Match": answer.headers["ETag"]})
    assert again.status_code == 304


def test_include_grids_waits_its_turn_in_the_heavy_pool(make_client, monkeypatch, allow_5xx):
    """With the heavy pool's only thread busy and no queue, a grids read is refused (503),
    not run beside it; metadata reads are not heavy and still answer."""
    client = make_client(heavy_threads=1, heavy_queue=0)
    fid = upload(client, field_body("blob"))
    started, release = threading.Event(), threading.Event()
    store = client.app.state.runtime.raw_store
    read = store.get_field

    def slow_get_field(*args, **kwargs):
        started.set()
        release.wait(30)
        return read(*args, **kwargs)

    monkeypatch.setattr(store, "get_field", slow_get_field)
    results: list[int] = []
    first = threading.Thread(target=lambda: results.append(
        client.get(f"/v1/fields/{fid}", params={"include": "grids"}).status_code))
    first.start()
    try:
        assert started.wait(30)
        second = client.get(f"/v1/fields/{fid}/grids.npz")
        assert_problem(second, 503, "overloaded")
        assert "Retry-After" in second.headers
        assert client.get(f"/v1/fields/{fid}").status_code == 200
    finally:
        release.set()
        first.join(30)
    assert results == [200]


def test_the_npz_of_a_field_uploads_as_the_same_field(make_client, monkeypatch, tmp_path):
    one, two = make_client(), make_client(data_dir=tmp_path / "another store")
    body = field_body("vortex", shape=(9, 13), obstacles=BLOCK, name="round trip")
    fid = upload(one, body)
    threads = record_reading_threads(one, monkeypatch)
    answer = one.get(f"/v1/fields/{fid}/grids.npz")
    assert answer.status_code == 200, answer.text
    assert answer.headers["content-type"] == "application/x-npz"
    assert f'filename="{fid}.npz"' in answer.headers["content-disposition"]
    assert threads and all(name.startswith("heavy") for name in threads), threads
    with np.load(io.BytesIO(answer.content), allow_pickle=False) as archive:
        np.testing.assert_array_equal(archive["density"], np.asarray(body["density"]))
        assert archive["bounds"].tolist() == body["bounds"]
        assert str(archive["name"][()]) == "round trip"
        assert json.loads(str(archive["obstacles"][()]))[0]["type"] == "Polygon"
    again = upload_npz(two, answer.content)
    assert again.status_code == 201, again.text
    assert again.json()["id"] == fid and again.json()["name"] == "round trip"
    assert one.get(f"/v1/fields/{fid}/grids.npz",
                   headers={"If-None-Match": answer.headers["ETag"]}).status_code == 304


def test_the_npz_of_an_unknown_field_is_a_404(client):
    assert_problem(client.get("/v1/fields/0123abcd/grids.npz"), 404, "not_found")
    assert_problem(client.get("/v1/fields/0123abcd/grids.npz",
                              headers={"If-None-Match": '"0123abcd-npz"'}), 404, "not_found")


@pytest.mark.parametrize("backend", ["sqlite", "postgres"])
def test_a_stores_field_archive_is_its_grids_as_npz(backend, tmp_path, request):
    from service.store import SqliteStore
    from service.store.base import FieldRecord

    if backend == "sqlite":
        store = SqliteStore(tmp_path)
    else:
        from service.store.postgres import PostgresStore
        store = PostgresStore(request.getfixturevalue("postgres_url"), pool_size=1)
    try:
        arrays = grids("vortex", (7, 9))
        record = FieldRecord("a" * 32, "named", 5.0, (0.0, 0.0, 8.0, 6.0), arrays, [BLOCK])
        assert store.put_field("t", record)
        assert store.get_field_archive("other tenant", record.id) is None
        meta, blob = store.get_field_archive("t", record.id)
        assert (meta.id, meta.name, meta.bounds, meta.obstacles) == (
            record.id, "named", record.bounds, [BLOCK])
        with np.load(io.BytesIO(blob), allow_pickle=False) as archive:
            for name, grid in arrays.items():
                np.testing.assert_array_equal(archive[name], grid)
    finally:
        store.close()
