"""Snapshot planners of a time-dependent field plan on that field's roadmap: one cache entry
for every departure, got from the planner's source, and never the entry of a static field
equal to a snapshot (``Planner(roadmap_field=...)``)."""

from __future__ import annotations

from core import Planner, PlannerCache, RoadmapParams, build_roadmap, roadmap_key
from core.paper.scenarios import swapping_lanes_scenario

PARAMS = RoadmapParams(samples=400, seed=2)


def test_every_departure_shares_the_fields_one_roadmap_from_its_source():
    field = swapping_lanes_scenario().field
    asked = []

    def source(field_, params, progress=None):
        asked.append(field_.digest)
        return build_roadmap(field_, params, progress)

    cache = PlannerCache(256 << 20)
    planner = Planner(field, cache, workers=1, source=source)
    for depart in (0.0, 40.0, 80.0):
        plan = planner.plan((1.0, 5.0), (19.0, 5.0), roadmap=PARAMS, depart_at=depart)
        assert plan.roadmap.key == roadmap_key(field.digest, PARAMS)
    assert asked == [field.digest]
    stats = cache.roadmaps.stats()
    assert stats.entries == 1 and stats.bytes == plan.roadmap.nbytes


def test_a_static_field_equal_to_a_snapshot_gets_its_own_roadmap_and_trees():
    field = swapping_lanes_scenario().field
    static = field.slices[0]
    cache = PlannerCache(256 << 20)
    Planner(field, cache, workers=1).plan((1.0, 5.0), (19.0, 5.0), roadmap=PARAMS,
                                          depart_at=0.0)
    plan = Planner(static, cache, workers=1).plan((1.0, 5.0), (19.0, 5.0), roadmap=PARAMS)
    assert plan.roadmap.key == roadmap_key(static.digest, PARAMS)
    # The static field's trees are its own, on its own roadmap (not the snapshot's).
    keys = [k for k in cache.trees._entries if k[0] == static.digest]
    assert keys and all(cache.trees._entries[k][0].roadmap is plan.roadmap for k in keys)


def test_forgetting_the_field_drops_what_its_snapshots_derived():
    field = swapping_lanes_scenario().field
    cache = PlannerCache(256 << 20)
    Planner(field, cache, workers=1).plan((1.0, 5.0), (19.0, 5.0), roadmap=PARAMS,
                                          depart_at=0.0)
    assert any(k[0].endswith("@" + field.digest) for k in cache.trees._entries)
    cache.forget_field(field.digest)
    for part in (cache.roadmaps, cache.arcs, cache.trees, cache.links, cache.tables):
        assert part.stats().entries == 0 or not any(
            k[0] == field.digest or k[0].endswith("@" + field.digest) for k in part._entries)
