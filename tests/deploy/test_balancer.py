"""Two mgcn-serve replicas behind Debian's HAProxy, running deploy/haproxy.cfg itself, sharing a real Redis:
sessions across replicas, a replica killed mid-session, and a rolling restart under steady traffic."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from mgcn_client import MotionClient
from service.app import WEB_DIR
from tests.conftest import free_port, metric_value, walking_poses

pytestmark = [pytest.mark.deploy, pytest.mark.slow]

CONFIG = Path(__file__).resolve().parents[2] / "deploy" / "haproxy.cfg"
CLIP = np.array(json.loads((WEB_DIR / "clip_cmu_walking.json").read_text())["frames"], np.float32)


@pytest.fixture
def cluster(start_server, redis_server):
    """{"balancer": url, "replicas": [(process, base, port)], "start": restart a replica on its port}."""
    binary = shutil.which("haproxy")
    if binary is None:
        pytest.skip("haproxy is not installed (Debian: apt install haproxy; .ci/run installs it)")
    env = {"MGCN_SESSION_STORE": redis_server.url, "MGCN_DRAIN_S": "3"}  # as deploy/compose.yaml runs them
    replicas = [start_server(**env) for _ in range(2)]
    port = free_port()
    balancer_env = {**os.environ, "MGCN_BALANCER_BIND": f"127.0.0.1:{port}",
           "MGCN_REPLICA_1": f"127.0.0.1:{replicas[0][2]}", "MGCN_REPLICA_2": f"127.0.0.1:{replicas[1][2]}"}
    balancer = subprocess.Popen([binary, "-db", "-f", str(CONFIG)], env=balancer_env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    with MotionClient(base) as client:
        client.wait_ready(20, poll_s=0.1)
    time.sleep(1.5)  # both replicas marked up by their first health checks

    def restart(index: int) -> None:
        replicas[index] = start_server(port=replicas[index][2], **env)

    yield {"balancer": base, "replicas": replicas, "restart": restart}
    balancer.terminate()
    balancer.wait(timeout=10)


def appends_on(replica_base: str) -> float:
    text = httpx.get(f"{replica_base}/metrics").text
    return metric_value(text, "mgcn_requests_total", route="/v1/sessions/{session_id}/poses", status="200")


def test_sessions_alternate_between_replicas_and_match_one_process(cluster, registry):
    base = cluster["balancer"]
    poses = walking_poses(14)
    reference = registry.models["h36m-small-t10"].predict(poses[-10:].reshape(1, 10, -1).astype(np.float32))[0]
    session_id = httpx.post(f"{base}/v1/sessions", json={"horizon": 10}).json()["session_id"]
    for pose in poses:
        answer = httpx.post(f"{base}/v1/sessions/{session_id}/poses", json={"poses": [pose.tolist()]})
        assert answer.status_code == 200
    frames = np.array(answer.json()["prediction"]["frames"]).reshape(10, -1)
    np.testing.assert_allclose(frames, reference, atol=1e-3)
    served = [appends_on(b) for _, b, _ in cluster["replicas"]]
    assert served == [7, 7]  # round robin: every other append on each replica


def test_a_replica_killed_mid_session_loses_no_pose(cluster):
    base, replicas = cluster["balancer"], cluster["replicas"]
    poses = walking_poses(20)
    session_id = httpx.post(f"{base}/v1/sessions", json={"horizon": 10}).json()["session_id"]
    for pose in poses[:7]:
        assert httpx.post(f"{base}/v1/sessions/{session_id}/poses", json={"poses": [pose.tolist()]}).status_code == 200
    replicas[0][0].send_signal(signal.SIGKILL)
    replicas[0][0].wait()
    for pose in poses[7:]:  # the balancer retries what never reached the dead replica on the other one
        assert httpx.post(f"{base}/v1/sessions/{session_id}/poses", json={"poses": [pose.tolist()]}).status_code == 200
    assert httpx.get(f"{base}/v1/sessions/{session_id}").json()["received"] == 20


def test_a_stream_reconnects_through_the_balancer_when_its_replica_dies(cluster):
    base, replicas = cluster["balancer"], cluster["replicas"]

    def kill_mid_stream():
        for index, pose in enumerate(CLIP[:60]):
            if index == 25:  # kill the replica that holds the stream
                holder = next(p for p, b, _ in replicas if metric_value(httpx.get(f"{b}/metrics").text,
                                                                         "mgcn_active_streams") == 1)
                holder.send_signal(signal.SIGKILL)
            yield pose

    with MotionClient(base) as client:
        predictions = list(client.stream(kill_mid_stream(), horizon=10, model="cmu-small-t25", fps=50))
    seqs = [p.seq for p in predictions]
    # answers in order, each of a window that was due, valid, and the stream carried on after the kill to the
    # last pose (how many windows in between were superseded by newer ones depends on the machine's speed)
    assert seqs == sorted(seqs) and set(seqs) <= set(range(9, 60)), seqs
    assert seqs[-1] == 59 and any(s > 25 for s in seqs)
    assert all(p.frames.shape == (10, 25, 3) and np.isfinite(p.frames).all() for p in predictions)


def test_a_rolling_restart_under_steady_traffic_fails_no_request(cluster):
    """Every request during the restarts answers 200, and requests were made while each replica was down: the
    phases wait for the traffic rather than the traffic being judged by its rate (the machine may be busy)."""
    base, replicas = cluster["balancer"], cluster["replicas"]
    window = {"poses": walking_poses().tolist(), "horizon": 10}
    phase = ["steady"]
    results: list[tuple[str, int]] = []  # (the phase a request began in, its status; -1: no answer)
    stop = threading.Event()

    def traffic() -> None:
        with httpx.Client(base_url=base, timeout=10) as http:
            while not stop.is_set():
                began = phase[0]
                try:
                    results.append((began, http.post("/v1/predict", json=window).status_code))
                except httpx.HTTPError:
                    results.append((began, -1))
                time.sleep(0.01)

    def requests_in(name: str, at_least: int) -> None:
        deadline = time.monotonic() + 60
        while sum(began == name for began, _ in results) < at_least and time.monotonic() < deadline:
            time.sleep(0.05)

    sender = threading.Thread(target=traffic)
    sender.start()
    try:
        requests_in("steady", 5)
        for index in (0, 1):
            process = replicas[index][0]
            phase[0] = f"replica {index} down"
            process.send_signal(signal.SIGTERM)  # drains: out of rotation, stops accepting, finishes, exit 0
            assert process.wait(timeout=30) == 0
            cluster["restart"](index)
            requests_in(f"replica {index} down", 1)
            time.sleep(1.5)  # marked up again by the balancer's health check
            phase[0] = f"replica {index} back"
            requests_in(f"replica {index} back", 5)
    finally:
        stop.set()
        sender.join()
    statuses = [status for _, status in results]
    assert set(statuses) == {200}, {code: statuses.count(code) for code in set(statuses)}
    for name in ("steady", "replica 0 down", "replica 0 back", "replica 1 down", "replica 1 back"):
        assert any(began == name for began, _ in results), name
