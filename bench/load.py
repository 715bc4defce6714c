"""Load generator: N websocket sessions streaming poses at 25 fps, plus HTTP predictions, on loopback.

    python -m bench.load --sessions 50 --duration 30             # one run
    python -m bench.load --sweep 10 20 30 40 50 60 --duration 20  # the largest N with p99 < 40 ms, no errors
    python -m bench.load --sweep 40 50 60 --repeats 5             # the same, judged on the median run
    python -m bench.load --sessions 40 --duration 600 --rss-every 10  # soak
    python -m bench.load --workers 2 --sweep 60 80 100 --repeats 5  # mgcn-serve --workers 2 (with a Redis)
    python -m bench.load --balancer --sweep 60 80 100 --repeats 5   # two replicas behind HAProxy (and Redis)
    python -m bench.load --sessions 30 --repeats 3 --floor          # then the same load on the framework floor

Starts mgcn-serve itself (loopback only; with --workers N > 1 or --balancer also a redis-server, and HAProxy
running deploy/haproxy.cfg), bounded in count and time, and stops by itself. Reports end-to-end latency
(pose sent -> its prediction received), predictions/s, dropped and late predictions, errors, and the RSS and
CPU time of every serving process together (workers, replicas, balancer, Redis). That CPU is split into the
processes' main threads (mgcn-serve's event loop; also Redis' and HAProxy's where they run) and their other
threads (mgcn-serve's inference lanes), per pose and per prediction, so a run shows whether the serving code
or the model is what fills the cores. Beside them: the mean batch the server formed (its /metrics), and the
host's steal time and the CPU of processes it did not start (/proc/stat): a run where either is over its limit
is flagged NOT QUIET (bench/host.py). After the runs, with the server stopped, the bare model's sustained
predictions/s on the server's threads and lanes (bench/ceiling.py) and the efficiency: the streams held x 25 fps
over that ceiling at their mean batch. With --floor, each run is paired with the same run against
bench/floor_server.py (the service's uvicorn and FastAPI stack answering each pose with a prediction-sized
message and doing nothing else), started beside the service and loaded right after it, so that the event loop's
cost a pose is set beside the part the stack alone takes on the host as it was that minute (a shared host's
speed can change by 2x between minutes with no steal to show it).

Results go to bench/results/load.json, one key per kind of run (single, sweep, soak, workers, balancer): a
run replaces the last run of its kind and keeps the others.
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import json
import os
import resource
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import websockets
from tqdm import tqdm

from bench.ceiling import ceiling, rate_at
from bench.host import HostSample, host_report
from bench.records import RESULTS, ROOT, command_line, update_key
from mgcn_client import MotionClient
from service.core.card import ModelCard
from service.settings import Settings

try:  # the load generator shares the server's cores, so it should spend as little CPU as it can
    from uvloop import run as run_event_loop
except ImportError:  # uvloop is not built for every platform
    from asyncio import run as run_event_loop

POSE = struct.Struct("<q")
PREDICTION = struct.Struct("<qf")
FPS = 25
LATE_MS = 40.0
SOAK_S = 300.0  # a run of one session count this long is a soak: it watches memory, not capacity


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_ready(base: str, what: str, processes: list[subprocess.Popen]) -> None:
    try:
        with MotionClient(base) as client:
            client.wait_ready(30, poll_s=0.1)
    except TimeoutError:
        for process in processes:
            process.kill()
        raise SystemExit(f"{what} did not start") from None


class Deployment:
    """What the load goes to: one mgcn-serve (--workers N), or two replicas behind HAProxy; a Redis where
    sessions must be shared. Every process it starts is measured together."""

    def __init__(self, workers: int, balancer: bool, threads: int | None, extra_env: dict,
                 floor_floats: int | None = None) -> None:
        self.env = {**os.environ, "MGCN_LOG_LEVEL": "warning", "MGCN_MAX_SESSIONS": "10000", **extra_env}
        if threads is not None:
            self.env["MGCN_THREADS"] = str(threads)
        self.workers, self.balancer = workers, balancer
        self.floor_floats = floor_floats  # set: serve bench/floor_server.py with replies of this many floats
        self.processes: list[subprocess.Popen] = []

    def _spawn(self, command: list[str], env: dict) -> subprocess.Popen:
        process = subprocess.Popen(command, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        self.processes.append(process)
        return process

    def start(self) -> int:
        """Starts everything; the port the load goes to."""
        if self.workers > 1 or self.balancer:
            redis_port = free_port()
            self._spawn(["redis-server", "--port", str(redis_port), "--bind", "127.0.0.1", "--save", "",
                         "--appendonly", "no"], self.env)
            time.sleep(0.5)
            self.env["MGCN_SESSION_STORE"] = f"redis://127.0.0.1:{redis_port}/0"
        replicas = [free_port() for _ in range(2 if self.balancer else 1)]
        for port in replicas:
            server = ["bench.floor_server", "--reply-floats", str(self.floor_floats)] if self.floor_floats \
                else ["service.process.cli", "--workers", str(self.workers)]
            self._spawn([sys.executable, "-m", *server, "--port", str(port)], self.env)
        for port in replicas:
            _wait_ready(f"http://127.0.0.1:{port}", "mgcn-serve", self.processes)
        if not self.balancer:
            return replicas[0]
        port = free_port()
        env = {**self.env, "MGCN_BALANCER_BIND": f"127.0.0.1:{port}", "MGCN_REPLICA_1": f"127.0.0.1:{replicas[0]}",
               "MGCN_REPLICA_2": f"127.0.0.1:{replicas[1]}"}
        self._spawn(["haproxy", "-db", "-f", str(ROOT / "deploy" / "haproxy.cfg")], env)
        _wait_ready(f"http://127.0.0.1:{port}", "haproxy", self.processes)
        time.sleep(2)  # both replicas marked up by their health checks
        return port

    def pids(self) -> list[int]:
        """Every serving process now (the supervisor's workers included)."""
        found, stack = [], [p.pid for p in self.processes]
        while stack:
            pid = stack.pop()
            found.append(pid)
            for task in Path(f"/proc/{pid}/task").glob("*"):
                children = task / "children"
                stack.extend(int(c) for c in (children.read_text().split() if children.exists() else []))
        return found

    def stop(self) -> None:
        for process in reversed(self.processes):
            process.terminate()
            process.wait(timeout=30)


def process_stats(pids: list[int]) -> tuple[float, float]:
    """(RSS MiB, user+system CPU seconds) summed over processes, from /proc."""
    rss_kb, ticks = 0, 0
    for pid in pids:
        try:
            rss_kb += next(int(line.split()[1]) for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                           if line.startswith("VmRSS"))
            ticks += _cpu_ticks(Path(f"/proc/{pid}/stat"))
        except (FileNotFoundError, StopIteration):  # a process that ended meanwhile
            continue
    return rss_kb / 1024, ticks / os.sysconf("SC_CLK_TCK")


def main_thread_cpu_seconds(pids: list[int]) -> float:
    """User+system CPU seconds of the processes' main threads only. In mgcn-serve that is the event loop
    (receiving, validating, batching, encoding, sending); its other threads are the inference lanes, so
    the difference from process_stats' CPU is the model's own share."""
    ticks = 0
    for pid in pids:
        try:
            ticks += _cpu_ticks(Path(f"/proc/{pid}/task/{pid}/stat"))
        except FileNotFoundError:
            continue
    return ticks / os.sysconf("SC_CLK_TCK")


def _cpu_ticks(stat: Path) -> int:
    fields = stat.read_text().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])


