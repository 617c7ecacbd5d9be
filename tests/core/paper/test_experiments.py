"""The Table I reproduction runs, averages over seeds and formats honestly."""

from __future__ import annotations

from core.paper.experiments import PAPER_TABLE_I, markdown_table, run_experiments


def test_experiments_report_social_below_naive_with_spread():
    results = run_experiments(["density", "concert_hall"], seeds=2, samples=1500, refine=False)
    assert [r.name for r in results] == ["density", "concert_hall"]
    for r in results:
        assert r.seeds == 2
        assert r.social[0] < r.naive[0] and r.ratio[0] < 1
        assert r.social[1] >= 0 and r.naive[1] >= 0
        assert r.social_length[0] >= r.naive_length[0] - 1e-9
    assert results[0].paper == PAPER_TABLE_I["density"] and results[1].paper is None
    table = markdown_table(results)
    assert "| density |" in table and "17.1" in table and "over 2 roadmap seeds" in table
