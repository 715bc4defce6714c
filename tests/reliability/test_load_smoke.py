"""A short load smoke: the real load generator against a real server, a few sessions for a few seconds, for
each deployment it can target (one process, two workers with Redis, two replicas behind HAProxy), and a
10-frame model, whose streams must ask for its own horizon. It checks that everything answered is right and
nothing failed, not how fast: the machine may be busy, and bench/load.py is the measurement."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("target, needs, kind", [([], [], "single"), (["--model", "h36m-small-t10"], [], "single"),
                                                 (["--workers", "2"], ["redis-server"], "workers"),
                                                 (["--balancer"], ["redis-server", "haproxy"], "balancer")])
def test_a_few_streaming_sessions_get_their_predictions_without_errors(tmp_path, target, needs, kind):
    missing = [binary for binary in needs if shutil.which(binary) is None]
    if missing:
        pytest.skip(f"{', '.join(missing)} not installed (.ci/run installs them)")
    out = tmp_path / "load.json"
    result = subprocess.run([sys.executable, "-m", "bench.load", "--sessions", "4", "--duration", "4",
                             "--http-rate", "5", "--json", str(out), *target], cwd=ROOT, capture_output=True,
                            text=True, timeout=180, check=False)
    assert result.returncode == 0, result.stdout + result.stderr
    run = json.loads(out.read_text())[kind]["runs"][0]  # the results document keys each run by its kind
    # correctness, not speed (bench/ measures that): no error message and no failed connection or request on
    # any stream or HTTP call (4 streams cannot fill a model's queue: nothing is shed); predictions arrived,
    # never more than the windows due (a stream answers only the newest window when poses come faster than
    # predictions, which on a loaded machine drops some, by design); their latencies were measured
    assert run["errors"] == 0 and run["http_errors"] == 0 and run["http_requests"] > 0
    assert 0 < run["received"] <= run["expected"], (run["received"], run["expected"])
    assert 0 < run["p50_ms"] <= run["p99_ms"]
    assert run["rss_end_mib"] < 1024 * (1 + len(needs))
    # the server's CPU splits into its event loops and its inference lanes, and both did work
    assert 0 < run["event_loop_cores"] < run["server_cores"]
    assert run["event_loop_cpu_us_per_pose"] > 0 and run["other_threads_cpu_us_per_prediction"] > 0


def test_the_floor_runs_pair_each_run_and_answer_every_pose(tmp_path):
    """--floor: each run is paired with one against the framework floor, which answers every pose the service
    would (from the 10th of a stream on) with a prediction the load generator can read, so the two event loops'
    costs compare like for like."""
    out = tmp_path / "load.json"
    result = subprocess.run([sys.executable, "-m", "bench.load", "--sessions", "3", "--duration", "3", "--repeats",
                             "2", "--http-rate", "0", "--floor", "--json", str(out)], cwd=ROOT,
                            capture_output=True, text=True, timeout=240, check=False)
    assert result.returncode == 0, result.stdout + result.stderr
    document = json.loads(out.read_text())["single"]
    assert len(document["runs"]) == len(document["floor_runs"]) == 2
    for floor in document["floor_runs"]:
        assert floor["errors"] == 0 and 0 < floor["received"] <= floor["expected"]
        assert floor["event_loop_cpu_us_per_pose"] > 0 and floor["mean_batch"] is None
    assert "x the floor" in result.stdout
