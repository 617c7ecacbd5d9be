"""Two source trees served side by side, measured at the same moments: a change's effect on
the hot paths, paired.

Run from the repository root, with the code to compare against in a worktree::

    git worktree add --detach /tmp/before COMMIT
    .venv/bin/python bench/ab_bench.py /tmp/before .               # before, this checkout
    .venv/bin/python bench/ab_bench.py /tmp/before . --quick       # about 3 minutes

This shared machine's speed moves by tens of percent within minutes, more than most changes
are worth, so figures from runs minutes apart do not compare code. Here both trees serve at
once (one uvicorn worker each, http_bench's field and its 20,000-sample roadmap, every goal's
trees warm) and every measurement alternates between them, the order flipping each round:

1. **wrk bursts**: plans (64 bodies in rotation, 16 connections), then GET /healthz, on one
   server and then the other: rates, the worker's CPU per request, plans as % of /healthz.
2. **Sequential warm plans**, each from a new start, sent to both servers in turn by a lean
   client (http.client, ready bytes): p50, the server's CPU a plan, the median of the paired
   per-plan differences, and whether the two answers were the same bytes (a change that
   should not move plans is checked on the way).
3. **Cold plans from nothing** (20,000 samples, a new seed each, the same seed for both),
   in turn with a pause between: median and min.

Serving one tree on both sides (``ab_bench.py . .``) shows the bench's own noise: a ratio
that far from 1 is not an effect. Writes ``bench/results/ab[-LABEL].json`` (every number,
both revisions, the machine) and ``ab[-LABEL].md`` (the table, also printed).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from hot_bench import (
    BODIES,
    CONNECTIONS,
    GOALS,
    git_revision,
    log,
    machine,
    wrk_healthz,
)
from http_bench import (
    SAMPLES,
    LeanClient,
    Server,
    field_body,
    free_points,
    plan_body,
    plan_path,
    run_load,
    server_cpu,
    upload_and_build,
    warm_every_worker,
)

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
Row = dict[str, Any]

#: Seconds between cold plans, so that one's stored roadmap is written before the next.
COLD_PAUSE_S = 0.5
#: First seed of the cold plans' roadmaps (the warm roadmap is seed 0).
COLD_SEED = 50_000


@dataclass(frozen=True)
class Schedule:
    """How much of each measurement one run makes."""

    rounds: int
    burst_s: float
    sequential: int
    cold: int


def schedule_of(args: argparse.Namespace) -> Schedule:
    quick = Schedule(rounds=4, burst_s=4.0, sequential=400, cold=4)
    full = Schedule(rounds=6, burst_s=5.0, sequential=2000, cold=8)
    base = quick if args.quick else full
    return Schedule(args.rounds or base.rounds, args.seconds or base.burst_s,
                    args.sequential if args.sequential is not None else base.sequential,
                    args.cold if args.cold is not None else base.cold)


@dataclass
class Side:
    """One tree's server and the field it plans on."""

    name: str
    server: Server
    field_id: str


def start_side(name: str, tree: Path, scratch: Path, goals: list[list[float]]) -> Side:
    """A one-worker server on ``tree``'s code with the field, its roadmap and every goal's
    trees ready."""
    data = scratch / f"data-{name}"
    data.mkdir()
    server = Server(1, data, scratch, str(tree))
    server.start(timeout=600.0)  # a new worktree compiles its kernels on the first start
    info = upload_and_build(server.base, json.dumps(field_body()).encode(), 600)
    side = Side(name, server, info["field_id"])
    warm_every_worker(server, plan_path(side.field_id), goals, np.random.default_rng(7), 300)
    log(f"{name}: {tree} on :{server.port}, warm")
    return side


def in_turn(sides: list[Side], round_: int) -> list[Side]:
    """Both sides, the order flipping every round."""
    return sides if round_ % 2 == 0 else sides[::-1]


def bursts(sides: list[Side], schedule: Schedule, bodies: list[Row], scratch: Path) -> dict[str, list]:
    """wrk on plans, then on /healthz, per side per round."""
    out: dict[str, list] = {s.name: [] for s in sides}
    for r in range(schedule.rounds):
        for side in in_turn(sides, r):
            load = run_load("wrk", side.server, plan_path(side.field_id), bodies, CONNECTIONS,
                            schedule.burst_s, scratch)
            health = wrk_healthz(side.server, schedule.burst_s)
            out[side.name].append({
                "plans_rps": load["ok_rps"], "plan_errors": load["errors"],
                "plan_cpu_ms": 1e3 * load["cpu_s"]["workers"] / max(1, load["requests"]),
                "healthz_rps": health["rps"], "healthz_errors": health["non_2xx"],
                "healthz_cpu_ms": 1e3 * health["cpu_s"]["workers"]
                / max(1, health["requests"])})
        log(f"  bursts round {r + 1}/{schedule.rounds}: " + ", ".join(
            f"{name} {rows[-1]['plans_rps']:.0f} plans/s" for name, rows in out.items()))
    return out