async def stream_session(port: int, card: ModelCard, duration: float, stats: dict, start_at: float) -> None:
    """One stream of the card's model at its own horizon."""
    rng = np.random.default_rng(int(start_at * 1e6) % 2**32)
    base = rng.normal(scale=300, size=(card.joints, 3)).astype(np.float32)
    drift = rng.normal(scale=5, size=(card.joints, 3)).astype(np.float32)
    sent: dict[int, float] = {}
    try:
        async with websockets.connect(f"ws://127.0.0.1:{port}/v1/stream", max_size=2**22) as ws:
            await ws.send(json.dumps({"type": "hello", "model": card.name, "horizon": card.horizon, "encoding": "f32"}))
            json.loads(await ws.recv())

            async def receive() -> None:
                async for message in ws:
                    now = time.perf_counter()
                    if isinstance(message, bytes):
                        seq, _ = PREDICTION.unpack_from(message)
                        latency = (now - sent.pop(seq, now)) * 1000
                        stats["latencies"].append(latency)
                        stats["late"] += latency > LATE_MS
                    else:
                        stats["errors"] += 1
                        stats.setdefault("error_messages", set()).add(message[:200])

            reader = asyncio.create_task(receive())
            frames = int(duration * FPS)
            for seq in range(frames):
                await asyncio.sleep(max(0.0, start_at + seq / FPS - time.perf_counter()))
                pose = (base + drift * np.sin(seq / 10)).astype(np.float32)
                sent[seq] = time.perf_counter()
                await ws.send(POSE.pack(seq) + pose.tobytes())
                stats["sent"] += 1
            await asyncio.sleep(0.5)
            stats["expected"] += max(0, frames - 9)
            reader.cancel()
    except (OSError, websockets.WebSocketException):
        stats["errors"] += 1


