"""The paper's scenarios: each shows what the paper says it shows."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from core import InvalidParameterError, Planner, RoadmapParams
from core.paper.scenarios import SCENARIOS, scenario

PARAMS = RoadmapParams(samples=4000, seed=1)


@pytest.fixture(scope="module")
def plans():
    out = {}
    for name, make in SCENARIOS.items():
        scene = make()
        out[name] = (scene, Planner(scene.field).plan(scene.start, scene.goal, roadmap=PARAMS))
    return out


def test_table_i_ranges_hold():
    d, v, s = (SCENARIOS[n]().field for n in ("density", "velocity", "variance"))
    assert d.density.min() == pytest.approx(0.5, abs=0.01)
    assert d.density.max() == pytest.approx(1.5, abs=0.01)
    assert np.allclose(d.velocity_x, 0) and np.allclose(d.variance, 1)
    speed = np.hypot(v.velocity_x, v.velocity_y)
    assert np.allclose(v.density, 1) and np.allclose(v.variance, 0.25)
    assert np.median(speed) == pytest.approx(1.0, abs=1e-3)
    assert np.allclose(s.density, 1) and np.allclose(s.velocity_x, 0)
    assert np.allclose(s.velocity_y, 0, atol=1e-12)
    assert s.variance.min() == pytest.approx(0.25) and s.variance.max() == pytest.approx(1.25)


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_social_plan_is_less_invasive_than_naive_on_the_same_roadmap(plans, name):
    _, result = plans[name]
    assert result.totals.invasiveness < result.baseline.invasiveness


def test_velocity_plan_travels_with_the_flow(plans):
    scene, result = plans["velocity"]
    p = result.path
    mid, heading = 0.5 * (p[1:] + p[:-1]), np.diff(p, axis=0)
    flow = scene.field.sample(mid).velocity
    along = np.einsum("ij,ij->i", flow, heading).sum() / np.hypot(*heading.T).sum()
    assert along > 0.5  # mean mu . u in m/s, positive: with the crowd


def test_density_plan_keeps_out_of_the_densest_region(plans):
    scene, result = plans["density"]
    profile = result.profile
    densest = np.hypot(profile.x - 7.5, profile.y - 7.5) < 2.5  # the crowd's core
    assert not densest.any()
    naive = result.baseline_path
    assert shapely.LineString(naive).distance(shapely.Point(7.5, 7.5)) < 0.5


def test_concert_hall_plans_never_cross_a_wall(plans):
    scene, result = plans["concert_hall"]
    walls = shapely.union_all(list(scene.field.obstacles))
    planner = Planner(scene.field)
    for path in (result.path, result.baseline_path):
        assert not shapely.LineString(path).intersects(walls)
    rng = np.random.default_rng(0)
    free = planner.roadmap(PARAMS).free
    pts = rng.uniform([0, 0], [20, 14], size=(40, 2))
    pts = pts[free.contains(pts)][:12]
    for start, goal in zip(pts[::2], pts[1::2]):
        r = planner.plan(start, goal, roadmap=PARAMS)
        assert not shapely.LineString(r.path).intersects(walls)


def test_unknown_scenario_is_an_error():
    with pytest.raises(InvalidParameterError, match="choose one of"):
        scenario("opera")
