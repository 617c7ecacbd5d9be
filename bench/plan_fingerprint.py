"""Fingerprints of what the planner answers on the benchmark scenes: run it before and after a
change that must not change behaviour (a refactor) and compare the two files bit for bit.

Each scene (the paper's four static ones and the swapping lanes) is planned for a fixed set
of start/goal pairs (social, naive, capped at 1.2 x the naive length, unrefined), a 6 x 6
cost matrix and a shortest-path tree; every float array of the answers (paths, profiles,
matrices, trees) is hashed exactly (its bytes), and the totals, the detour outcome (its
lower bound aside: a bound, not an answer) and the matrix's problems are kept readable. It
runs on trees from before core's packages too. Writes ``bench/results/plan_fingerprint.json``
(or the path given) and prints one line per scene.

    .venv/bin/python bench/plan_fingerprint.py [out.json]
"""

from __future__ import annotations

import hashlib
import json
import sys
from itertools import product
from pathlib import Path

import numpy as np

from core import FreeSpace, Objective, Planner, RoadmapParams, TreeDirection
try:
    from core.paper import SCENARIOS, TIME_SCENARIOS
except ImportError:  # a tree from before core's packages (to compare against)
    from core.scenarios import SCENARIOS, TIME_SCENARIOS

SAMPLES = 3000
OUT = Path(__file__).parent / "results" / "plan_fingerprint.json"


def digest(*arrays) -> str:
    """sha256 over the exact bytes of each array (float64, C order), 16 hex digits."""
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(np.asarray(a, dtype=np.float64)).tobytes())
    return h.hexdigest()[:16]


def totals_row(t) -> list[float]:
    return [t.objective, t.invasiveness, t.duration, t.length]


def points(scene, count: int, seed: int) -> np.ndarray:
    """``count`` free points of the scene's field, drawn from a fixed seed."""
    field = scene.field
    xmin, ymin, xmax, ymax = field.bounds
    rng = np.random.default_rng(seed)
    free = FreeSpace(field, 0.5)  # well clear of the roadmap's own clearance
    chosen: list[np.ndarray] = []
    while len(chosen) < count:
        p = rng.uniform((xmin, ymin), (xmax, ymax))
        if free.contains(p)[0]:
            chosen.append(p)
    return np.array(chosen)


def fingerprint(name: str, scene) -> dict:
    planner = Planner(scene.field)
    params = RoadmapParams(samples=SAMPLES, seed=7)
    ends = [(scene.start, scene.goal), (scene.goal, scene.start)]
    extra = points(scene, 6, 11)
    ends += [(tuple(extra[i]), tuple(extra[5 - i])) for i in range(3)]
    departures = (None, 120.0) if planner.time_dependent else (None,)
    answers = {}
    for objective in (Objective.SOCIAL, Objective.NAIVE):
        for refine in (True, False):
            for detour in (None, 1.2):
                key = f"{objective.value}/refine={refine}/max_detour={detour}"
                rows = []
                for (start, goal), depart in product(ends, departures):
                    try:
                        r = planner.plan(start, goal, roadmap=params, objective=objective,
                                         refine=refine, max_detour=detour, depart_at=depart)
                    except Exception as error:  # a scene pair may be unconnected
                        rows.append(type(error).__name__)
                        continue
                    rows.append({"path": digest(r.path), "baseline": digest(r.baseline_path),
                                 "totals": totals_row(r.totals),
                                 "baseline_totals": totals_row(r.baseline),
                                 "roadmap_objective": r.roadmap_objective,
                                 "refined": r.refined,
                                 "profile": digest(r.profile.s, r.profile.t, r.profile.x,
                                                   r.profile.y, r.profile.speed,
                                                   r.profile.invasiveness_rate,
                                                   r.profile.invasiveness),
                                 "detour": None if r.detour is None else [
                                     r.detour.detour, r.detour.multiplier, r.detour.binding,
                                     r.detour.naive_only, r.detour.searches]})
                answers[key] = rows
    for depart in departures:
        m = planner.matrix(extra, extra[::-1], roadmap=params, depart_at=depart)
        answers[f"matrix/depart_at={depart}"] = [
            digest(m.objective, m.invasiveness, m.duration, m.length), m.trees_grown,
            [(p.side, p.index, type(p.error).__name__) for p in m.problems]]
    if not planner.time_dependent:
        tree = planner.tree(scene.goal, TreeDirection.TO_ROOT, params)
        answers["tree"] = digest(tree.weight, tree.parent, tree.criteria)
    return answers


def main() -> None:
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else OUT
    result = {}
    for name, make in {**SCENARIOS, **TIME_SCENARIOS}.items():
        result[name] = fingerprint(name, make())
        whole = hashlib.sha256(json.dumps(result[name], sort_keys=True).encode()).hexdigest()
        print(f"{name:16s} {whole[:16]}")
    out.write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
