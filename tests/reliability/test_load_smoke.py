"""A short load smoke: the real load generator against a real server, a few sessions for a few seconds, for
each deployment it can target (one process, two workers with Redis, two replicas behind HAProxy), and a
10-frame model, whose streams must ask for its own horizon."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("target, needs", [([], []), (["--model", "h36m-small-t10"], []),
                                           (["--workers", "2"], ["redis-server"]),
                                           (["--balancer"], ["redis-server", "haproxy"])])
def test_a_few_streaming_sessions_get_their_predictions_without_errors(tmp_path, target, needs):
    missing = [binary for binary in needs if shutil.which(binary) is None]
    if missing:
        pytest.skip(f"{', '.join(missing)} not installed (.ci/run installs them)")
    out = tmp_path / "load.json"
    result = subprocess.run([sys.executable, str(ROOT / "bench" / "load.py"), "--sessions", "4", "--duration", "4",
                             "--http-rate", "5", "--json", str(out), *target], capture_output=True, text=True,
                            timeout=180)
    assert result.returncode == 0, result.stdout + result.stderr
    run = json.loads(out.read_text())["runs"][0]
    assert run["errors"] == 0 and run["http_errors"] == 0 and run["http_requests"] > 0
    assert run["received"] >= 0.9 * run["expected"] > 0
    assert run["p99_ms"] < 1000 and run["rss_end_mib"] < 1024 * (1 + len(needs))
    # the server's CPU splits into its event loops and its inference lanes, and both did work
    assert 0 < run["event_loop_cores"] < run["server_cores"]
    assert run["event_loop_cpu_us_per_pose"] > 0 and run["other_threads_cpu_us_per_prediction"] > 0