async def http_load(port: int, rate: float, duration: float, stats: dict) -> None:
    window = np.random.default_rng(0).normal(scale=300, size=(10, 22, 3)).tolist()
    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=5) as client:
        end = time.perf_counter() + duration
        while time.perf_counter() < end:
            started = time.perf_counter()
            try:
                response = await client.post("/v1/predict", json={"poses": window, "horizon": 10})
                stats["http_latencies"].append((time.perf_counter() - started) * 1000)
                stats["http_errors"] += response.status_code != 200
            except httpx.HTTPError:
                stats["http_errors"] += 1
            await asyncio.sleep(max(0.0, 1 / rate - (time.perf_counter() - started)))


async def run_load(port: int, deployment: Deployment, sessions: int, duration: float, card: ModelCard,
                   http_rate: float, rss_every: float) -> dict:
    stats = {"latencies": [], "late": 0, "errors": 0, "sent": 0, "expected": 0, "http_latencies": [],
             "http_errors": 0, "rss_mib": []}
    pids = deployment.pids()
    batches_start = await batch_counts(port, card.name)
    host_start, wall_start = HostSample.now(), time.perf_counter()
    rss_start, cpu_start = process_stats(pids)
    loop_cpu_start = main_thread_cpu_seconds(pids)
    client_cpu_start = _own_cpu_seconds()
    start = time.perf_counter() + 0.5

    async def sample_rss() -> None:
        while True:
            stats["rss_mib"].append(round(process_stats(pids)[0], 1))
            await asyncio.sleep(rss_every)

    sampler = asyncio.create_task(sample_rss())
    tasks = [stream_session(port, card, duration, stats, start + i / (FPS * sessions))
             for i in range(sessions)]
    if http_rate > 0:
        tasks.append(http_load(port, http_rate, duration, stats))
    await asyncio.gather(*tasks)
    sampler.cancel()
    rss_end, cpu_end = process_stats(pids)
    loop_cpu = main_thread_cpu_seconds(pids) - loop_cpu_start
    client_cpu = _own_cpu_seconds() - client_cpu_start
    host = host_report(host_start, HostSample.now(), cpu_end - cpu_start + client_cpu,
                       time.perf_counter() - wall_start)
    batch_sum, batch_count = np.subtract(await batch_counts(port, card.name), batches_start)
    for message in sorted(stats.get("error_messages", ()))[:5]:
        print("server said:", message, file=sys.stderr)
    latencies = np.array(stats["latencies"] or [np.nan])
    received = len(stats["latencies"])
    messages = stats["sent"] + received
    return {
        "sessions": sessions, "duration_s": duration,
        "p50_ms": float(np.percentile(latencies, 50)), "p99_ms": float(np.percentile(latencies, 99)),
        "predictions_per_s": received / duration, "expected": stats["expected"], "received": received,
        "dropped": max(0, stats["expected"] - received), "late": stats["late"], "errors": stats["errors"],
        "http_requests": len(stats["http_latencies"]), "http_errors": stats["http_errors"],
        "http_p99_ms": float(np.percentile(stats["http_latencies"], 99)) if stats["http_latencies"] else None,
        "rss_start_mib": round(rss_start, 1), "rss_end_mib": round(rss_end, 1), "rss_samples_mib": stats["rss_mib"],
        "server_cpu_us_per_message": 1e6 * (cpu_end - cpu_start) / max(messages, 1),
        "server_cores": (cpu_end - cpu_start) / duration, "load_client_cores": client_cpu / duration,
        # where the server's CPU went: main threads (the event loops) against the rest (the inference lanes)
        "event_loop_cores": loop_cpu / duration, "event_loop_cpu_us_per_pose": 1e6 * loop_cpu / max(stats["sent"], 1),
        "other_threads_cpu_us_per_prediction": 1e6 * (cpu_end - cpu_start - loop_cpu) / max(received, 1),
        "mean_batch": float(batch_sum / batch_count) if batch_count else None, "host": host,
    }


