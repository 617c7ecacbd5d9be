"""A time-dependent field persists in both stores (SQLite, PostgreSQL) across a reopen."""

from __future__ import annotations

import numpy as np

from core.paper.scenarios import swapping_lanes_scenario
from service.convert import field_from_record, field_record
from tests.service.test_store import TENANT, backend, reopen, store  # noqa: F401 - fixtures


def test_time_dependent_field_persists_across_a_reopen(reopen):
    field = swapping_lanes_scenario().field
    first = reopen()
    assert first.put_field(TENANT, field_record(field, "lanes"))
    first.close()
    again = reopen()
    record = again.get_field(TENANT, field.digest)
    assert record is not None
    back = field_from_record(record)
    assert back.digest == field.digest and back.period == field.period
    np.testing.assert_array_equal(back.times, field.times)
    summary = again.get_summary(TENANT, field.digest)
    assert summary.time_range == (0.0, 360.0) and summary.period == 480.0
    assert summary.slices == 4 and summary.shape == field.shape
    listed = again.list_fields(TENANT, 10, None)
    assert [s.time_range for s in listed] == [(0.0, 360.0)]
