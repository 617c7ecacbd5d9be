"""Fields: upload (JSON, .npz, superposition), read, conditional read, list, delete."""

from __future__ import annotations

import re
import threading


import time

import numpy as np
import pytest
import shapely.geometry

from core import CrowdField, FlowComponent
from tests.service.conftest import (
    BLOCK,
    BOUNDS,
    GRID_NAMES,
    WALL,
    assert_problem,
    field_body,
    field_npz,
    grids,
    listed_ids,
    npz_bytes,
    plan_body,
    upload,
    upload_npz,
)

ISO_UTC = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?Z$")


# -- upload ---------------------------------------------------------------------------------
def test_upload_is_201_then_200_for_the_identical_body(client):
    body = field_body("blob", obstacles=[BLOCK])
    first = client.post("/v1/fields", json=body)
    assert first.status_code == 201, first.text
    fid = first.json()["id"]
    assert first.headers["etag"].startswith(f'"{fid}-')
    assert first.headers["location"] == f"/v1/fields/{fid}"
    assert first.json()["href"] == f"/v1/fields/{fid}"

    again = client.post("/v1/fields", json=body)
    assert again.status_code == 200, again.text
    assert again.json()["id"] == fid
    assert again.headers["etag"] == first.headers["etag"]
    assert again.headers["location"] == first.headers["location"]
    assert listed_ids(client) == [fid]


def test_the_name_is_not_part_of_the_id(client):
    first = client.post("/v1/fields", json=field_body("blob", name="atrium, Monday"))
    second = client.post("/v1/fields", json=field_body("blob", name="atrium, Tuesday"))
    assert first.status_code == 201 and second.status_code == 200
    assert first.json()["id"] == second.json()["id"]
    assert first.json()["name"] == "atrium, Monday"
    assert len(listed_ids(client)) == 1


@pytest.mark.parametrize("other", [
    field_body("blob", scale=2.0),
    field_body("vortex"),
    field_body("blob", obstacles=[BLOCK]),
    field_body("blob", bounds=(0.0, 0.0, 10.0, 12.0)),
], ids=["density", "velocity", "obstacles", "bounds"])
def test_different_content_gets_a_different_id(client, other):
    assert upload(client, field_body("blob")) != upload(client, other)


@pytest.mark.parametrize("content_type",
                         ["application/octet-stream", "application/x-npz", "application/zip"])
def test_npz_upload_gets_the_id_of_the_equivalent_json(client, content_type):
    r = upload_npz(client, field_npz("vortex", obstacles=[WALL], name="from npz"), content_type)
    assert r.status_code == 201, r.text
    assert r.headers["etag"].startswith(f'"{r.json()["id"]}-')
    again = client.post("/v1/fields", json=field_body("vortex", obstacles=[WALL]))
    assert again.status_code == 200, again.text
    assert again.json()["id"] == r.json()["id"]
    assert r.json()["name"] == "from npz"
    assert r.json()["obstacle_count"] == 1


def test_npz_with_single_precision_grids_is_accepted(client):
    arrays = {"bounds": np.asarray(BOUNDS)}
    arrays.update({k: v.astype(np.float32) for k, v in grids("blob").items()})
    r = upload_npz(client, npz_bytes(arrays))
    assert r.status_code == 201, r.text
    assert r.json()["shape"] == [11, 11]


def components(shape=(11, 11)):
    """Two crossing flows (grids laid out as in an upload)."""
    rho = grids("blob", shape)["density"]
    ones = np.ones(shape)
    return [
        {"density": rho, "velocity_x": ones, "velocity_y": 0 * ones, "variance": 0.1 * ones},
        {"density": 0.5 * rho[::-1], "velocity_x": -ones, "velocity_y": 0.5 * ones,
             "variance": 0.2 * ones},
    ]


