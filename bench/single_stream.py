"""One client, the latency it feels: the bare model call, HTTP predict (round trip and what the server reports)
and a binary websocket stream's round trip, against a real mgcn-serve on loopback, in one run.

    python -m bench.single_stream --requests 2000    # writes bench/results/single_stream.json

The server's overhead is its reported latency minus the bare onnxruntime call at batch 1 (the same model,
session options and thread count as the service). Each answer's Server-Timing header also gives the server's
own model call, timed in its inference lane, so the overhead is reported a second way: latency minus that
request's own call, which the idle-core penalty below does not enter. The bare call is timed twice: back to
back, as the HTTP requests come, and paced like the stream (one call every 1 / PACE_PER_S s). On the 2-core
CPUs measured (docs/experiments.md) a call after 10 ms idle took about twice as long as a back-to-back one (its
code and weights leave the caches while the core idles), so the stream's round trip is judged against the paced
call.
"""

from __future__ import annotations

import asyncio
import json
import statistics
import struct
import time
from pathlib import Path

import httpx
import numpy as np
import websockets
from tqdm import tqdm

from bench.load import Deployment, add_server_env_flag, server_env
from bench.records import RESULTS, command_line, write_json
from service.core.online import OnlineRadii
from service.runtime.registry import ModelRegistry
from service.settings import Settings

POSE, PREDICTION = struct.Struct("<q"), struct.Struct("<qf")
PACE_PER_S = 100  # poses a second on the stream: the service allows 200 (MGCN_WS_MAX_MESSAGES_PER_S)


def median_ms(call, repeats: int, what: str, pause_s: float = 0.0) -> float:
    """p50 of `call`, with `pause_s` of sleep before each timed call."""
    times = []
    for _ in tqdm(range(repeats), desc=what, leave=False):
        if pause_s:
            time.sleep(pause_s)
        started = time.perf_counter()
        call()
        times.append((time.perf_counter() - started) * 1000)
    return statistics.median(times)


def bare_call_ms(model_name: str, window: np.ndarray, repeats: int) -> tuple[float, float, float, float]:
    """(the onnxruntime call at batch 1 back to back, the same paced like the stream, the radii of one window
    at coverage 0.9, a stream's online radii update for one pose and its prediction, with its report), p50 ms."""
    model = ModelRegistry.load(Settings()).models[model_name]
    radii, horizon, joints = model.card.calibration, model.card.horizon, model.card.joints
    frames = model.predict(window[None])[0, :horizon].reshape(horizon, joints, 3)
    static = radii.radii(window[None], 0.9, horizon)[0]
    online, count = OnlineRadii(0.9, horizon, joints), 0

    def update() -> None:
        """What a stream adds per pose: score the held predictions, correct the new radii, report coverage."""
        nonlocal count
        count += 1
        online.observe(frames[count % horizon][None], count)
        online.issue(frames, static, count)
        online.report()
    for _ in range(2 * horizon):
        update()
    return (median_ms(lambda: model.predict(window[None]), repeats, "bare call"),
            median_ms(lambda: model.predict(window[None]), repeats, "paced bare call", 1 / PACE_PER_S),
            median_ms(lambda: radii.radii(window[None], 0.9, horizon), repeats, "radii"),
            median_ms(update, repeats, "online radii"))


def http_ms(base: str, model_name: str, window: np.ndarray, repeats: int) -> tuple[float, float, float, float]:
    """p50s of POST /v1/predict, keep-alive: (round trip, server-reported latency, the server's own model call,
    reported latency minus that request's own model call), the last two from its Server-Timing header."""
    body = {"poses": window.reshape(10, -1, 3).tolist(), "model": model_name, "horizon": 10}
    round_trips, reported, model_calls, beside_call = [], [], [], []
    with httpx.Client(base_url=base, timeout=10) as client:
        for _ in tqdm(range(repeats), desc="HTTP predict", leave=False):
            started = time.perf_counter()
            response = client.post("/v1/predict", json=body)
            round_trips.append((time.perf_counter() - started) * 1000)
            timing = dict(entry.strip().split(";dur=") for entry in response.headers["server-timing"].split(","))
            reported.append(response.json()["latency_ms"])
            model_calls.append(float(timing["model"]))
            beside_call.append(float(timing["total"]) - float(timing["model"]))
    return tuple(statistics.median(values) for values in (round_trips, reported, model_calls, beside_call))


