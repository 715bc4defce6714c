"""The real thing: mgcn-serve as a process on loopback, driven over HTTP and websocket, then SIGTERM."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from service.process.healthcheck import probe_url
from tests.conftest import free_port, make_settings, stream_then_sigterm, walking_poses


@pytest.mark.slow
def test_real_server_predicts_streams_and_stops_cleanly_on_sigterm(start_server):
    process, base, port = start_server()
    poses = walking_poses()
    for horizon in (10, 25):
        answer = httpx.post(f"{base}/v1/predict", json={"poses": poses.tolist(), "horizon": horizon}, timeout=10)
        assert answer.status_code == 200 and len(answer.json()["frames"]) == horizon
    # an over-limit body sent chunked over a real socket (no Content-Length): refused as the bytes arrive
    too_big = b'{"poses": [' + b"[[0, 0, 0]]," * 200_000 + b"[[0, 0, 0]]]}"
    pieces = (too_big[start:start + 65536] for start in range(0, len(too_big), 65536))
    refused = httpx.post(f"{base}/v1/predict", content=pieces, headers={"content-type": "application/json"},
                         timeout=30)
    assert refused.status_code == 413 and refused.json()["error"]["code"] == "payload_too_large"

    assert stream_then_sigterm(process, port, poses) == 1001
    assert process.wait(timeout=15) == 0


@pytest.mark.slow
def test_a_drain_answers_not_ready_but_still_serves_then_stops(start_server):
    process, base, _ = start_server(MGCN_DRAIN_S="2")
    body = {"poses": walking_poses().tolist(), "horizon": 10}
    process.send_signal(signal.SIGTERM)
    time.sleep(0.5)
    ready = httpx.get(f"{base}/readyz", timeout=5)
    assert ready.status_code == 503 and "draining" in ready.json()["detail"]
    assert httpx.post(f"{base}/v1/predict", json=body, timeout=10).status_code == 200  # still in service
    assert process.poll() is None
    assert process.wait(timeout=15) == 0


def test_a_corrupt_model_fails_start_up_with_its_name(tmp_path):
    (tmp_path / "broken.onnx").write_bytes(b"not a model")
    result = subprocess.run([sys.executable, "-m", "service.process.cli", "--port", str(free_port()),
                             "--models", str(tmp_path)], capture_output=True, text=True, timeout=60)
    assert result.returncode != 0
    assert "broken.onnx" in result.stderr and "Traceback" not in result.stderr


def _log_events(path: str) -> list[str]:
    return [json.loads(line).get("message", "") for line in Path(path).read_text().splitlines() if line.startswith("{")]


@pytest.mark.slow
def test_ready_is_logged_once_bound_and_a_taken_port_fails_without_it(start_server):
    process, _, port = start_server()
    assert _log_events(process.log_path).count("ready") == 1
    taken = subprocess.run([sys.executable, "-m", "service.process.cli", "--port", str(port)], capture_output=True,
                           text=True, timeout=60)
    assert taken.returncode != 0
    output = taken.stdout + taken.stderr
    assert '"message":"ready"' not in output and "address already in use" in output


def non_loopback_address() -> str | None:
    """This machine's address on its default route (no packet is sent), or None where it has none."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect(("192.0.2.1", 9))  # TEST-NET-1: any routable address picks the outgoing interface
        except OSError:
            return None
        address = probe.getsockname()[0]
    return None if address.startswith("127.") else address


def test_the_healthcheck_probes_where_the_server_listens():
    assert probe_url(make_settings(host="0.0.0.0", port=8000)) == "http://127.0.0.1:8000/healthz"
    assert probe_url(make_settings(host="::", port=8000)) == "http://[::1]:8000/healthz"
    assert probe_url(make_settings(host="10.1.2.3", port=9000)) == "http://10.1.2.3:9000/healthz"
    assert probe_url(make_settings(host="fd00::2", port=9000)) == "http://[fd00::2]:9000/healthz"


@pytest.mark.slow
def test_the_healthcheck_reaches_a_server_bound_to_one_private_address(start_server):
    address = non_loopback_address()
    if address is None:
        pytest.skip("this machine has no non-loopback IPv4 address")
    _, _, port = start_server(host=address)
    probe = [sys.executable, "-m", "service.process.healthcheck"]
    environment = {**os.environ, "MGCN_PORT": str(port)}
    assert subprocess.run(probe, env={**environment, "MGCN_HOST": address}, timeout=30).returncode == 0
    missed = subprocess.run(probe, env={**environment, "MGCN_HOST": "127.0.0.1"}, capture_output=True, timeout=30)
    assert missed.returncode != 0  # not listening on loopback: the old probe would have failed this container


@pytest.mark.slow
def test_the_container_healthcheck_follows_the_port_setting(start_server):
    _, _, port = start_server()
    probe = [sys.executable, "-m", "service.process.healthcheck"]
    assert subprocess.run(probe, env={**os.environ, "MGCN_PORT": str(port)}, timeout=30).returncode == 0
    assert subprocess.run(probe, env={**os.environ, "MGCN_PORT": str(free_port())}, capture_output=True,
                          timeout=30).returncode != 0