def test_superposition_upload_equals_uploading_the_mixed_grids(client):
    comps = components()
    body = {"bounds": list(BOUNDS), "obstacles": [BLOCK],
            "components": [{k: v.tolist() for k, v in c.items()} for c in comps]}
    r = client.post("/v1/fields", json=body)
    assert r.status_code == 201, r.text
    fid = r.json()["id"]

    mixed = CrowdField.superpose(BOUNDS, [FlowComponent(**c) for c in comps],
                                 [shapely.geometry.shape(BLOCK)])
    assert mixed.digest == fid
    plain = {"bounds": list(BOUNDS), "obstacles": [BLOCK]}
    plain.update({n: getattr(mixed, n).tolist() for n in GRID_NAMES})
    again = client.post("/v1/fields", json=plain)
    assert again.status_code == 200, again.text
    assert again.json()["id"] == fid

    stored = client.get(f"/v1/fields/{fid}", params={"include": "grids"}).json()
    for name in GRID_NAMES:
        np.testing.assert_array_equal(np.array(stored[name]), getattr(mixed, name))


def test_superposition_of_one_component_is_that_component(client):
    comp = components()[0]
    body = {"bounds": list(BOUNDS), "components": [{k: v.tolist() for k, v in comp.items()}]}
    stored = client.get(f"/v1/fields/{upload(client, body)}", params={"include": "grids"}).json()
    for name in GRID_NAMES:  # rho mu / rho: equal up to rounding
        np.testing.assert_allclose(np.array(stored[name]), comp[name], rtol=1e-12, atol=1e-15)


# -- read -----------------------------------------------------------------------------------
def test_metadata_describes_the_field(client):
    bounds = (0.0, 0.0, 10.0, 8.0)
    fid = upload(client, field_body("blob", (9, 21), bounds=bounds, obstacles=[BLOCK, WALL],
                                    name="hall"))
    r = client.get(f"/v1/fields/{fid}")
    assert r.status_code == 200, r.text
    assert r.headers["etag"].startswith(f'"{fid}-')
    meta = r.json()
    assert meta["id"] == fid
    assert meta["name"] == "hall"
    assert meta["bounds"] == list(bounds)
    assert meta["shape"] == [9, 21]                 # [ny, nx]
    assert meta["spacing"] == pytest.approx([0.5, 1.0])  # [dx, dy]
    assert meta["obstacle_count"] == 2
    assert ISO_UTC.match(meta["created"]), meta["created"]
    assert meta["href"] == f"/v1/fields/{fid}"
    assert meta["roadmaps"] == []
    for name in GRID_NAMES:
        assert meta.get(name) is None  # grids only on request


def test_include_grids_round_trips_the_grids_exactly(client):
    body = field_body("vortex", (11, 13), obstacles=[BLOCK])
    fid = upload(client, body)
    r = client.get(f"/v1/fields/{fid}", params={"include": "grids"})
    assert r.status_code == 200, r.text
    out = r.json()
    for name in GRID_NAMES:
        sent = np.array(body[name])
        got = np.array(out[name])
        assert got.shape == sent.shape
        np.testing.assert_array_equal(got, sent)  # bit for bit, not approximately
    assert len(out["obstacles"]) == 1
    assert shapely.geometry.shape(out["obstacles"][0]).equals(shapely.geometry.shape(BLOCK))

    # What the service returns is an upload of the same field.
    again = {"bounds": out["bounds"], "obstacles": out["obstacles"]}
    again.update({n: out[n] for n in GRID_NAMES})
    assert client.post("/v1/fields", json=again).json()["id"] == fid


def test_if_none_match_gives_304_without_a_body(client, blob_id):
    tag = client.get(f"/v1/fields/{blob_id}").headers["etag"]
    r = client.get(f"/v1/fields/{blob_id}", headers={"If-None-Match": tag})
    assert r.status_code == 304
    assert r.content == b""
    assert r.headers["etag"] == tag
    listed = client.get(f"/v1/fields/{blob_id}", headers={"If-None-Match": f'"other", {tag}'})
    assert listed.status_code == 304
    stale = client.get(f"/v1/fields/{blob_id}", headers={"If-None-Match": '"other"'})
    assert stale.status_code == 200 and stale.json()["id"] == blob_id


