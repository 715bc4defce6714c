"""mgcn-serve --workers: several processes on one port sharing sessions through a real Redis, metrics summed
over the workers, a refusal without a shared store, and a clean drain on SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.conftest import free_port, metric_value, stream_then_sigterm, walking_poses


def test_more_than_one_worker_needs_a_shared_session_store():
    result = subprocess.run([sys.executable, "-m", "service.process.cli", "--workers", "2", "--port", str(free_port())],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode != 0 and "MGCN_SESSION_STORE" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.slow
def test_two_workers_share_sessions_and_metrics_and_drain_on_sigterm(start_server, redis_server, registry,
                                                                        tmp_path):
    metrics_dir = tmp_path / "metrics"
    process, base, port = start_server(MGCN_WORKERS="2", MGCN_SESSION_STORE=redis_server.url,
                                       PROMETHEUS_MULTIPROC_DIR=str(metrics_dir))
    poses = walking_poses()
    reference = registry.models["h36m-small-t10"].predict(poses.reshape(1, 10, -1).astype(np.float32))[0]
    session_id = httpx.post(f"{base}/v1/sessions", json={"horizon": 10}).json()["session_id"]
    for pose in poses[:-1]:  # a new connection each time: the kernel spreads them over the workers
        assert httpx.post(f"{base}/v1/sessions/{session_id}/poses", json={"poses": [pose.tolist()]}).status_code == 200
    answer = httpx.post(f"{base}/v1/sessions/{session_id}/poses", json={"poses": [poses[-1].tolist()]}).json()
    np.testing.assert_allclose(np.array(answer["prediction"]["frames"]).reshape(10, -1), reference, atol=1e-3)
    def served_by() -> set[str]:
        return {path.stem.rsplit("_", 1)[1] for path in metrics_dir.glob("counter_*.db")}

    asked = 0
    while len(served_by()) < 2 and asked < 500:  # the kernel hands each connection to whichever worker
        httpx.get(f"{base}/v1/models")         # accepts first: ask until both did
        asked += 1
    assert len(served_by()) == 2  # both workers answered requests
    text = httpx.get(f"{base}/metrics").text  # any worker reports every worker's counts
    assert metric_value(text, "mgcn_requests_total", route="/v1/sessions/{session_id}/poses", status="200") == 10
    assert metric_value(text, "mgcn_requests_total", route="/v1/models", status="200") == asked

    assert stream_then_sigterm(process, port, poses) == 1001
    assert process.wait(timeout=30) == 0


def _workers(supervisor: int) -> set[int]:
    """The supervisor's live worker processes (spawned ones: not multiprocessing's resource tracker)."""
    found = set()
    for pid in Path(f"/proc/{supervisor}/task/{supervisor}/children").read_text().split():
        try:
            if b"spawn_main" in Path(f"/proc/{pid}/cmdline").read_bytes():
                found.add(int(pid))
        except FileNotFoundError:  # it ended meanwhile
            pass
    return found


def _wait_for(condition, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


@pytest.mark.slow
def test_a_dead_worker_is_replaced_and_a_stop_while_a_replacement_starts_exits_0(start_server, redis_server,
                                                                                  tmp_path):
    metrics_dir = tmp_path / "metrics"
    process, base, _ = start_server(MGCN_WORKERS="2", MGCN_SESSION_STORE=redis_server.url,
                                    PROMETHEUS_MULTIPROC_DIR=str(metrics_dir))
    first = _workers(process.pid)
    assert len(first) == 2
    victim = min(first)
    os.kill(victim, signal.SIGKILL)
    _wait_for(lambda: len(_workers(process.pid) - first) == 1)  # the supervisor started another
    (replacement,) = _workers(process.pid) - first

    def replacement_served() -> bool:
        httpx.get(f"{base}/v1/models")  # the kernel hands each connection to whichever worker accepts first
        return any(path.stem.endswith(f"_{replacement}") for path in metrics_dir.glob("counter_*.db"))
    _wait_for(replacement_served)

    os.kill(replacement, signal.SIGKILL)
    _wait_for(lambda: len(_workers(process.pid) - first - {replacement}) == 1)
    process.send_signal(signal.SIGTERM)  # while the second replacement still loads its models: nothing to drain
    assert process.wait(timeout=60) == 0


@pytest.mark.slow
def test_a_stop_during_a_restart_pause_starts_no_worker(start_server, redis_server):
    process, _, _ = start_server(MGCN_WORKERS="2", MGCN_SESSION_STORE=redis_server.url)
    (victim, survivor) = sorted(_workers(process.pid))
    os.kill(victim, signal.SIGKILL)
    _wait_for(lambda: not Path(f"/proc/{victim}").exists())  # reaped: the supervisor saw it die
    process.send_signal(signal.SIGTERM)  # within the pause before its replacement
    assert process.wait(timeout=60) == 1  # a worker died without draining
    assert not Path(f"/proc/{survivor}").exists()
