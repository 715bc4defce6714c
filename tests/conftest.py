"""Shared fixtures: the real data folder (or a clear skip), the shipped models, the app, a real server."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import redis
from fastapi.testclient import TestClient

from mgcn_client import MotionClient
from model.data import default_data_root
from service.app import create_app
from service.runtime.registry import ModelRegistry
from service.settings import BUNDLED_MODELS, Settings

DATA_ROOT = default_data_root()
REFERENCE = DATA_ROOT / "reference"


def require_data(*parts: str) -> Path:
    path = DATA_ROOT.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real data not present at {path} (set MGCN_DATA_ROOT to run this test)")
    return path


@pytest.fixture
def data_root() -> Path:
    return require_data()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_process(models_dir: Path = BUNDLED_MODELS, port: int | None = None, host: str = "127.0.0.1",
                   **env: str):
    """mgcn-serve as a real process on a free port of `host` (loopback), once ready: (process, base_url, port).

    Its log goes to a file: an unread pipe would fill up and block the server mid-test.
    """
    import tempfile

    port = port or free_port()
    log = tempfile.NamedTemporaryFile(prefix="mgcn-serve-", suffix=".log", delete=False)
    process = subprocess.Popen(
        [sys.executable, "-m", "service.process.cli", "--port", str(port), "--models", str(models_dir)],
        env={**os.environ, "MGCN_THREADS": "1", "MGCN_HOST": host, **env}, stdout=log, stderr=subprocess.STDOUT,
        text=True)
    process.log_path = log.name
    base = f"http://{host}:{port}"
    try:
        with MotionClient(base) as client:
            client.wait_ready(60, poll_s=0.2, still_starting=lambda: process.poll() is None)
        return process, base, port
    except TimeoutError:
        process.kill()
        pytest.fail(f"server did not become ready: {Path(log.name).read_text()[-3000:]}")


def _stop_process(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.kill()
        process.wait()
    Path(process.log_path).unlink(missing_ok=True)


@pytest.fixture
def start_server():
    """A factory of real server processes, all stopped after the test."""
    processes = []

    def start(models_dir: Path = BUNDLED_MODELS, port: int | None = None, host: str = "127.0.0.1", **env: str):
        started = _start_process(models_dir, port, host, **env)
        processes.append(started[0])
        return started

    yield start
    for process in processes:
        _stop_process(process)


@pytest.fixture(scope="session")
def models_dir():
    assert list(BUNDLED_MODELS.glob("*.onnx")), "the bundled models are missing from service/models"
    return BUNDLED_MODELS


def fresh_network(horizon: int, representation: str = "positions"):
    """A freshly initialised `small` network (seed 0) whose batch norms have real statistics from a few
    train-mode passes over inputs of its representation's scale (mm or rad), returned in eval mode."""
    import torch

    from model import build_model

    torch.manual_seed(0)
    network = build_model("small", horizon=horizon, representation=representation)
    nodes, scale = (66, 200.0) if representation == "positions" else (48, 0.5)
    network.train()
    with torch.no_grad():
        for _ in range(3):
            network(torch.randn(64, 10, nodes) * scale)
    return network.eval()


@pytest.fixture(scope="session")
def angle_models_dir(tmp_path_factory) -> Path:
    """A models folder with a freshly initialised angle (exp-map) network exported by the real export path, and
    the shipped position model for T=10; the round trip is checked against onnxruntime and FK directly."""
    pytest.importorskip("torch", reason="exporting a network needs the training install")
    from model.cards import attach_card
    from model.export import export_onnx, make_card, parity_error

    network = fresh_network(10, "expmap")
    folder = tmp_path_factory.mktemp("angle-models")
    path = folder / "h36m-fresh-expmap-t10.onnx"
    export_onnx(network, path)
    observed = np.random.default_rng(0).normal(scale=0.5, size=(9, 10, 48)).astype(np.float32)
    state = {"dataset": "h36m", "epoch": 0, "seconds": 0.0, "preset": "small"}
    attach_card(path, make_card(path.stem, network, state, None, parity_error(network, path, observed)))
    for suffix in (".onnx", ".json"):
        shutil.copy(BUNDLED_MODELS / f"h36m-small-t10{suffix}", folder)
    return folder