def sequential(sides: list[Side], schedule: Schedule, goals: list[list[float]]) -> Row:
    """Warm plans from new starts (``schedule.sequential`` > 0 of them), each to both sides
    in turn over kept-alive connections."""
    starts = free_points(np.random.default_rng(11), schedule.sequential)
    clients = {s.name: LeanClient(s.server.base) for s in sides}
    times: dict[str, list[float]] = {s.name: [] for s in sides}
    same = errors = 0
    cpu0 = {s.name: server_cpu(s.server) for s in sides}
    for i, start in enumerate(starts):
        body = json.dumps(plan_body(start, goals[i % len(goals)])).encode()
        answers = {}
        for side in in_turn(sides, i):
            seconds, status, content = clients[side.name].post(plan_path(side.field_id), body)
            errors += status != 200
            times[side.name].append(seconds)
            answers[side.name] = content
        same += len(set(answers.values())) == 1
    cpu = {s.name: server_cpu(s.server) - cpu0[s.name] for s in sides}
    for c in clients.values():
        c.close()
    a, b = (np.array(times[s.name]) for s in sides)
    n = len(starts)
    return {"plans": len(starts), "errors": errors, "identical_answers": same,
            **{s.name: {"p50_ms": 1e3 * float(np.median(times[s.name])),
                        "p90_ms": 1e3 * float(np.percentile(times[s.name], 90)),
                        "server_cpu_ms": 1e3 * cpu[s.name] / n} for s in sides},
            "paired_difference_ms": 1e3 * float(np.median(b - a))}


def cold(sides: list[Side], schedule: Schedule, goals: list[list[float]]) -> Row:
    """Cold plans from nothing: a roadmap of a new seed each, the same seeds on both sides."""
    start = free_points(np.random.default_rng(13), 1)[0]
    times: dict[str, list[float]] = {s.name: [] for s in sides}
    for i in range(schedule.cold):
        body = json.dumps({**plan_body(start, goals[0]),
                           "roadmap": {"samples": SAMPLES, "seed": COLD_SEED + i}}).encode()
        for side in in_turn(sides, i):
            client = LeanClient(side.server.base)
            seconds, status, content = client.post(plan_path(side.field_id), body)
            client.close()
            if status != 200:
                raise RuntimeError(f"cold plan on {side.name}: HTTP {status}: {content[:300]!r}")
            times[side.name].append(seconds)
            time.sleep(COLD_PAUSE_S)
    return {name: {"median_s": float(np.median(v)), "min_s": float(np.min(v)), "runs_s": v}
            for name, v in times.items()}


def summarise(burst_rows: dict[str, list]) -> dict[str, Row]:
    """Medians over rounds of each side's burst figures."""
    out = {}
    for name, rows in burst_rows.items():
        med = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
        med["plans_pct_of_healthz"] = 100 * float(np.median(
            [r["plans_rps"] / r["healthz_rps"] for r in rows]))
        out[name] = med
    return out