async def batch_counts(port: int, model: str) -> tuple[float, float]:
    """The server's batch-size histogram of the model so far: (windows, onnxruntime calls)."""
    from prometheus_client.parser import text_string_to_metric_families

    async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{port}", timeout=5) as client:
        text = (await client.get("/metrics")).text
    samples = [sample for family in text_string_to_metric_families(text) for sample in family.samples
               if sample.labels.get("model") == model]
    return (sum(s.value for s in samples if s.name == "mgcn_batch_size_sum"),
            sum(s.value for s in samples if s.name == "mgcn_batch_size_count"))


def _own_cpu_seconds() -> float:
    """This load generator's CPU time: it shares the cores with the server, so it is part of the picture."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def read_card(model: str) -> tuple[ModelCard, dict]:
    """The shipped model's card, parsed (joints, horizon, passes) and as written (its networks' configs)."""
    card_path = ROOT / "service" / "models" / f"{model}.json"
    raw = json.loads(card_path.read_text())
    return ModelCard.from_dict(raw, card_path), raw


def flop_ceiling(card: ModelCard, raw: dict) -> float:
    """Sessions at 25 fps the GEMM peak allows for this model's FLOPs (the physical limit here)."""
    from bench.predictor import gemm_peak_gflops
    from model.info import network_cost
    from model.presets import MGCNConfig
    # the networks the card holds (an ensemble's members, or its one network at its own sizes, not its preset's),
    # times its passes (mirror averaging, an ensemble's members)
    configs = [member["config"] for member in raw.get("ensemble", [])] or [raw["config"]]
    per_pass = np.mean([network_cost(MGCNConfig(**config))["flops"] for config in configs])
    flops = per_pass * card.passes
    return gemm_peak_gflops(os.cpu_count() or 1) * 1e9 / flops / FPS


def markdown_row(r: dict, server: str = "") -> str:
    label = f"{r['sessions']} ({server})" if server else str(r["sessions"])
    return (f"| {label} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | {r['predictions_per_s']:.0f} | "
          f"{r['dropped']} | {r['late']} | {r['errors'] + r['http_errors']} | {r['rss_start_mib']:.0f} -> "
          f"{r['rss_end_mib']:.0f} | {r['server_cpu_us_per_message']:.0f} | {r['server_cores']:.2f} | "
          f"{r['event_loop_cores']:.2f} | {r['event_loop_cpu_us_per_pose']:.0f} | "
          f"{r['other_threads_cpu_us_per_prediction']:.0f} | {r['load_client_cores']:.2f} | "
          f"{r['mean_batch'] or 0:.2f} | {100 * r['host']['steal_fraction']:.1f}% | {r['host']['foreign_cores']:.2f} |")


def _setting(text: str) -> tuple[str, str]:
    name, equals, value = text.partition("=")
    if not equals or not name.startswith("MGCN_"):
        raise argparse.ArgumentTypeError(f"expected MGCN_NAME=VALUE, got {text!r}")
    return name, value


def add_server_env_flag(parser: argparse.ArgumentParser) -> None:
    """--server-env, shared by the benches that start a server: one MGCN_ setting a flag."""
    parser.add_argument("--server-env", action="append", default=[], type=_setting, metavar="MGCN_X=VALUE",
                        help="extra server settings, e.g. MGCN_MAX_BATCH=8")


def server_env(args: argparse.Namespace) -> dict[str, str]:
    return dict(args.server_env)


