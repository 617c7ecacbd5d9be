"""Pictures are bounded (sides and pixels, from settings), drawn concurrently without one
lock for everyone, and one tenant's pictures neither block another's nor pile up."""

from __future__ import annotations

import io
import threading
from concurrent.futures import ThreadPoolExecutor

import pytest
from matplotlib.image import imread

import service.routes.render as render_module
from service.auth import key_digest
from tests.service.conftest import (
    HeldBuild,
    assert_cancelled_build_left_nothing,
    assert_problem,
    field_body,
    upload,
)


#: Samples of the roadmap a picture builds while held (small: the hold, not its size, makes
#: the request time out).
HELD_SAMPLES = 600

KEYS = {"alpha-key": "alpha", "beta-key": "beta"}
GRANTS = {key_digest(k): {"tenant": t, "role": "read-write"} for k, t in KEYS.items()}
ALPHA, BETA = ({"Authorization": f"Bearer {k}"} for k in KEYS)


def picture_shape(response) -> tuple[int, int]:
    """(height, width) of a PNG answer."""
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "image/png"
    return imread(io.BytesIO(response.content), format="png").shape[:2]


def render(client, field_id: str, headers: dict | None = None, **params):
    return client.get(f"/v1/fields/{field_id}/render.png", params=params,
                      headers=headers or {})


class HeldDrawing:
    """Makes the drawing of one field's pictures wait for :meth:`release` (a stand-in for a
    slow picture), telling when one has started."""

    def __init__(self, monkeypatch, held_density: float) -> None:
        self.entered, self.gate = threading.Semaphore(0), threading.Event()
        real = render_module.draw_field

        def draw(fig, ax, field, *args, **kwargs):
            if field.density.max() >= held_density:
                self.entered.release()
                assert self.gate.wait(60)
            return real(fig, ax, field, *args, **kwargs)

        monkeypatch.setattr(render_module, "draw_field", draw)

    def wait_entered(self) -> None:
        assert self.entered.acquire(timeout=30)

    def release(self) -> None:
        self.gate.set()


def test_a_width_over_the_side_limit_is_422_naming_width_and_the_limit(make_client):
    client = make_client(max_picture_side=1000)
    field_id = upload(client, field_body("blob"))
    p = assert_problem(render(client, field_id, width=1200), 422, "validation_error",
                       pointer="/width")
    assert "1000" in p["detail"] and "max_picture_side" in p["detail"]
    assert p["maximum"] == 1000 and p["actual"] == 1200
    assert picture_shape(render(client, field_id, width=1000))[1] == 1000


@pytest.mark.parametrize("bounds", [(0.0, 0.0, 1.0, 40.0), (0.0, 0.0, 40.0, 1.0),
                                    (0.0, 0.0, 10.0, 10.0)])
def test_no_picture_is_over_its_side_or_pixel_limits_whatever_the_fields_shape(make_client,
                                                                            bounds):
    client = make_client(max_picture_side=1200, max_picture_pixels=300_000)
    field_id = upload(client, field_body("blob", bounds=bounds))
    height, width = picture_shape(render(client, field_id, width=1200))
    assert max(height, width) <= 1200 and height * width <= 300_000


def test_a_picture_over_the_pixel_limit_is_drawn_smaller_with_the_same_aspect(make_client):
    client = make_client(max_picture_pixels=250_000)
    field_id = upload(client, field_body("blob", bounds=(0.0, 0.0, 16.0, 10.0)))
    small = picture_shape(render(client, field_id, width=400))  # under the limit: as asked
    assert small[1] == 400
    capped = picture_shape(render(client, field_id, width=2400))
    assert capped[0] * capped[1] <= 250_000
    assert capped[0] * capped[1] >= 0.98 * 250_000  # as large as the limit allows
    assert capped[1] / capped[0] == pytest.approx(small[1] / small[0], rel=0.01)


def test_one_tenants_slow_picture_does_not_hold_up_anothers(make_client, monkeypatch):
    held = HeldDrawing(monkeypatch, held_density=2.5)
    client = make_client(api_keys=GRANTS)
    alpha_field = upload_as(client, field_body("blob", scale=3.0), ALPHA)
    beta_field = upload_as(client, field_body("blob"), BETA)
    with ThreadPoolExecutor(2) as pool:
        slow = pool.submit(render, client, alpha_field, ALPHA, width=300)
        held.wait_entered()  # alpha's picture is being drawn, and stays so
        quick = pool.submit(render, client, beta_field, BETA, width=300)
        try:
            assert picture_shape(quick.result(timeout=60))[1] == 300
            assert not slow.done()  # beta's picture was drawn while alpha's was
        finally:
            held.release()
        assert picture_shape(slow.result(timeout=60))[1] == 300


