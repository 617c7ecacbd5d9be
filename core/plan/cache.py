"""The caches planners share: roadmaps, arc costs, trees, point links, direct segments and
refinement tables, each byte-bounded, and what an entry's key says it derives from.
"""

from __future__ import annotations

from core.compute.cache import ByteLRUCache
from core.plan.refine import CostTable
from core.roadmap.prm import (
    ArcCosts,
    Roadmap,
)
from core.search.matrix import (
    DirectSegments,
)
from core.search.trees import (
    PointLink,
    ShortestPathTree,
)

#: Default cache budget (bytes) when a Planner makes its own cache.
DEFAULT_CACHE_BYTES = 1 << 30


class PlannerCache:
    """Byte-bounded LRU caches of roadmaps, arc costs, trees, point links, direct segments
    and refinement tables, shared between planners.

    Links (a point joined to a roadmap under a cost model) are keyed like trees, by point,
    roadmap and cost model, so a repeated or overlapping matrix or plan does no geometry or
    integration for points it has seen; ``directs`` holds the straight segments from a start
    to the goals it has met in matrices. Both are a few kilobytes an entry. ``tables`` holds
    the refinement's integrand of a field under a cost model
    (:func:`core.plan.refine.cost_table`, 96 bytes a grid cell), keyed by field and model.
    """

    def __init__(self, max_bytes: int = DEFAULT_CACHE_BYTES) -> None:
        # Arc costs, trees, links and direct segments reference their roadmap: when it is
        # evicted they go too, or they would keep it alive outside the budget.
        self.roadmaps: ByteLRUCache[Roadmap] = ByteLRUCache(int(max_bytes * 0.45),
                                                            self._roadmap_evicted)
        self.arcs: ByteLRUCache[ArcCosts] = ByteLRUCache(int(max_bytes * 0.30))
        self.trees: ByteLRUCache[ShortestPathTree] = ByteLRUCache(int(max_bytes * 0.16))
        self.links: ByteLRUCache[PointLink | Unlinked] = ByteLRUCache(int(max_bytes * 0.02))
        self.directs: ByteLRUCache[DirectSegments] = ByteLRUCache(int(max_bytes * 0.02))
        self.tables: ByteLRUCache[CostTable] = ByteLRUCache(int(max_bytes * 0.05))

    def _roadmap_evicted(self, key: tuple, roadmap: Roadmap) -> None:
        digest, namespace, token = key
        self.arcs.discard_where(lambda k: derives_from(k[0], digest) and k[1:3] == (namespace,
                                                                            roadmap.key))
        for cache in (self.trees, self.links, self.directs):
            cache.discard_where(lambda k: derives_from(k[0], digest) and k[1:3] == (namespace, token))

    def forget_field(self, digest: str, namespace: str | None = None) -> None:
        """Drop everything derived from the field with this digest (in one namespace, or
        in all), e.g. after a delete: its snapshots' entries on its roadmaps too."""
        for cache in (self.roadmaps, self.arcs, self.trees, self.links, self.directs,
                      self.tables):
            cache.discard_where(lambda key: derives_from(key[0], digest)
                                and (namespace is None or key[1] == namespace))


def derives_from(scope: str, digest: str) -> bool:
    """Whether an entry's scope (a field digest, or ``field@owner`` for a snapshot planning
    on its time-dependent field's roadmap: :class:`Planner`'s ``roadmap_field``) derives
    from the roadmaps of ``digest``."""
    return scope == digest or scope.endswith("@" + digest)


class Unlinked:
    """What the link cache holds for a point that sees no roadmap vertex."""

    nbytes = 64


class NotCached(Exception):
    """Raised inside a cached-only plan where it would have to compute."""
