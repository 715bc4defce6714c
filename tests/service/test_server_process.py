"""The real thing: mgcn-serve as a process on loopback, driven over HTTP and websocket, then SIGTERM."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys

import httpx
import numpy as np
import websockets

from tests.conftest import free_port
from tests.conftest import walking_poses


def test_real_server_predicts_streams_and_stops_cleanly_on_sigterm(start_server):
    process, base, port = start_server()
    poses = walking_poses()
    for horizon in (10, 25):
        answer = httpx.post(f"{base}/v1/predict", json={"poses": poses.tolist(), "horizon": horizon}, timeout=10)
        assert answer.status_code == 200 and len(answer.json()["frames"]) == horizon

    async def stream_then_terminate() -> int:
        async with websockets.connect(f"ws://127.0.0.1:{port}/v1/stream") as ws:
            await ws.send(json.dumps({"type": "hello", "horizon": 10}))
            assert json.loads(await ws.recv())["type"] == "ready"
            for seq, pose in enumerate(poses):
                await ws.send(json.dumps({"type": "pose", "seq": seq, "joints": pose.tolist()}))
            prediction = json.loads(await ws.recv())
            assert prediction["type"] == "prediction" and np.array(prediction["frames"]).shape == (10, 22, 3)
            process.send_signal(signal.SIGTERM)
            try:
                while True:
                    await asyncio.wait_for(ws.recv(), 10)
            except websockets.ConnectionClosed as closed:
                return closed.rcvd.code if closed.rcvd else -1

    assert asyncio.run(stream_then_terminate()) == 1001
    assert process.wait(timeout=15) == 0


def test_a_corrupt_model_fails_start_up_with_its_name(tmp_path):
    (tmp_path / "broken.onnx").write_bytes(b"not a model")
    result = subprocess.run([sys.executable, "-m", "service.cli", "--port", str(free_port()), "--models", str(tmp_path)],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode != 0
    assert "broken.onnx" in result.stderr and "Traceback" not in result.stderr
