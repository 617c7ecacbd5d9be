"""The paper's Table I reproduced: social vs naive plans on the named scenarios.

For each scenario, plans from its start to its goal on PRM* roadmaps of several seeds;
reports the mean and standard deviation of social and naive invasiveness, their ratio,
lengths and durations, next to the paper's figures.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from core.paper.scenarios import SCENARIOS
from core.plan.planner import Planner, PlannerCache
from core.roadmap.prm import RoadmapParams

#: Kiss et al., ACRA 2019, Table I: total invasiveness (social, naive). The paper reports
#: no concert-hall figures.
PAPER_TABLE_I: dict[str, tuple[float, float]] = {
    "density": (17.1, 27.7),
    "velocity": (5.5, 22.3),
    "variance": (23.1, 24.5),
}


@dataclass(frozen=True)
class ScenarioResult:
    """Means and standard deviations over seeds of one scenario's social and naive plans."""

    name: str
    seeds: int
    social: tuple[float, float]
    naive: tuple[float, float]
    ratio: tuple[float, float]
    social_length: tuple[float, float]
    naive_length: tuple[float, float]
    social_duration: tuple[float, float]
    naive_duration: tuple[float, float]
    paper: tuple[float, float] | None


def _spread(values: Sequence[float]) -> tuple[float, float]:
    array = np.asarray(values, dtype=float)
    return float(array.mean()), float(array.std(ddof=1)) if len(array) > 1 else 0.0


def run_experiments(
    names: Sequence[str] | None = None,
    seeds: int = 5,
    samples: int = 20_000,
    refine: bool = True,
    progress: Callable[[str, int], None] | None = None,
) -> list[ScenarioResult]:
    """Plan every scenario on ``seeds`` roadmaps of ``samples`` vertices; one result each."""
    results = []
    for name in names or list(SCENARIOS):
        scene = SCENARIOS[name]()
        planner = Planner(scene.field, PlannerCache(1 << 30))
        rows = []
        for seed in range(seeds):
            if progress is not None:
                progress(name, seed)
            params = RoadmapParams(samples=samples, seed=seed)
            r = planner.plan(scene.start, scene.goal, roadmap=params, refine=refine)
            rows.append((r.totals.invasiveness, r.baseline.invasiveness, r.totals.length,
                         r.baseline.length, r.totals.duration, r.baseline.duration))
            planner.cache.forget_field(scene.field.digest)  # one roadmap in memory at a time
        social, naive, sl, nl, sd, nd = (list(c) for c in zip(*rows))
        results.append(ScenarioResult(
            name, seeds, _spread(social), _spread(naive),
            _spread([s / n for s, n in zip(social, naive)]), _spread(sl), _spread(nl),
            _spread(sd), _spread(nd), PAPER_TABLE_I.get(name)))
    return results


def markdown_table(results: Sequence[ScenarioResult]) -> str:
    """Our figures next to the paper's, as a markdown table (mean +- std over seeds)."""
    def pm(value: tuple[float, float], digits: int = 2) -> str:
        return f"{value[0]:.{digits}f} ± {value[1]:.{digits}f}"

    lines = [
        "| scenario | social | naive | social / naive | paper social | paper naive | "
        "paper ratio | length social / naive (m) | duration social / naive (s) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        paper = r.paper
        lines.append(
            f"| {r.name} | {pm(r.social)} | {pm(r.naive)} | {pm(r.ratio, 3)} | "
            f"{paper[0] if paper else '–'} | {paper[1] if paper else '–'} | "
            f"{(paper[0] / paper[1]) if paper else float('nan'):.3f} | "
            f"{r.social_length[0]:.1f} / {r.naive_length[0]:.1f} | "
            f"{r.social_duration[0]:.1f} / {r.naive_duration[0]:.1f} |".replace("nan", "–"))
    seeds = results[0].seeds if results else 0
    lines.append("")
    lines.append(f"Mean ± standard deviation over {seeds} roadmap seeds.")
    return "\n".join(lines) + "\n"
