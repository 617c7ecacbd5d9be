"""The baseline rule (core/plan/baseline.py): laws of shortest, best and settle."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from core.cost.objective import Objective, Weighting
from core.cost.trajectory import Totals
from core.plan.baseline import Route, best, settle, shortest

figures = st.tuples(st.floats(0.0, 100.0), st.floats(0.0, 100.0))


def routes(pairs: list[tuple[float, float]]) -> list[Route]:
    return [Route(np.array([[0.0, 0.0], [float(i), 1.0]]),
                  Totals(invasiveness=o, objective=o, length=length, duration=length), o)
            for i, (length, o) in enumerate(pairs)]


@settings(max_examples=200, deadline=None)
@given(st.lists(figures, min_size=1, max_size=6))
def test_the_baseline_is_the_shortest_route_then_the_least_objective_then_the_first(pairs):
    candidates = routes(pairs)
    chosen = shortest(candidates)
    assert all(chosen.totals.length <= r.totals.length for r in candidates)
    ties = [r for r in candidates if r.totals.length == chosen.totals.length]
    assert all(chosen.totals.objective <= r.totals.objective for r in ties)
    assert chosen is next(r for r in ties if r.totals.objective == chosen.totals.objective)


@settings(max_examples=200, deadline=None)
@given(st.lists(figures, min_size=1, max_size=6), st.sampled_from(list(Objective)))
def test_a_naive_request_answers_the_baseline_which_is_never_longer(pairs, objective):
    candidates = routes(pairs)
    social = Weighting(Objective.SOCIAL, 1e-9)
    answer = best(candidates, social)
    settled, baseline = settle(objective, answer, shortest(candidates[:1]))
    assert baseline.totals.length <= answer.totals.length
    assert settled is (baseline if objective is Objective.NAIVE else answer)
    # The same request for the other objective settles on the same baseline.
    other = Objective.SOCIAL if objective is Objective.NAIVE else Objective.NAIVE
    assert settle(other, answer, shortest(candidates[:1]))[1] is baseline


def test_best_takes_the_first_of_equal_weights():
    a, b = routes([(2.0, 1.0), (2.0, 1.0)])
    assert best([a, b], Weighting(Objective.SOCIAL, 1e-9)) is a
