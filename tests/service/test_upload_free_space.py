"""An upload whose obstacles leave no free space is refused at upload, naming /obstacles;
a field's obstacles read back as GeoJSON polygons."""

from __future__ import annotations

import pytest

from tests.service.conftest import BLOCK, assert_problem, field_body, field_npz, rectangle


@pytest.mark.parametrize("obstacles", [
    rectangle(-1, -1, 11, 11),
    [rectangle(-1, -1, 5, 11), rectangle(5, -1, 11, 11)],
])
def test_obstacles_covering_the_field_are_a_422_at_upload(client, obstacles):
    r = client.post("/v1/fields", json=field_body("blob", obstacles=obstacles))
    p = assert_problem(r, 422, "invalid_obstacle", "/obstacles")
    assert "no free space" in p["detail"]
    assert client.get("/v1/fields").json()["items"] == []


def test_a_covering_npz_upload_is_refused_too(client):
    r = client.post("/v1/fields", content=field_npz("blob", obstacles=rectangle(-1, -1, 11, 11)),
                    headers={"content-type": "application/octet-stream"})
    assert_problem(r, 422, "invalid_obstacle", "/obstacles")


def test_field_obstacles_read_back_as_polygons(client):
    r = client.post("/v1/fields", json=field_body("blob", obstacles=BLOCK))
    assert r.status_code == 201, r.text
    body = client.get(f"/v1/fields/{r.json()['id']}", params={"include": "grids"}).json()
    assert [o["type"] for o in body["obstacles"]] == ["Polygon"]
    assert len(body["obstacles"][0]["coordinates"][0]) == 5
