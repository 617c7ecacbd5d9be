"""The render endpoint and the demo fields."""

from __future__ import annotations

import io

import numpy as np
import pytest
from matplotlib.image import imread

from core.paper.scenarios import SCENARIOS
from tests.service.conftest import assert_problem

SAMPLES = 800


def png(response, width: int) -> np.ndarray:
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "image/png"
    image = imread(io.BytesIO(response.content), format="png")
    assert image.shape[1] == width
    assert image[..., :3].std() > 0.05  # not blank
    return image


def test_field_alone_then_with_plans_then_with_the_tree(client, block_id):
    base = f"/v1/fields/{block_id}/render.png"
    png(client.get(base, params={"width": 400}), 400)
    plain = png(client.get(base, params={"width": 400}), 400)
    planned = png(client.get(base, params={"width": 400, "start": "1,1", "goal": "9,9",
                                           "samples": SAMPLES}), 400)
    assert plain.shape != planned.shape or not np.array_equal(plain, planned)
    png(client.get(base, params={"width": 300, "start": "1,1", "overlay": "tree",
                                 "samples": SAMPLES}), 300)


@pytest.mark.parametrize("params, pointer", [
    ({"start": "1;1", "goal": "9,9"}, "/start"),
    ({"start": "1,1"}, "/goal"),
    ({"overlay": "tree"}, "/start"),
    ({"start": "1,1", "goal": "99,9"}, "/goal"),
])
def test_bad_render_parameters_are_422_with_pointers(client, block_id, params, pointer):
    r = client.get(f"/v1/fields/{block_id}/render.png", params={**params, "samples": SAMPLES})
    assert_problem(r, 422, pointer=pointer)


def test_render_of_an_unknown_field_is_404(client):
    assert_problem(client.get("/v1/fields/nope/render.png"), 404, "not_found")


def test_demo_preloads_the_four_scenarios(make_client):
    client = make_client(demo=True, max_page=10)  # five demo fields: one page
    items = client.get("/v1/fields").json()["items"]
    # The paper's four, and the time-dependent demo (two lanes that swap direction).
    assert sorted(i["name"] for i in items) == sorted([*SCENARIOS, "swapping_lanes"])
    ids = {i["name"]: i["id"] for i in items}
    assert ids["velocity"] == SCENARIOS["velocity"]().field.digest
    scene = SCENARIOS["velocity"]()
    body = {"start": list(scene.start), "goal": list(scene.goal),
            "roadmap": {"samples": 1500}}
    plan = client.post(f"/v1/fields/{ids['velocity']}/plan", json=body).json()
    assert plan["invasiveness"] < plan["naive"]["invasiveness"]
