"""Search weights: the tie-break stays a usable number whatever the crowd's scale."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from core import Planner, RoadmapParams
from core.cost.objective import Objective, weighting
from core.field.crowd import uniform_field


@given(scale=st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                       st.sampled_from([0.0, -0.0, 5e-324, 1e-310, 2.2e-308, 1e-300, 1e308])),
       objective=st.sampled_from(list(Objective)))
def test_the_tie_is_finite_and_weights_of_finite_figures_are_finite(scale, objective):
    w = weighting(objective, scale)
    assert math.isfinite(w.tie) and w.tie >= 0.0
    assert np.all(np.isfinite(w.combine(np.array([0.0, 5e-324, 3.0]),
                                        np.array([0.0, 1.0, 2.0]))))


@pytest.mark.parametrize("density", [0.0, 5e-324, 1e-310])
def test_a_crowd_too_sparse_to_weigh_plans_the_shortest_path(density):
    """A denormal density made the naive tie infinite and every weight NaN: no path."""
    field = uniform_field((0.0, 0.0, 10.0, 10.0), density, (0.0, 0.0), 0.1, shape=(3, 3))
    result = Planner(field).plan([2.5, 2.5], [7.5, 6.0], roadmap=RoadmapParams(samples=300),
                                 refine=False)
    assert result.totals.length == pytest.approx(result.baseline.length, rel=1e-9)
    assert math.isfinite(result.totals.invasiveness)
