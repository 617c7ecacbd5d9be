"""Prometheus metrics of one app instance (its own registry: no global state)."""

from __future__ import annotations

from typing import Callable, Iterable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector

from core import ByteLRUCache

#: The status label of requests whose client left before they were answered (nginx's 499
#: "client closed request"; no answer was sent).
CLIENT_CLOSED_REQUEST = 499

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30)


class CacheCollector(Collector):
    """Hits, misses, evictions and bytes of the named caches, read when scraped."""

    def __init__(self, caches: dict[str, ByteLRUCache]) -> None:
        self.caches = caches

    def collect(self) -> Iterable:
        hits = CounterMetricFamily("crowdpath_cache_hits", "Cache hits", labels=["cache"])
        misses = CounterMetricFamily("crowdpath_cache_misses", "Cache misses", labels=["cache"])
        evictions = CounterMetricFamily("crowdpath_cache_evictions", "Evictions",
                                        labels=["cache"])
        used = GaugeMetricFamily("crowdpath_cache_bytes", "Bytes held", labels=["cache"])
        entries = GaugeMetricFamily("crowdpath_cache_entries", "Entries held", labels=["cache"])
        for name, cache in self.caches.items():
            s = cache.stats()
            hits.add_metric([name], s.hits)
            misses.add_metric([name], s.misses)
            evictions.add_metric([name], s.evictions)
            used.add_metric([name], s.bytes)
            entries.add_metric([name], s.entries)
        return [hits, misses, evictions, used, entries]


class PoolCollector(Collector):
    """Requests running and waiting in the heavy pool, over all tenants, read when scraped
    (running stays up after a 504 until the cancelled work reaches its next check)."""

    def __init__(self, load: Callable[[], tuple[int, int]]) -> None:
        self.load = load

    def collect(self) -> Iterable:
        running, queued = self.load()
        return [GaugeMetricFamily("crowdpath_heavy_running", "CPU-heavy requests running",
                                  value=running),
                GaugeMetricFamily("crowdpath_heavy_queued", "CPU-heavy requests waiting for "
                                  "a thread", value=queued)]


class Metrics:
    """The service's instruments."""

    def __init__(self, caches: dict[str, ByteLRUCache]) -> None:
        self.registry = CollectorRegistry()
        self.requests = Histogram("crowdpath_request_seconds", "Request latency",
                                  ["method", "route", "status"], buckets=LATENCY_BUCKETS,
                                  registry=self.registry)
        self.builds = Histogram("crowdpath_roadmap_build_seconds", "Roadmap build time",
                                buckets=LATENCY_BUCKETS, registry=self.registry)
        self.vertices = Histogram("crowdpath_roadmap_vertices", "Vertices of built roadmaps",
                                  buckets=(500, 1000, 2000, 5000, 10_000, 20_000, 50_000,
                                           100_000, 200_000), registry=self.registry)
        self.edges = Histogram("crowdpath_roadmap_edges", "Edges of built roadmaps",
                               buckets=(1e4, 3e4, 1e5, 3e5, 1e6, 3e6, 1e7),
                               registry=self.registry)
        self.store_failures = Counter(
            "crowdpath_roadmap_store_failures", "Built roadmaps the store could not write "
            "(they serve from memory and are built again where needed)",
            registry=self.registry)
        self.unsaved_roadmaps = Gauge(
            "crowdpath_roadmaps_unsaved", "Built roadmaps kept in memory until the store "
            "can take them", registry=self.registry)
        self.store_full = Gauge(
            "crowdpath_store_full", "1 while the store has no room to write (uploads "
            "answer 507, /readyz is not ready), else 0", registry=self.registry)
        self.registry.register(CacheCollector(caches))