async def stream_ms(port: int, model_name: str, window: np.ndarray, repeats: int) -> float:
    """p50 of pose sent -> its prediction received, one binary stream, each pose sent 10 ms after the last answer."""
    poses = window.reshape(10, -1).astype("<f4")
    async with websockets.connect(f"ws://127.0.0.1:{port}/v1/stream") as ws:
        await ws.send(json.dumps({"type": "hello", "model": model_name, "horizon": 10, "encoding": "f32"}))
        json.loads(await ws.recv())
        for seq in range(9):
            await ws.send(POSE.pack(seq) + poses[seq].tobytes())
        times = []
        for seq in tqdm(range(9, 9 + repeats), desc="websocket stream", leave=False):
            await asyncio.sleep(1 / PACE_PER_S)  # under the server's per-connection message rate
            started = time.perf_counter()
            await ws.send(POSE.pack(seq) + poses[seq % 10].tobytes())
            message = await ws.recv()
            times.append((time.perf_counter() - started) * 1000)
            assert PREDICTION.unpack_from(message)[0] == seq
    return statistics.median(times)


def main() -> None:
    parser = command_line("bench.single_stream", __doc__)
    parser.add_argument("--model", default="h36m-small-t10")
    parser.add_argument("--requests", type=int, default=1000)
    parser.add_argument("--json", type=Path, default=RESULTS / "single_stream.json", help="default: %(default)s")
    add_server_env_flag(parser)
    args = parser.parse_args()
    window = np.random.default_rng(0).normal(scale=300, size=(10, 66)).astype(np.float32)
    extra_env = server_env(args)
    deployment = Deployment(workers=1, balancer=False, threads=None, extra_env=extra_env)
    port = deployment.start()
    try:
        http_round_trip, http_reported, server_call, beside_call = http_ms(f"http://127.0.0.1:{port}", args.model,
                                                                          window, args.requests)
        stream = asyncio.run(stream_ms(port, args.model, window, args.requests))
    finally:
        deployment.stop()
    bare, paced, radii, online = bare_call_ms(args.model, window, args.requests)
    result = {"model": args.model, "server_env": extra_env, "bare_call_ms": bare, "paced_bare_call_ms": paced,
              "radii_ms": radii, "online_radii_ms": online,
              "http_round_trip_ms": http_round_trip, "http_server_reported_ms": http_reported,
              "server_overhead_ms": http_reported - bare, "http_server_model_call_ms": server_call,
              "server_overhead_over_own_call_ms": beside_call, "stream_round_trip_ms": stream,
              "stream_over_paced_call_ms": stream - paced}
    print(f"| one client, {args.model} | p50 ms |\n|---|---|\n| bare onnxruntime call, batch 1 | {bare:.3f} |\n"
          f"| the same, one call every {1000 / PACE_PER_S:g} ms (paced like the stream) | {paced:.3f} |\n"
          f"| HTTP predict, round trip | {http_round_trip:.3f} |\n| HTTP predict, latency the server reports | "
          f"{http_reported:.3f} (overhead {http_reported - bare:.3f}) |\n"
          f"| HTTP predict, the server's own model call (Server-Timing) | {server_call:.3f} |\n"
          f"| HTTP predict, latency the server reports minus its own model call | {beside_call:.3f} |\n"
          f"| websocket stream (binary), round trip | "
          f"{stream:.3f} (over the paced call {stream - paced:.3f}) |\n"
          f"| radii of one prediction (numpy, coverage 0.9) | {radii:.3f} |\n"
          f"| online radii: one pose scored, one prediction's radii corrected and reported | {online:.3f} |")
    write_json(args.json, result)


if __name__ == "__main__":
    main()