def test_the_tag_changes_when_a_roadmap_is_built(client, blob_id):
    """The answer lists the field's roadmaps: a build must change the tag, or a client
    revalidating with the old one keeps a stale list (304 then, 200 after)."""
    url = f"/v1/fields/{blob_id}"
    before = client.get(url)
    assert before.json()["roadmaps"] == []
    old = before.headers["etag"]
    assert client.get(url, headers={"If-None-Match": old}).status_code == 304
    assert client.post(f"/v1/fields/{blob_id}/roadmaps", json={"samples": 300}).status_code \
        in (200, 202)
    for _ in range(600):  # until the build is ready (bounded; no timing asserted)
        roadmaps = client.get(f"/v1/fields/{blob_id}/roadmaps").json()
        if roadmaps and roadmaps[0]["status"] == "ready":
            break
        time.sleep(0.05)
    after = client.get(url, headers={"If-None-Match": old})
    assert after.status_code == 200, "the old tag still matched a body that changed"
    assert [m["status"] for m in after.json()["roadmaps"]] == ["ready"]
    new = after.headers["etag"]
    assert new != old
    assert client.get(url, headers={"If-None-Match": new}).status_code == 304


def test_each_representation_has_its_own_tag(client, blob_id):
    url = f"/v1/fields/{blob_id}"
    plain = client.get(url).headers["etag"]
    with_grids = client.get(url, params={"include": "grids"}).headers["etag"]
    assert plain != with_grids
    r = client.get(url, params={"include": "grids"}, headers={"If-None-Match": plain})
    assert r.status_code == 200 and "density" in r.json()
    assert client.get(url, params={"include": "grids"},
                      headers={"If-None-Match": with_grids}).status_code == 304


def test_an_upload_answers_the_tag_a_read_then_gives(client):
    r = client.post("/v1/fields", json=field_body("vortex"))
    assert r.status_code == 201
    assert client.get(r.headers["location"]).headers["etag"] == r.headers["etag"]


@pytest.mark.parametrize("header", [
    pytest.param("W/{tag}"),
    pytest.param("*"),
])
def test_if_none_match_follows_rfc_9110(client, blob_id, header):
    tag = client.get(f"/v1/fields/{blob_id}").headers["etag"]
    r = client.get(f"/v1/fields/{blob_id}", headers={"If-None-Match": header.format(tag=tag)})
    assert r.status_code == 304


def test_unknown_field_is_404_even_with_if_none_match(client):
    r = client.get("/v1/fields/0123456789abcdef0123456789abcdef",
                   headers={"If-None-Match": '"0123456789abcdef0123456789abcdef"'})
    assert_problem(r, 404, "not_found")


# -- list -----------------------------------------------------------------------------------
def upload_many(client, count: int) -> list[str]:
    return [upload(client, field_body("blob", scale=1.0 + k / 10)) for k in range(count)]


@pytest.mark.parametrize("limit", [1, 2, 3, 4])
def test_paging_visits_every_field_exactly_once_in_upload_order(client, limit):
    uploaded = upload_many(client, 7)
    seen: list[str] = []
    after = None
    for _ in range(20):
        params = {"limit": limit} | ({"after": after} if after else {})
        r = client.get("/v1/fields", params=params)
        assert r.status_code == 200, r.text
        page = r.json()
        assert 1 <= len(page["items"]) <= limit
        seen += [item["id"] for item in page["items"]]
        after = page["next"]
        if after is None:
            break
    assert after is None, "the listing did not end"
    assert seen == uploaded
    assert len(set(seen)) == len(seen)


def test_page_size_is_capped_by_max_page(client):
    uploaded = upload_many(client, 6)
    page = client.get("/v1/fields", params={"limit": 100}).json()
    assert len(page["items"]) == client.app.state.settings.max_page
    assert page["next"] is not None
    assert listed_ids(client) == uploaded


def test_listing_items_are_summaries(client, blob_id):
    (item,) = client.get("/v1/fields").json()["items"]
    assert item["id"] == blob_id and item["href"] == f"/v1/fields/{blob_id}"
    assert item["shape"] == [11, 11]
    assert "density" not in item


def test_empty_store_lists_nothing(client):
    assert client.get("/v1/fields").json() == {"items": [], "next": None}