def test_a_tenants_pictures_wait_their_turn_and_beyond_the_queue_get_429(make_client,
                                                                       monkeypatch):
    held = HeldDrawing(monkeypatch, held_density=2.5)
    client = make_client(api_keys=GRANTS, max_pictures_per_tenant=1,
                         max_waiting_pictures_per_tenant=1)
    alpha_field = upload_as(client, field_body("blob", scale=3.0), ALPHA)
    beta_field = upload_as(client, field_body("blob"), BETA)
    runtime = client.app.state.runtime
    with ThreadPoolExecutor(2) as pool:
        drawing = pool.submit(render, client, alpha_field, ALPHA, width=300)
        held.wait_entered()
        waiting = pool.submit(render, client, alpha_field, ALPHA, width=320)
        while not runtime.pictures._tenants["alpha"].waiters:  # the second one queues
            assert not waiting.done(), waiting.result().text
            threading.Event().wait(0.01)
        refused = render(client, alpha_field, ALPHA, width=340)
        p = assert_problem(refused, 429, "too_many_requests")
        assert int(refused.headers["Retry-After"]) > 0
        assert "max_waiting_pictures_per_tenant" in p["detail"] and p["maximum"] == 1
        assert picture_shape(render(client, beta_field, BETA, width=300))[1] == 300
        held.release()
        assert picture_shape(drawing.result(timeout=60))[1] == 300
        assert picture_shape(waiting.result(timeout=60))[1] == 320
    assert "alpha" not in runtime.pictures._tenants  # every turn was given back


def test_pictures_drawn_at_once_for_two_tenants_are_those_drawn_one_at_a_time(make_client):
    client = make_client(api_keys=GRANTS, heavy_threads=2)
    body = field_body("vortex")
    fields = {"alpha": upload_as(client, body, ALPHA), "beta": upload_as(client, body, BETA)}
    asks = [(fields["alpha"], ALPHA, {"width": 300}),
            (fields["beta"], BETA, {"width": 300, "layer": "speed"}),
            (fields["alpha"], ALPHA, {"width": 260, "start": "1,1", "goal": "9,9",
                                      "samples": 400}),
            (fields["beta"], BETA, {"width": 280, "start": "2,2", "overlay": "tree",
                                    "samples": 400})]
    serial = [render(client, f, h, **p).content for f, h, p in asks]
    with ThreadPoolExecutor(4) as pool:
        answers = list(pool.map(lambda ask: render(client, ask[0], ask[1], **ask[2]),
                                asks * 2))
    assert [a.status_code for a in answers] == [200] * 8
    assert [a.content for a in answers] == serial * 2


def upload_as(client, body: dict, headers: dict) -> str:
    r = client.post("/v1/fields", json=body, headers=headers)
    assert r.status_code in (200, 201), r.text
    return r.json()["id"]


@pytest.mark.parametrize("stage", ["neighbours", "done"])
def test_a_picture_answered_504_stops_its_planning_work(make_client, allow_5xx, monkeypatch,
                                                        stage):
    """A picture with plans on a cold roadmap that times out cancels its build: no roadmap
    is finished or reported failed, and the heavy threads are free again. The build is held
    at a stage until the 504 is answered (events, not the machine's speed, decide when the
    request gives up), at its first stage after sampling and at its last: a build that
    reaches its end after its request gave up is not kept either."""
    held = HeldBuild(monkeypatch, stage)
    client = make_client(request_timeout=0.2)
    fid = upload(client, field_body("blob"))
    with ThreadPoolExecutor(1) as pool:
        picture = pool.submit(client.get, f"/v1/fields/{fid}/render.png",
                              params={"start": "1,1", "goal": "9,9",
                                      "samples": HELD_SAMPLES})
        held.wait_entered()  # the picture's plan is building its roadmap, and stays so
        assert_problem(picture.result(timeout=60), 504, "timeout")
    held.release()
    assert_cancelled_build_left_nothing(client, fid, HELD_SAMPLES)