def make_settings(**overrides) -> Settings:
    return Settings(**{"threads": 1, **overrides})


@pytest.fixture(scope="session")
def registry(models_dir) -> ModelRegistry:
    return ModelRegistry.load(make_settings(models_dir=models_dir))


@pytest.fixture
def client(models_dir):
    with TestClient(create_app(make_settings(models_dir=models_dir))) as test_client:
        yield test_client


def walking_poses(frames: int = 10, joints: int = 22, seed: int = 0) -> np.ndarray:
    """A plausible moving pose sequence (mm): a fixed pose plus a smooth per-joint drift."""
    rng = np.random.default_rng(seed)
    base = rng.normal(scale=300, size=(1, joints, 3))
    drift = rng.normal(scale=8, size=(1, joints, 3))
    return base + drift * np.arange(frames)[:, None, None]


def metric_value(text: str, name: str, **labels: str) -> float:
    """Sum of the Prometheus samples called `name` whose labels include `labels` (0 when there is none)."""
    from prometheus_client.parser import text_string_to_metric_families

    return sum(sample.value for family in text_string_to_metric_families(text) for sample in family.samples
               if sample.name == name and labels.items() <= sample.labels.items())


class RedisProcess:
    """redis-server on a free loopback port, without persistence; stop() and start() keep the port."""

    def __init__(self, binary: str) -> None:
        self.binary, self.port, self.process = binary, free_port(), None
        self.url = f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        self.process = subprocess.Popen([self.binary, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
                                         "--appendonly", "no"], stdout=subprocess.DEVNULL)
        client, deadline = redis.Redis(port=self.port), time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                client.flushall()
                return
            except redis.ConnectionError:
                time.sleep(0.05)
        raise RuntimeError("redis-server did not start")

    def stop(self) -> None:
        self.process.terminate()
        self.process.wait(timeout=10)


@pytest.fixture
def redis_server():
    binary = shutil.which("redis-server")
    if binary is None:
        pytest.skip("redis-server is not installed (Debian: apt install redis-server; .ci/run installs it)")
    server = RedisProcess(binary)
    server.start()
    yield server
    server.stop()


def stream_then_sigterm(process: subprocess.Popen, port: int, poses: np.ndarray) -> int:
    """Streams poses until a prediction arrives, sends the server SIGTERM, and returns the close code seen."""
    import asyncio
    import json
    import signal

    import websockets

    async def scenario() -> int:
        async with websockets.connect(f"ws://127.0.0.1:{port}/v1/stream") as ws:
            await ws.send(json.dumps({"type": "hello", "horizon": 10}))
            assert json.loads(await ws.recv())["type"] == "ready"
            for seq, pose in enumerate(poses):
                await ws.send(json.dumps({"type": "pose", "seq": seq, "joints": pose.tolist()}))
            prediction = json.loads(await ws.recv())
            assert prediction["type"] == "prediction" and np.array(prediction["frames"]).shape == (10, *poses.shape[1:])
            process.send_signal(signal.SIGTERM)
            try:
                while True:
                    await asyncio.wait_for(ws.recv(), 10)
            except websockets.ConnectionClosed as closed:
                return closed.rcvd.code if closed.rcvd else -1

    return asyncio.run(scenario())


@pytest.fixture(scope="session")
def world_walk() -> np.ndarray:
    """S11 walking with the global motion kept (the root's steps accumulated, the floor level): frames 100-119,
    full tree, y up, mm."""
    from model.data import get_dataset, load_sequences

    require_data("h36m", "S11")
    sequence = load_sequences(get_dataset("h36m"), ["S11"], actions=["walking"], representation="world")[0]
    return sequence.frames[100:120].astype(np.float64)
