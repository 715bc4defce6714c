"""The bare model's sustained predictions/s on the service's threads and lanes: what the load benchmark's
streams are measured against (efficiency = streams held x 25 fps / this ceiling)."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import onnxruntime

from service.core.onnx_options import session_options

BATCHES = (1, 2, 4, 8)


def sustained_rate(model: Path, threads: int, lanes: int, batch: int, seconds: float, allow_spinning: bool) -> float:
    """Windows a second that `lanes` threads sharing one session (as the service's lanes do) get through, each
    calling it back to back with `batch` windows, for `seconds`."""
    session = onnxruntime.InferenceSession(str(model), session_options(threads, allow_spinning),
                                           providers=["CPUExecutionProvider"])
    shape = [batch if isinstance(d, str) or d is None else d for d in session.get_inputs()[0].shape]
    windows = np.random.default_rng(0).normal(scale=300, size=shape).astype(np.float32)
    session.run(None, {"poses": windows})  # warm-up

    def lane(deadline: float) -> int:
        calls = 0
        while time.perf_counter() < deadline:
            session.run(None, {"poses": windows})
            calls += 1
        return calls

    started = time.perf_counter()
    with ThreadPoolExecutor(lanes) as pool:
        calls = sum(pool.map(lane, [started + seconds] * lanes))
    return calls * batch / (time.perf_counter() - started)


def ceiling(model: Path, threads: int, lanes: int, seconds: float = 3.0, allow_spinning: bool = False) -> dict:
    """{batch: predictions/s} at the batch sizes the batcher forms under load."""
    return {str(b): round(sustained_rate(model, threads, lanes, b, seconds, allow_spinning), 1) for b in BATCHES}


def rate_at(rates: dict, mean_batch: float) -> float:
    """The ceiling at a run's mean batch size: the measured batch size at or below it (batch 1 at least)."""
    sizes = [int(b) for b in rates]
    return rates[str(max([b for b in sizes if b <= max(1.0, mean_batch)], default=1))]
