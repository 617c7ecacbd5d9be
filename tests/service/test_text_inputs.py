"""Text a client sends that a store cannot hold, on both stores alike.

PostgreSQL's ``text`` cannot hold the character U+0000 (NUL); SQLite can. A name or an id
holding one must get the same 4xx naming the input from either store, never a 500 from
the PostgreSQL store: so such text is refused where the request is read, before any store
sees it.
"""

from __future__ import annotations

import io

import numpy as np
import pytest

from tests.service.conftest import (
    assert_problem,
    field_body,
    field_npz,
    upload,
)

NUL = "\x00"

TRACKS = [{"id": 1, "t": [0, 0.4, 0.8, 1.2], "x": [1, 1.5, 2, 2.5], "y": [2, 2, 2, 2]},
          {"id": 2, "t": [0, 0.4, 0.8, 1.2], "x": [3, 3.5, 4, 4.5], "y": [2, 2.5, 3, 3.5]}]
CSV = "id,t,x,y\n" + "".join(f"{t['id']},{tt},{xx},{yy}\n" for t in TRACKS
                             for tt, xx, yy in zip(t["t"], t["x"], t["y"]))


def refused_naming(response, pointer: str) -> dict:
    problem = assert_problem(response, 422, "validation_error", pointer)
    assert "NUL" in problem["detail"], problem["detail"]
    return problem


@pytest.mark.parametrize("name", ["a\x00b", NUL, "lobby" + NUL])
def test_a_field_name_holding_nul_is_422_naming_it(any_store, name):
    refused_naming(any_store.post("/v1/fields", json=field_body("blob", name=name)), "/name")
    assert any_store.get("/v1/fields").json()["items"] == []


@pytest.mark.parametrize(("name", "words"), [("a\x00b", "NUL"), ("a\ud800b", "surrogate")])
def test_an_npz_field_name_no_store_can_hold_is_422_naming_it(any_store, name, words):
    """An .npz name is UTF-32 code points: it can carry a NUL, and a lone surrogate that no
    store can encode as UTF-8."""
    data = field_npz("blob", name=name)
    r = any_store.post("/v1/fields", content=data,
                       headers={"content-type": "application/octet-stream"})
    problem = assert_problem(r, 422, "validation_error", "/name")
    assert words in problem["detail"], problem["detail"]
    assert any_store.get("/v1/fields").json()["items"] == []


def test_an_estimates_name_holding_nul_is_422_naming_it(any_store):
    r = any_store.post("/v1/fields:estimate", json={"tracks": TRACKS, "name": "zara\x002"})
    refused_naming(r, "/name")
    r = any_store.post("/v1/fields:estimate", params={"name": "zara\x002"}, content=CSV,
                       headers={"content-type": "text/csv"})
    refused_naming(r, "/name")
    assert any_store.get("/v1/fields").json()["items"] == []


@pytest.mark.parametrize(("method", "suffix", "body"), [
    ("GET", "", None),
    ("GET", "/grids.npz", None),
    ("DELETE", "", None),
    ("GET", "/roadmaps", None),
    ("POST", "/roadmaps", {"samples": 300}),
    ("POST", "/plan", {"start": [1, 1], "goal": [9, 9]}),
    ("POST", "/invasiveness", {"points": [[1, 1]]}),
    ("GET", "/render.png", None),
])
def test_a_field_id_holding_nul_is_422_naming_it(any_store, method, suffix, body):
    r = any_store.request(method, f"/v1/fields/ab%00cd{suffix}", json=body)
    refused_naming(r, "/field_id")


def test_a_roadmap_id_holding_nul_is_422_naming_it(any_store):
    fid = upload(any_store, field_body("blob"))
    refused_naming(any_store.get(f"/v1/fields/{fid}/roadmaps/ab%00cd"), "/roadmap_id")


def test_names_without_nul_are_kept_as_sent_on_both_stores(any_store):
    """The refusal is of NUL only: other control characters and any Unicode are names."""
    name = "tab\there, bell\a, \u00e9t\u00e9, \U0001F6B6"
    r = any_store.post("/v1/fields", json=field_body("blob", name=name))
    assert r.status_code == 201, r.text
    assert r.json()["name"] == name
    assert any_store.get(r.headers["location"]).json()["name"] == name
    archive_bytes = any_store.get(f"{r.headers['location']}/grids.npz").content
    with np.load(io.BytesIO(archive_bytes), allow_pickle=False) as archive:
        assert str(archive["name"][()]) == name
