"""The compiled search against scipy's Dijkstra on random directed graphs."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse import csr_array
from scipy.sparse.csgraph import dijkstra

from core.search.dijkstra import search_tree


@st.composite
def graphs(draw):
    """A random symmetric-structure directed graph of n vertices plus query vertex n, with
    independent weights per direction, and links from n to some vertices."""
    n = draw(st.integers(2, 30))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    pairs = rng.random((n, n)) < draw(st.floats(0.05, 0.6))
    pairs = np.triu(pairs, 1)
    pairs = pairs | pairs.T
    source, target = np.nonzero(pairs)
    weight = rng.uniform(0.1, 3.0, len(source))
    values = rng.uniform(0.0, 2.0, (4, len(source)))
    k = int(rng.integers(1, n + 1))
    linked = np.sort(rng.choice(n, k, replace=False))
    return n, source, target, weight, values, linked, rng.uniform(0.1, 2, k), \
        rng.uniform(0, 1, (4, k))


def csr(n, source, target, data):
    indptr = np.searchsorted(source, np.arange(n + 2)).astype(np.int64)
    return indptr, target.astype(np.int32), data


@given(graphs())
@settings(max_examples=60, deadline=None)
def test_weights_and_totals_match_scipy_and_the_parent_chains(graph):
    n, source, target, weight, values, linked, link_w, link_v = graph
    indptr, tgt, _ = csr(n, source, target, weight)
    best, table, parent, arc = search_tree(indptr, tgt, weight, None, tuple(values), linked, link_w,
                                           link_v)
    totals = table.T
    full = csr_array((np.concatenate([weight, link_w]),
                      (np.concatenate([source, np.full(len(linked), n)]),
                       np.concatenate([target, linked]))), shape=(n + 1, n + 1))
    reference = dijkstra(full, directed=True, indices=n)
    np.testing.assert_allclose(best, reference, rtol=1e-12)
    # Each reached vertex's totals are its parent's plus the arc (or link) it came by.
    for v in np.flatnonzero(np.isfinite(best) & (np.arange(n + 1) < n)):
        p, a = parent[v], arc[v]
        if p == n:
            np.testing.assert_allclose(totals[:, v], link_v[:, -1 - a])
            assert best[v] == link_w[-1 - a]
        else:
            assert source[a] == p and target[a] == v
            np.testing.assert_allclose(totals[:, v], totals[:, p] + values[:, a])
    unreached = ~np.isfinite(best)
    assert np.all(parent[unreached] == -1) and np.all(np.isinf(totals[:, unreached]))


@given(graphs())
@settings(max_examples=40, deadline=None)
def test_a_transposed_search_reports_the_arcs_travelled_toward_the_root(graph):
    n, source, target, weight, values, linked, link_w, link_v = graph
    indptr, tgt, _ = csr(n, source, target, weight)
    key = source * (n + 1) + target
    reverse = np.searchsorted(key, target * (n + 1) + source)
    best, table, parent, arc = search_tree(indptr, tgt, weight[reverse], reverse, tuple(values),
                                           linked, link_w, link_v)
    totals = table.T
    # Cost-to-go: Dijkstra on the reversed arcs from the root.
    full = csr_array((np.concatenate([weight, link_w]),
                      (np.concatenate([target, np.full(len(linked), n)]),
                       np.concatenate([source, linked]))), shape=(n + 1, n + 1))
    np.testing.assert_allclose(best, dijkstra(full, directed=True, indices=n), rtol=1e-12)
    for v in np.flatnonzero(np.isfinite(best) & (np.arange(n + 1) < n)):
        p, a = parent[v], arc[v]
        if p != n:  # the robot travels v -> p along arc a
            assert source[a] == v and target[a] == p
            np.testing.assert_allclose(totals[:, v], totals[:, p] + values[:, a])
