"""What the Redis session store costs: HTTP session appends against the memory store and against Redis, timed
in alternating blocks in one run, and the appends/s one Redis sustains (the capacity plan's limit).

    python -m bench.session_store --appends 2000 --rounds 5    # writes bench/results/session_store.json

Starts a redis-server and two mgcn-serve processes (memory store, Redis store) on loopback, one client at a
time, keep-alive, one pose per append with a full window (so every append also predicts, as in use).
"""

from __future__ import annotations

import asyncio
import statistics
import subprocess
import time
from pathlib import Path

import httpx
import numpy as np
from tqdm import tqdm

from bench.load import Deployment, free_port, process_stats
from bench.records import RESULTS, command_line, write_json
from service.core.frames import PoseFormat
from service.runtime.registry import ModelRegistry
from service.settings import Settings
from service.stores.redis_store import RedisSessionStore


def append_latencies_ms(base: str, appends: int) -> list[float]:
    pose = np.random.default_rng(0).normal(scale=300, size=(1, 22, 3)).tolist()
    with httpx.Client(base_url=base, timeout=10) as client:
        session = client.post("/v1/sessions", json={"horizon": 10}).json()["session_id"]
        client.post(f"/v1/sessions/{session}/poses", json={"poses": pose * 10})
        latencies = []
        for _ in range(appends):
            started = time.perf_counter()
            answer = client.post(f"/v1/sessions/{session}/poses", json={"poses": pose})
            latencies.append((time.perf_counter() - started) * 1000)
            assert answer.status_code == 200 and answer.json()["prediction"] is not None
        client.delete(f"/v1/sessions/{session}")
    return latencies


async def redis_appends_per_s(url: str, clients: int, seconds: float, redis_pid: int) -> dict:
    """Appends of one pose (a 22-joint window) straight to the store from `clients` concurrent tasks."""
    model = ModelRegistry.load(Settings(threads=1)).models["h36m-small-t10"]
    store = RedisSessionStore(url, 100_000, 300.0)
    rows = np.zeros((1, 66), np.float32)
    sessions = [(await store.create(model, 10, PoseFormat())).meta.session_id for _ in range(clients)]
    done, end = [0], time.perf_counter() + seconds
    _, cpu_start = process_stats([redis_pid])

    async def client(session: str) -> None:
        while time.perf_counter() < end:
            await store.append(session, rows, None)
            done[0] += 1

    await asyncio.gather(*(client(s) for s in sessions))
    _, cpu_end = process_stats([redis_pid])
    await store.shutdown()
    return {"clients": clients, "appends_per_s": done[0] / seconds, "redis_cores": (cpu_end - cpu_start) / seconds}


def main() -> None:
    parser = command_line("bench.session_store", __doc__)
    parser.add_argument("--appends", type=int, default=1000, help="timed appends per block")
    parser.add_argument("--rounds", type=int, default=5, help="alternating blocks per store")
    parser.add_argument("--clients", type=int, nargs="+", default=[8, 32], help="for the Redis appends/s")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--json", type=Path, default=RESULTS / "session_store.json", help="default: %(default)s")
    args = parser.parse_args()

    memory = Deployment(workers=1, balancer=False, threads=None, extra_env={})
    shared = Deployment(workers=1, balancer=False, threads=None, extra_env={})
    redis_port = free_port()
    redis = subprocess.Popen(["redis-server", "--port", str(redis_port), "--bind", "127.0.0.1", "--save", "",
                              "--appendonly", "no"], stdout=subprocess.DEVNULL)
    time.sleep(0.5)
    url = f"redis://127.0.0.1:{redis_port}/0"
    shared.env["MGCN_SESSION_STORE"] = url
    ports = {"memory": memory.start(), "redis": shared.start()}
    latencies: dict[str, list[float]] = {"memory": [], "redis": []}
    try:
        for _ in tqdm(range(args.rounds), desc="append rounds", unit="round"):
            for store, port in ports.items():
                latencies[store] += append_latencies_ms(f"http://127.0.0.1:{port}", args.appends)
    finally:
        memory.stop()
        shared.stop()
    rows = {s: {"p50_ms": statistics.median(v), "p99_ms": float(np.percentile(v, 99)), "appends": len(v)}
            for s, v in latencies.items()}
    added = rows["redis"]["p50_ms"] - rows["memory"]["p50_ms"]
    print("| store | appends | p50 ms | p99 ms |\n|---|---|---|---|")
    for store, row in rows.items():
        print(f"| {store} | {row['appends']} | {row['p50_ms']:.3f} | {row['p99_ms']:.3f} |")
    print(f"\nthe Redis store adds {added:.3f} ms p50 to a session append (target <= 0.3 ms)")
    try:
        capacity = [asyncio.run(redis_appends_per_s(url, c, args.seconds, redis.pid))
                    for c in tqdm(args.clients, desc="Redis appends/s", unit="client count")]
    finally:
        redis.terminate()
    print("\n| concurrent clients | appends/s of one Redis | Redis cores |\n|---|---|---|")
    for row in capacity:
        print(f"| {row['clients']} | {row['appends_per_s']:.0f} | {row['redis_cores']:.2f} |")
    write_json(args.json, {"appends": rows, "added_p50_ms": added, "redis_capacity": capacity})


if __name__ == "__main__":
    main()
