"""The quick soak (``bench/soak_bench.py --quick``) as one test: 60 s of mixed load from two
tenants on 2 replicas behind HAProxy on one PostgreSQL store, one replica SIGKILLed 25 s in
and restarted.

Checked: every acknowledged upload (and estimate) is readable at the end; no 500 ever; the
only 5xx are 502/503, and they and any transport error (an answer cut by the kill) end
within a few seconds of the fault (kill to HAProxy seeing the replica up again); no error
at all away from the fault. Skipped where PostgreSQL's server binaries or HAProxy are not
installed (``apt-get install postgresql haproxy``).
"""

from __future__ import annotations

import glob
import shutil
import sys

import pytest

from tests.service.servers import ROOT

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not shutil.which("haproxy"), reason="HAProxy is not installed"),
    pytest.mark.skipif(not glob.glob("/usr/lib/postgresql/*/bin/pg_ctl"),
                       reason="PostgreSQL server binaries are not installed"),
]

#: Seconds after the fault ended (the restarted replica is UP in HAProxy) in which
#: failures still count as the fault's.
WINDOW = 3.0


def test_quick_soak_with_one_replica_killed(postgres_server, postgres_url, tmp_path):
    sys.path.insert(0, str(ROOT / "bench"))
    import soak_bench

    args = soak_bench.parse(["--quick", "--window", str(WINDOW), "--out", str(tmp_path)])
    res = soak_bench.run(args, database=(postgres_server, postgres_url))
    print("\n" + soak_bench.render(res))

    assert not res["harness_errors"], res["harness_errors"]
    assert [f["what"] for f in res["faults"]] == ["kill r0"], res["faults"]
    assert res["faults"][0]["ended"] is not None, "the killed replica never came back"
    uploads = res["uploads"]
    assert uploads["acknowledged"] > 20 and uploads["percent"] == 100.0, uploads
    assert res["totals"]["status_500"] == 0, (res["outcomes_5xx"], res["replica_errors"])
    bad_5xx = [o for o in res["outcomes_5xx"] if o["status"] not in (None, 502, 503)]
    assert not bad_5xx, bad_5xx
    outside = {op: v["errors_outside"] for op, v in res["operations"].items()
               if v["errors_outside"]}
    assert not outside, (outside, res["outcomes_5xx"], res["faults"], res["replica_errors"])
    # Whatever failed near the kill: an answer cut by the SIGKILL (at most one per client)
    # or a retryable 502/503 (HAProxy's retries and redispatch hide most).
    cut = [o for o in res["outcomes_5xx"] if o["status"] is None]
    assert len(cut) <= res["settings"]["clients"] + 1, cut
    assert res["totals"]["requests"] > 200, res["totals"]