def test_paging_survives_deleting_the_cursor_field(client):
    uploaded = upload_many(client, 5)
    first = client.get("/v1/fields", params={"limit": 2}).json()
    assert client.delete(f"/v1/fields/{first['items'][-1]['id']}").status_code == 204
    rest = client.get("/v1/fields", params={"limit": 10, "after": first["next"]}).json()
    assert [i["id"] for i in rest["items"]] == uploaded[2:]


# -- delete ---------------------------------------------------------------------------------
def test_delete_is_204_then_404(client):
    keep = upload(client, field_body("vortex"))
    fid = upload(client, field_body("blob"))
    assert client.post(f"/v1/fields/{fid}/plan", json=plan_body()).status_code == 200
    r = client.delete(f"/v1/fields/{fid}")
    assert r.status_code == 204 and r.content == b""
    assert_problem(client.get(f"/v1/fields/{fid}"), 404, "not_found")
    assert_problem(client.delete(f"/v1/fields/{fid}"), 404, "not_found")
    assert_problem(client.post(f"/v1/fields/{fid}/plan", json=plan_body()), 404, "not_found")
    assert_problem(client.get(f"/v1/fields/{fid}/roadmaps"), 404, "not_found")
    assert listed_ids(client) == [keep]


def test_reuploading_a_deleted_field_starts_afresh(client):
    body = field_body("blob")
    fid = upload(client, body)
    assert client.post(f"/v1/fields/{fid}/plan", json=plan_body()).status_code == 200
    assert len(client.get(f"/v1/fields/{fid}").json()["roadmaps"]) == 1
    assert client.delete(f"/v1/fields/{fid}").status_code == 204
    r = client.post("/v1/fields", json=body)
    assert r.status_code == 201 and r.json()["id"] == fid
    assert client.get(f"/v1/fields/{fid}").json()["roadmaps"] == []  # deleted with the field
    assert client.post(f"/v1/fields/{fid}/plan", json=plan_body()).status_code == 200


@pytest.mark.parametrize("suffix, params", [
    pytest.param("/grids.npz", {}, id="npz"),
    pytest.param("", {}, id="metadata"),
    pytest.param("", {"include": "grids"}, id="grids"),
])
def test_a_tag_names_one_body_across_deletes_and_reuploads(client, suffix, params):
    """An entity tag stands for one body: a field deleted and uploaded again (the same
    grids, so the same id) under another name, or none, answers other bytes, so its tag
    must differ and revalidating with the old tag must give the new body (a 304 would keep
    the stale archive, whose name is part of it)."""
    body = field_body("blob", obstacles=BLOCK)
    seen: dict[str, bytes] = {}
    old_tag = None
    for name in ("atrium, Monday", "atrium, Tuesday", None, "atrium, Monday"):
        fid = upload(client, body | ({"name": name} if name is not None else {}))
        url = f"/v1/fields/{fid}{suffix}"
        if old_tag is not None:
            r = client.get(url, params=params, headers={"If-None-Match": old_tag})
            assert r.status_code == 200, "the old tag matched a body that changed"
        r = client.get(url, params=params)
        assert r.status_code == 200, r.text
        tag = r.headers["etag"]
        assert seen.setdefault(tag, r.content) == r.content, "one tag, two bodies"
        assert client.get(url, params=params, headers={"If-None-Match": tag}).status_code \
            == 304
        old_tag = tag
        assert client.delete(f"/v1/fields/{fid}").status_code == 204


def test_an_estimates_archive_uploaded_again_under_its_name_has_a_tag_of_its_own(client):
    """Same id, same name: an estimated field's archive carries its support grid, and the
    field uploaded again from that archive may not. Whatever the bytes, one tag never
    stands for two of them."""
    tracks = [{"id": k, "t": [0.0, 0.4, 0.8, 1.2], "x": [1.0, 1.5, 2.0, 2.5],
               "y": [1.0 + k] * 4} for k in range(4)]
    r = client.post("/v1/fields:estimate", json={"tracks": tracks, "name": "lanes",
                                                 "bounds": [0, 0, 5, 5], "cell_size": 0.5})
    assert r.status_code == 201, r.text
    url = f"/v1/fields/{r.json()['id']}/grids.npz"
    first = client.get(url)
    assert client.delete(r.headers["location"]).status_code == 204
    again = upload_npz(client, first.content)
    assert again.status_code == 201 and again.json()["name"] == "lanes", again.text
    revalidated = client.get(url, headers={"If-None-Match": first.headers["etag"]})
    second = client.get(url)
    if second.content != first.content:
        assert second.headers["etag"] != first.headers["etag"]
        assert revalidated.status_code == 200
    else:
        assert revalidated.status_code == 304


