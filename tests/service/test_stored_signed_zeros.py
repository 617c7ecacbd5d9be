"""Fields stored before -0.0 was kept as 0.0 load again under the id they were stored with.

Such a record's id is the digest of its values as written, -0.0 included; since fields keep
0.0 for -0.0, the field rebuilt from it has another digest. An acknowledged upload must not
be lost to that: it loads under its stored id, on both stores, and plans.
"""

from __future__ import annotations

import numpy as np

from core.field.crowd import GRID_NAMES
from service.store import FieldRecord
from tests.core.field.test_crowd import written_digest
from tests.service.conftest import BOUNDS, field_body, plan_body


def stored_before_signed_zeros_were_kept_as_zero() -> FieldRecord:
    body = field_body("vortex")
    grids = {name: np.array(body[name], dtype=np.float64) for name in GRID_NAMES}
    grids["velocity_x"][grids["velocity_x"] == 0] = -0.0
    assert np.signbit(grids["velocity_x"][grids["velocity_x"] == 0]).any()
    stored_id = written_digest(tuple(map(float, BOUNDS)), [grids[n] for n in GRID_NAMES], [])
    return FieldRecord(stored_id, "vortex of an older store", 0.0, tuple(map(float, BOUNDS)),
                       grids, [])


def test_a_field_stored_holding_signed_zeros_loads_and_plans_under_its_stored_id(any_store):
    record = stored_before_signed_zeros_were_kept_as_zero()
    assert any_store.app.state.runtime.raw_store.put_field("public", record)
    r = any_store.get(f"/v1/fields/{record.id}")
    assert r.status_code == 200, r.text
    assert r.json()["id"] == record.id
    plan = any_store.post(f"/v1/fields/{record.id}/plan", json=plan_body())
    assert plan.status_code == 200, plan.text
    # Its content uploaded anew is the same field under today's digest, planned alike.
    fresh_id = any_store.post("/v1/fields", json=field_body("vortex")).json()["id"]
    again = any_store.post(f"/v1/fields/{fresh_id}/plan", json=plan_body())
    assert again.json()["path"] == plan.json()["path"]