def main() -> None:
    parser = command_line("bench.load", __doc__)
    parser.add_argument("--sessions", type=int, default=50)
    parser.add_argument("--sweep", type=int, nargs="+", help="session counts to try, in order")
    parser.add_argument("--duration", type=float, default=20.0, help="seconds per run (at most 900)")
    parser.add_argument("--repeats", type=int, default=1,
                        help="runs per session count, interleaved across counts; N is judged on the median p99 "
                             "(a shared machine's speed drifts between runs) and on no errors in any run")
    parser.add_argument("--model", default="h36m-small-t25", help="the shipped model the streams use, at its horizon")
    parser.add_argument("--http-rate", type=float, default=10.0, help="HTTP predictions per second beside")
    parser.add_argument("--threads", type=int, help="server onnxruntime threads (default: the server's)")
    parser.add_argument("--rss-every", type=float, default=1.0)
    add_server_env_flag(parser)
    parser.add_argument("--workers", type=int, default=1, help="mgcn-serve --workers (more than one: with Redis)")
    parser.add_argument("--balancer", action="store_true", help="two replicas behind HAProxy (deploy/haproxy.cfg)")
    parser.add_argument("--floor", action="store_true",
                        help="then the same runs on the framework floor (bench/floor_server.py); one worker only")
    parser.add_argument("--json", type=Path, default=RESULTS / "load.json",
                        help="the results document; this run replaces its kind's key (default: %(default)s)")
    args = parser.parse_args()
    if args.floor and (args.workers > 1 or args.balancer):
        parser.error("--floor compares one process with the floor: leave out --workers and --balancer")
    duration = min(args.duration, 900.0)
    card, raw_card = read_card(args.model)
    deployment = Deployment(args.workers, args.balancer, args.threads, server_env(args))
    counts = [s for _ in range(max(1, args.repeats)) for s in args.sweep or [args.sessions]]
    floor_server = Deployment(1, False, args.threads, server_env(args), card.horizon * card.joints * 3) \
        if args.floor else None
    results, floor = load_runs(deployment, floor_server, counts, duration, card, args)
    summary = summarise(results)
    if args.repeats > 1:
        print_summary(summary)
    held = [s["sessions"] for s in summary if s["median_p99_ms"] < LATE_MS and s["errors"] == 0]
    flop_sessions = flop_ceiling(card, raw_card)
    print(f"\nlargest N with p99 < {LATE_MS:.0f} ms and no errors: {max(held) if held else 'none'}; "
          f"FLOP-bound ceiling (GEMM peak / FLOPs / 25 fps): {flop_sessions:.0f} sessions")
    model_ceiling = efficiency = None
    if args.workers == 1 and not args.balancer:  # the bare model on the server's threads and lanes, server stopped
        settings = server_settings(deployment.env)
        model_ceiling = ceiling(ROOT / "service" / "models" / f"{args.model}.onnx", settings.threads,
                                settings.inference_lanes, allow_spinning=settings.allow_spinning)
        if held:
            batches = [r["mean_batch"] for r in results if r["sessions"] == max(held) and r["mean_batch"]]
            efficiency = max(held) * FPS / rate_at(model_ceiling, float(np.median(batches)) if batches else 1.0)
        print(f"bare model, {settings.inference_lanes} lanes x {settings.threads} threads, predictions/s by batch: "
              f"{model_ceiling}; efficiency (streams held x {FPS} / the ceiling at their mean batch): "
              f"{'none' if efficiency is None else f'{100 * efficiency:.0f}%'}")
    if floor:
        print_floor(results, floor)
    starved = [r["sessions"] for r in results + floor if not r["host"]["quiet"]]
    if starved:
        print(f"NOT QUIET: steal or other processes' CPU over the limits in the runs of {sorted(set(starved))} "
              f"sessions (bench/host.py): do not report these numbers")
    update_key(args.json, run_kind(args, duration),
               {"model": args.model, "workers": args.workers, "balancer": args.balancer, "runs": results,
                "summary": summary, "largest_n": max(held) if held else None, "flop_ceiling_sessions": flop_sessions,
                "model_ceiling_per_s": model_ceiling, "efficiency": efficiency, "floor_runs": floor or None,
                "quiet": not starved})


