"""Shared fixtures: the real data folder when present, else a clear skip."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from model.data import default_data_root
from service.settings import BUNDLED_MODELS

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


@pytest.fixture
def start_server():
    """Starts mgcn-serve as a real process on a free loopback port; returns (process, base_url, port)."""
    processes = []

    def start(models_dir: Path = BUNDLED_MODELS, **env: str):
        port = free_port()
        process = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "--port", str(port), "--models", str(models_dir)],
            env={**os.environ, "MGCN_THREADS": "1", **env}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        processes.append(process)
        base = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and process.poll() is None:
            try:
                if httpx.get(f"{base}/readyz", timeout=1).status_code == 200:
                    return process, base, port
            except httpx.HTTPError:
                time.sleep(0.2)
        process.kill()
        pytest.fail(f"server did not become ready: {process.stdout.read()}")

    yield start
    for process in processes:
        if process.poll() is None:
            process.kill()
            process.wait()