def test_a_field_deleted_while_it_is_being_decoded_stays_deleted(client, monkeypatch):
    """A plan whose field decode is still running when DELETE lands may finish, but the
    decoded field must not be cached back: later plans are 404."""
    import service.runtime

    fid = upload(client, field_body("blob"))
    decoding, release = threading.Event(), threading.Event()
    real_decode = service.runtime.field_from_record

    def slow_decode(record):
        if not decoding.is_set():  # only the first decode waits for the delete
            decoding.set()
            assert release.wait(30), "the test never released the decode"
        return real_decode(record)

    monkeypatch.setattr(service.runtime, "field_from_record", slow_decode)
    answers = []
    first = threading.Thread(target=lambda: answers.append(
        client.post(f"/v1/fields/{fid}/plan", json=plan_body())))
    first.start()
    assert decoding.wait(30)
    assert client.delete(f"/v1/fields/{fid}").status_code == 204
    release.set()
    first.join(60)
    assert answers and answers[0].status_code in (200, 404), answers[0].text
    assert client.app.state.runtime.cached_planner(fid) is None
    assert_problem(client.post(f"/v1/fields/{fid}/plan", json=plan_body()), 404, "not_found")


# -- nothing stored on rejection ------------------------------------------------------------
def _with(**changes):
    body = field_body("blob")
    body.update(changes)
    return body


BAD_JSON_UPLOADS = {
    "shape mismatch": _with(velocity_y=np.zeros((5, 11)).tolist()),
    "negative density": _with(density=(-np.ones((11, 11))).tolist()),
    "inverted bounds": _with(bounds=[10, 0, 0, 10]),
    "bowtie": _with(obstacles=[{"type": "Polygon",
                                "coordinates": [[[1, 1], [3, 3], [3, 1], [1, 3], [1, 1]]]}]),
    "point obstacle": _with(obstacles=[{"type": "Point", "coordinates": [1, 1]}]),
    "missing grids": {"bounds": [0, 0, 10, 10], "density": np.ones((3, 3)).tolist()},
    "grids and components": _with(components=[{k: v.tolist() for k, v in grids().items()}]),
    "unknown member": _with(colour="blue"),
    "too many cells": field_body("blob", (40, 40)),
}


@pytest.mark.parametrize("body", BAD_JSON_UPLOADS.values(), ids=BAD_JSON_UPLOADS.keys())
def test_a_rejected_json_upload_stores_nothing(client, blob_id, body):
    before = listed_ids(client)
    r = client.post("/v1/fields", json=body)
    assert 400 <= r.status_code < 500, r.text
    assert listed_ids(client) == before == [blob_id]


BAD_RAW_UPLOADS = {
    "malformed json": (b'{"bounds": [0, 0, 10, 10], "density": [[1, 1],', "application/json"),
    "not a zip": (b"PK\x03\x04 certainly not an archive", "application/octet-stream"),
    "npz without grids": (npz_bytes({"bounds": np.asarray(BOUNDS)}), "application/x-npz"),
    "text": (b"density=1", "text/plain"),
    "too large": (b" " * 500_000, "application/json"),
}


@pytest.mark.parametrize("data,content_type", BAD_RAW_UPLOADS.values(),
                         ids=BAD_RAW_UPLOADS.keys())
def test_a_rejected_raw_upload_stores_nothing(client, blob_id, data, content_type):
    before = listed_ids(client)
    r = client.post("/v1/fields", content=data, headers={"content-type": content_type})
    assert 400 <= r.status_code < 500, r.text
    assert listed_ids(client) == before == [blob_id]