def render(results: Row) -> str:
    a, b = results["sides"]
    rev = results["revisions"]
    m = results["machine"]
    burst = results.get("bursts_median", {})
    def revision(name: str) -> str:
        r = rev[name]
        subject = r["subject"] if len(r["subject"]) <= 90 else r["subject"][:89] + "..."
        changes = " + changes" if r["dirty"] else ""
        return f"- {name}: `{r['tree']}`, commit {r['commit'][:10]} ({subject}){changes}"

    lines = [f"# Side by side: {a} against {b}", "",
             f"`{results['command']}`, {results['started']}, {results['seconds']:.0f} s in all.",
             "", revision(a), revision(b),
             (f"- machine: {m['cpus']} CPUs, load average {m['load_average'][0]:.1f}, "
              f"10M-iteration Python loop {m['python_loop_10M_s']:.1f} s"), "",
             f"| what | {a} | {b} | {b} / {a} |", "|---|---|---|---|"]

    def row(label: str, x: float, y: float, fmt: str) -> None:
        lines.append(f"| {label} | {x:{fmt}} | {y:{fmt}} | {y / x:.3f} |")

    if burst:
        p = results["schedule"]
        tail = f" (wrk, {p['rounds']} rounds of {p['burst_s']:g} s, medians)"
        row("warm plans/s" + tail, burst[a]["plans_rps"], burst[b]["plans_rps"], ".0f")
        row("worker CPU a plan, ms", burst[a]["plan_cpu_ms"], burst[b]["plan_cpu_ms"], ".3f")
        row("GET /healthz/s", burst[a]["healthz_rps"], burst[b]["healthz_rps"], ".0f")
        row("worker CPU a /healthz, ms", burst[a]["healthz_cpu_ms"],
            burst[b]["healthz_cpu_ms"], ".3f")
        row("plans as % of /healthz's rate", burst[a]["plans_pct_of_healthz"],
            burst[b]["plans_pct_of_healthz"], ".1f")
    seq = results.get("sequential")
    if seq:
        row(f"sequential warm plan p50, ms ({seq['plans']} each, in turn)",
            seq[a]["p50_ms"], seq[b]["p50_ms"], ".3f")
        row("sequential server CPU a plan, ms", seq[a]["server_cpu_ms"],
            seq[b]["server_cpu_ms"], ".3f")
    cold_ = results.get("cold")
    if cold_:
        row(f"cold 20k plan, median s ({len(cold_[a]['runs_s'])} each, in turn)",
            cold_[a]["median_s"], cold_[b]["median_s"], ".3f")
    if seq:
        lines += ["", (f"Paired sequential difference ({b} - {a}), median: "
                       f"{seq['paired_difference_ms'] * 1e3:.0f} us. Identical answers: "
                       f"{seq['identical_answers']} of {seq['plans']}. "
                       f"Errors: {seq['errors']}.")]
    errors = {n: sum(r["plan_errors"] + r["healthz_errors"] for r in rows)
              for n, rows in results.get("bursts", {}).items()}
    if errors:
        lines.append(f"Load errors (non-2xx or socket): {errors}.")
    return "\n".join(lines) + "\n"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("a", type=Path, help="first source tree (e.g. the code before)")
    parser.add_argument("b", type=Path, help="second source tree (e.g. this checkout: .)")
    parser.add_argument("--quick", action="store_true", help="fewer rounds and plans")
    parser.add_argument("--rounds", type=int, help="wrk rounds (each: both sides)")
    parser.add_argument("--seconds", type=float, help="seconds of each wrk burst")
    parser.add_argument("--sequential", type=int, help="sequential plans per side (0: none)")
    parser.add_argument("--cold", type=int, help="cold plans per side (0: none)")
    parser.add_argument("--label", default="", help="suffix of the result files")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    trees = [args.a.resolve(), args.b.resolve()]
    for tree in trees:
        if not (tree / "service").is_dir() or not (tree / "core").is_dir():
            parser.error(f"{tree} has no core/ and service/ folders")
    schedule = schedule_of(args)
    names = ["A", "B"]
    began, started = time.perf_counter(), time.strftime("%Y-%m-%d %H:%M")
    goals = free_points(np.random.default_rng(1), GOALS)
    bodies = [plan_body(s, goals[i % GOALS])
              for i, s in enumerate(free_points(np.random.default_rng(3), BODIES))]
    results: Row = {"command": "python bench/ab_bench.py " + " ".join(sys.argv[1:]),
                    "started": started, "schedule": schedule.__dict__, "sides": names,
                    "revisions": {n: git_revision(t) for n, t in zip(names, trees)},
                    "machine": machine()}
    sides: list[Side] = []
    with tempfile.TemporaryDirectory(prefix="ab-bench-") as tmp:
        scratch = Path(tmp)
        try:
            for name, tree in zip(names, trees):
                sides.append(start_side(name, tree, scratch, goals))
            if schedule.rounds:
                results["bursts"] = bursts(sides, schedule, bodies, scratch)
                results["bursts_median"] = summarise(results["bursts"])
            if schedule.sequential:
                results["sequential"] = sequential(sides, schedule, goals)
                log("  sequential done")
            if schedule.cold:
                results["cold"] = cold(sides, schedule, goals)
                log("  cold done")
        finally:
            for side in sides:
                side.server.stop()
    results["seconds"] = time.perf_counter() - began
    suffix = f"-{args.label}" if args.label else ""
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"ab{suffix}.json").write_text(json.dumps(results, indent=2) + "\n")
    text = render(results)
    (args.out / f"ab{suffix}.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