def load_runs(deployment: Deployment, floor_server: Deployment | None, counts: list[int], duration: float,
              card: ModelCard, args: argparse.Namespace) -> tuple[list[dict], list[dict]]:
    """Starts the deployment (and the floor's server), runs each session count in turn against it and then
    against the floor (a table row each), stops them: (the deployment's runs, the floor's)."""
    targets = [deployment] + ([floor_server] if floor_server else [])
    ports = [target.start() for target in targets]
    runs: list[list[dict]] = [[] for _ in targets]
    try:
        print("| sessions | p50 ms | p99 ms | predictions/s | dropped | late > 40 ms | errors | server RSS MiB | "
              "server CPU us/message | server cores | of which event loops | event loop us/pose | "
              "inference lanes us/prediction | load client cores | mean batch | steal | other cores |\n"
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|", flush=True)
        for sessions, index in tqdm([(s, i) for s in counts for i in range(len(targets))], desc="load runs",
                                    unit="run"):
            result = run_event_loop(run_load(ports[index], targets[index], sessions, duration, card,
                                             args.http_rate, args.rss_every))
            runs[index].append(result)
            tqdm.write(markdown_row(result, "floor" if index else ""))
    finally:
        for target in targets:
            target.stop()
    return runs[0], runs[1] if floor_server else []


def print_floor(results: list[dict], floor: list[dict]) -> None:
    """The event loop's cost a pose against the floor's, per session count: medians over the runs, and the
    median ratio of each run to its paired floor run (the two ran a minute apart, on the host as it was then)."""
    for sessions in sorted({r["sessions"] for r in results}):
        pairs = [(r["event_loop_cpu_us_per_pose"], f["event_loop_cpu_us_per_pose"])
                 for r, f in zip(results, floor) if r["sessions"] == sessions]
        ours, stack = (float(np.median(side)) for side in zip(*pairs))
        ratio = float(np.median([o / f for o, f in pairs]))
        print(f"{sessions} streams: event loop {ours:.0f} us a pose, the framework floor {stack:.0f} us; "
              f"paired runs {ratio:.2f}x the floor")


def server_settings(env: dict[str, str]) -> Settings:
    """The settings the started server runs with (its environment's MGCN_ variables), for its threads and lanes."""
    return Settings(**{key[len("MGCN_"):].lower(): value for key, value in env.items() if key.startswith("MGCN_")})


def run_kind(args: argparse.Namespace, duration: float) -> str:
    """This run's key in the results document: how it is deployed where that is not one process, else what
    it does (a sweep of counts, a soak, or a single count)."""
    if args.balancer:
        return "balancer"
    if args.workers > 1:
        return "workers"
    if args.sweep:
        return "sweep"
    return "soak" if duration >= SOAK_S else "single"


def summarise(results: list[dict]) -> list[dict]:
    """Per session count over its runs: medians of the rates and latencies, the p99 range, and sums of
    what went wrong."""
    rows = []
    for sessions in sorted({r["sessions"] for r in results}):
        runs = [r for r in results if r["sessions"] == sessions]
        median = functools.partial(_median, runs)
        rows.append({
            "sessions": sessions, "runs": len(runs), "median_p50_ms": median("p50_ms"),
            "median_p99_ms": median("p99_ms"), "min_p99_ms": min(r["p99_ms"] for r in runs),
            "max_p99_ms": max(r["p99_ms"] for r in runs), "median_predictions_per_s": median("predictions_per_s"),
            "dropped": sum(r["dropped"] for r in runs), "expected": sum(r["expected"] for r in runs),
            "late": sum(r["late"] for r in runs), "errors": sum(r["errors"] + r["http_errors"] for r in runs),
            "rss_min_mib": min(r["rss_start_mib"] for r in runs), "rss_max_mib": max(r["rss_end_mib"] for r in runs),
            "median_server_cores": median("server_cores"), "median_load_client_cores": median("load_client_cores"),
        })
    return rows


def _median(runs: list[dict], key: str) -> float:
    return float(np.median([r[key] for r in runs]))


def print_summary(summary: list[dict]) -> None:
    print("\n| sessions at 25 fps | runs | p50 ms | p99 ms (median) | p99 range ms | predictions/s | dropped | "
          "late > 40 ms | errors | server RSS MiB | server cores | load client cores |\n"
          "|---|---|---|---|---|---|---|---|---|---|---|---|")
    for s in summary:
        print(f"| {s['sessions']} | {s['runs']} | {s['median_p50_ms']:.1f} | {s['median_p99_ms']:.1f} | "
              f"{s['min_p99_ms']:.1f}-{s['max_p99_ms']:.1f} | {s['median_predictions_per_s']:.0f} | "
              f"{s['dropped']} of {s['expected']} | {s['late']} | {s['errors']} | {s['rss_min_mib']:.0f} -> "
              f"{s['rss_max_mib']:.0f} | {s['median_server_cores']:.2f} | {s['median_load_client_cores']:.2f} |")


if __name__ == "__main__":
    main()
