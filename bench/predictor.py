"""Predictor benchmark: onnxruntime latency and throughput per preset and horizon, against the GEMM peak
and PyTorch eager measured in the same run, plus optional dynamic INT8 with its MPJPE cost.

    python -m bench.predictor                       # every preset and horizon, and the peer if present
    python -m bench.predictor --presets small --int8
    python -m bench.predictor --presets --sizes feature_dim=96 feature_dim=128,gcn_blocks=3   # sizes to train

Not a test: run it on an otherwise idle machine; it prints a markdown table and writes JSON
(bench/results/predictor.json unless --json says otherwise).
"""

from __future__ import annotations

import collections
import functools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from tqdm import tqdm

from bench.records import PEERS, RESULTS, ROOT, command_line, write_json
from model import build_model
from model.export import export_onnx, fold_batch_norms
from model.info import cost, network_cost
from model.presets import make_config
from service.core.onnx_options import session_options

BATCHES = (1, 8, 32, 64)


_TIME_PRODUCTS = """
import json, statistics, sys, time, numpy as np
rng = np.random.default_rng(0)
medians = []
for m, k, n in json.loads(sys.argv[1]):
    a, b = rng.standard_normal((m, k), dtype=np.float32), rng.standard_normal((k, n), dtype=np.float32)
    for _ in range(3):
        a @ b
    times = []
    for _ in range(int(sys.argv[2])):
        started = time.perf_counter(); a @ b; times.append(time.perf_counter() - started)
    medians.append(statistics.median(times))
print(json.dumps(medians))
"""


def product_seconds(shapes: list[tuple[int, int, int]], threads: int, repeats: int) -> list[float]:
    """Median numpy float32 time of each (m, k, n) matrix product, in a fresh process so that the BLAS
    thread count takes effect."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": str(threads), "OMP_NUM_THREADS": str(threads)}
    result = subprocess.run([sys.executable, "-c", _TIME_PRODUCTS, json.dumps(shapes), str(repeats)], env=env,
                            capture_output=True, text=True, check=True)
    return json.loads(result.stdout)


def gemm_peak_gflops(threads: int, size: int = 2048, repeats: int = 7) -> float:
    """The numpy float32 GEMM rate of a big square product on these threads: the practical FLOP ceiling."""
    (seconds,) = product_seconds([(size, size, size)], threads, repeats)
    return 2 * size ** 3 / seconds / 1e9


class _MatmulShapes(TorchDispatchMode):
    """Records the (m, k, n) of every matrix product a forward pass runs (batched ones count per matrix)."""

    def __init__(self) -> None:
        super().__init__()
        self.counts: collections.Counter[tuple[int, int, int]] = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        aten = torch.ops.aten
        if func in (aten.mm.default, aten.bmm.default, aten.addmm.default):
            a, b = args[1:3] if func is aten.addmm.default else args[:2]
            matrices = a.shape[0] if a.dim() == 3 else 1
            self.counts[(a.shape[-2], a.shape[-1], b.shape[-1])] += matrices
        return func(*args, **(kwargs or {}))


def matmul_shape_floor_ms(network: torch.nn.Module, observed: torch.Tensor, threads: int) -> float:
    """The time numpy's GEMM needs for exactly the matrix products of one prediction, summed: a floor that,
    unlike FLOPs / peak, respects the model's shapes (thin, small-M products run far from the big-GEMM peak)."""
    recorder = _MatmulShapes()
    with torch.no_grad(), recorder:
        network(observed)
    shapes = list(recorder.counts)
    medians = product_seconds(shapes, threads, 200)
    return 1000 * sum(recorder.counts[shape] * seconds for shape, seconds in zip(shapes, medians))


def session(path: Path, threads: int) -> onnxruntime.InferenceSession:
    """The service's session options, with spinning on: best-case latency on an otherwise idle machine."""
    return onnxruntime.InferenceSession(str(path), session_options(threads, allow_spinning=True),
                                        providers=["CPUExecutionProvider"])


def predictor(ort: onnxruntime.InferenceSession):
    """The graph as model.evaluation scores a predictor: windows in, forecast out."""
    return lambda windows: ort.run(None, {"poses": windows.astype(np.float32)})[0]


def latencies_ms(run, repeats: int) -> list[float]:
    return paired_latencies_ms([run], repeats)[0]


def paired_latencies_ms(runs: list, repeats: int, block: int = 25) -> list[list[float]]:
    """Each callable's latencies, in alternating blocks so that a noisy neighbour on a shared machine
    slows them alike and their ratio stays fair. The pause at each switch lets the other library's
    spinning threads go idle first; the first runs of a block are warm-up."""
    times: list[list[float]] = [[] for _ in runs]
    while len(times[0]) < repeats:
        for run, samples in zip(runs, times):
            time.sleep(0.2)
            for _ in range(3):
                run()
            for _ in range(min(block, repeats - len(samples))):
                started = time.perf_counter()
                run()
                samples.append((time.perf_counter() - started) * 1000)
    return times


def percentile(values: list[float], q: float) -> float:
    return float(np.percentile(values, q))


def bench_model(preset: str, horizon: int, threads: int, repeats: int, folder: Path, peak: float) -> dict:
    network = build_model(preset, horizon=horizon).eval()
    path = folder / f"{preset}-t{horizon}.onnx"
    export_onnx(build_model(preset, horizon=horizon).eval(), path)
    ort = session(path, threads)
    flops = cost(preset, horizon)["flops"]
    row = {"preset": preset, "horizon": horizon, "mflop": flops / 1e6}
    single = np.random.default_rng(0).normal(scale=300, size=(1, 10, 66)).astype(np.float32)
    torch.set_num_threads(threads)
    tensor = torch.from_numpy(single)
    with torch.inference_mode():
        ort_ms, eager_ms = paired_latencies_ms([lambda: ort.run(None, {"poses": single}), lambda: network(tensor)],
                                               repeats)
    row.update(p50_ms=statistics.median(ort_ms), p99_ms=percentile(ort_ms, 99))
    row["torch_eager_p50_ms"] = statistics.median(eager_ms)
    row["ort_speedup_vs_eager"] = row["torch_eager_p50_ms"] / row["p50_ms"]
    for batch in BATCHES:
        windows = np.repeat(single, batch, axis=0)
        times = latencies_ms(functools.partial(ort.run, None, {"poses": windows}),
                             max(10, repeats // max(1, batch // 4)))
        seconds = statistics.median(times) / 1000
        row[f"throughput_b{batch}"] = batch / seconds
        row[f"gflops_b{batch}"] = flops * batch / seconds / 1e9
    row["peak_fraction_b32"] = row["gflops_b32"] / peak
    row["flop_floor_ms"] = flops / (peak * 1e9) * 1000
    row["p50_over_floor"] = row["p50_ms"] / row["flop_floor_ms"]
    folded = fold_batch_norms(build_model(preset, horizon=horizon))
    row["shape_floor_ms"] = matmul_shape_floor_ms(folded, torch.from_numpy(single), threads)
    row["p50_over_shape_floor"] = row["p50_ms"] / row["shape_floor_ms"]
    return row


def position_models(models_dir: Path, pattern: str = "*.onnx") -> list[tuple[Path, dict]]:
    """The shipped position models (angle models answer radians) with their cards."""
    found = [(path, json.loads(path.with_suffix(".json").read_text())) for path in sorted(models_dir.glob(pattern))]
    return [(path, card) for path, card in found if card.get("representation", "positions") == "positions"]


def bench_int8(models_dir: Path, threads: int, repeats: int, folder: Path) -> list[dict]:
    """Dynamic INT8 of each shipped position model: latency and the validation MPJPE change (data permitting)."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    from model.data import default_data_root, get_dataset, load_split
    from model.evaluation import evaluate

    rows = []
    for path, card in tqdm(position_models(models_dir), desc="int8", unit="model"):  # scored in mm here
        quantised = folder / f"{path.stem}.int8.onnx"
        quantize_dynamic(str(path), str(quantised), weight_type=QuantType.QInt8)
        row = {"model": card["name"]}
        single = np.zeros((1, 10, 3 * len(card["skeleton"]["joint_names"])), np.float32)
        for label, p in (("fp32", path), ("int8", quantised)):
            s = session(p, threads)
            row[f"{label}_p50_ms"] = statistics.median(latencies_ms(functools.partial(s.run, None, {"poses": single}),
                                                                    repeats))
            spec = get_dataset(card["dataset"])
            try:
                sequences = load_split(spec, "val", default_data_root())
            except FileNotFoundError:
                continue
            results = evaluate(predictor(s), spec, sequences, card["horizon"], (spec.validation_protocol,))
            average = results[spec.validation_protocol]["average"]["model"]["full"]
            row[f"{label}_val_mm"] = float(np.mean(list(average.values())))
        if "int8_val_mm" in row:
            row["mpjpe_cost_pct"] = 100 * (row["int8_val_mm"] / row["fp32_val_mm"] - 1)
        row["faster"] = row["int8_p50_ms"] < row["fp32_p50_ms"]
        rows.append(row)
    return rows


PEER_GRAPHS = {10: "simlpe_step.onnx", 25: "simlpe_rollout25.onnx"}  # the peer's graph for each of our horizons


def bench_peer(models_dir: Path, peer_dir: Path, threads: int, repeats: int) -> list[dict]:
    """Batch-1 latency of each shipped Human3.6M position model (the peer forecasts positions) against the
    peer's graph for the same horizon, timed in alternating blocks in this run: the cost budget is at most 2x
    the peer's p50."""
    rows = []
    for path, card in tqdm(position_models(models_dir, "h36m-*.onnx"), desc="beside the peer", unit="model"):
        peer_path = peer_dir / PEER_GRAPHS[card["horizon"]]
        ours, theirs = session(path, threads), session(peer_path, threads)
        peer_input = theirs.get_inputs()[0]
        poses = np.random.default_rng(0).normal(scale=300, size=(1, card["input_frames"], 66)).astype(np.float32)
        history = np.random.default_rng(0).normal(scale=0.3, size=(1, peer_input.shape[1], 66)).astype(np.float32)
        ours_ms, peer_ms = paired_latencies_ms([functools.partial(ours.run, None, {"poses": poses}),
                                                functools.partial(theirs.run, None, {peer_input.name: history})],
                                               repeats)
        rows.append({"model": card["name"], "horizon": card["horizon"], "p50_ms": statistics.median(ours_ms),
                     "peer": peer_path.name, "peer_p50_ms": statistics.median(peer_ms),
                     "ratio": statistics.median(ours_ms) / statistics.median(peer_ms)})
    return rows


def size_overrides(text: str) -> dict[str, int]:
    """"feature_dim=128,gcn_blocks=3" -> the `small` preset's fields to change (integers)."""
    pairs = [item.partition("=") for item in text.split(",")]
    if any(not key or not value.isdigit() for key, _, value in pairs):
        raise ValueError(f"{text!r} is not KEY=INTEGER[,KEY=INTEGER...]")
    return {key: int(value) for key, _, value in pairs}


def bench_sizes(sizes: list[str], horizons: list[int], peer_dir: Path, threads: int, repeats: int,
                folder: Path) -> list[dict]:
    """Batch-1 latency of untrained `small` networks with fields changed, against the peer's graph for each
    horizon, all in one set of alternating blocks: what a size would cost before it is trained."""
    rows = []
    for horizon in horizons:
        peer = session(peer_dir / PEER_GRAPHS[horizon], threads)
        peer_input = peer.get_inputs()[0]
        history = np.random.default_rng(0).normal(scale=0.3, size=(1, peer_input.shape[1], 66)).astype(np.float32)
        poses = np.random.default_rng(0).normal(scale=300, size=(1, 10, 66)).astype(np.float32)
        runs = [functools.partial(peer.run, None, {peer_input.name: history})]
        for size in sizes:
            path = folder / f"size-{len(runs)}-t{horizon}.onnx"
            export_onnx(build_model("small", horizon=horizon, **size_overrides(size)).eval(), path)
            runs.append(functools.partial(session(path, threads).run, None, {"poses": poses}))
        peer_ms, *size_ms = paired_latencies_ms(runs, repeats)
        for size, times in zip(sizes, size_ms):
            size_cost = network_cost(make_config("small", horizon=horizon, **size_overrides(size)))
            rows.append({"size": size, "horizon": horizon, "parameters": size_cost["parameters"],
                         "mflop": size_cost["flops"] / 1e6, "p50_ms": statistics.median(times),
                         "peer": PEER_GRAPHS[horizon], "peer_p50_ms": statistics.median(peer_ms),
                         "ratio": statistics.median(times) / statistics.median(peer_ms)})
    return rows


def main() -> None:
    parser = command_line("bench.predictor", __doc__)
    parser.add_argument("--presets", nargs="*", default=["small", "paper"])
    parser.add_argument("--sizes", nargs="*", default=[], metavar="KEY=N[,KEY=N]",
                        help="untrained sizes of `small` timed beside the peer (needs --peer)")
    parser.add_argument("--horizons", nargs="+", type=int, default=[10, 25])
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    parser.add_argument("--repeats", type=int, default=300, help="timed runs for batch-1 latency")
    parser.add_argument("--int8", action="store_true", help="also quantise the shipped models (dynamic INT8)")
    parser.add_argument("--models", type=Path, default=ROOT / "service" / "models")
    parser.add_argument("--peer", type=Path, default=PEERS,
                        help="folder of the peer's ONNX graphs, timed beside the shipped models (skipped if absent)")
    parser.add_argument("--peer-threads", type=int, default=1,
                        help="threads for the side-by-side peer timing (1: the service's default per batch)")
    parser.add_argument("--json", type=Path, default=RESULTS / "predictor.json", help="default: %(default)s")
    args = parser.parse_args()

    peak = gemm_peak_gflops(args.threads)
    print(f"numpy float32 GEMM peak on {args.threads} threads: {peak:.1f} GFLOP/s")
    with tempfile.TemporaryDirectory() as tmp:
        grid = [(p, h) for p in args.presets for h in args.horizons]
        rows = [bench_model(p, h, args.threads, args.repeats, Path(tmp), peak)
                for p, h in tqdm(grid, desc="presets x horizons", unit="model")]
        int8 = bench_int8(args.models, args.threads, args.repeats, Path(tmp)) if args.int8 else []
        sizes = bench_sizes(args.sizes, args.horizons, args.peer, args.peer_threads, args.repeats,
                            Path(tmp)) if args.sizes else []
    peer = bench_peer(args.models, args.peer, args.peer_threads, args.repeats) if args.peer.is_dir() else []
    print("\n| preset | T | MFLOP | p50 ms | p99 ms | eager p50 ms | ORT/eager | pred/s b1 | b8 | b32 | b64 "
          "| GFLOP/s b32 | % of GEMM peak | p50 / FLOP floor | matmul-shape floor ms | p50 / shape floor |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['preset']} | {r['horizon']} | {r['mflop']:.0f} | {r['p50_ms']:.3f} | {r['p99_ms']:.3f} | "
              f"{r['torch_eager_p50_ms']:.3f} | {r['ort_speedup_vs_eager']:.1f}x | {r['throughput_b1']:.0f} | "
              f"{r['throughput_b8']:.0f} | {r['throughput_b32']:.0f} | {r['throughput_b64']:.0f} | "
              f"{r['gflops_b32']:.1f} | {100 * r['peak_fraction_b32']:.0f}% | {r['p50_over_floor']:.2f} | "
              f"{r['shape_floor_ms']:.2f} | {r['p50_over_shape_floor']:.2f} |")
    if int8:
        print("\n| model | fp32 p50 ms | int8 p50 ms | fp32 val mm | int8 val mm | MPJPE cost |\n"
              "|---|---|---|---|---|---|")
        for r in int8:
            print(f"| {r['model']} | {r['fp32_p50_ms']:.3f} | {r['int8_p50_ms']:.3f} | "
                  f"{r.get('fp32_val_mm', float('nan')):.2f} | {r.get('int8_val_mm', float('nan')):.2f} | "
                  f"{r.get('mpjpe_cost_pct', float('nan')):+.2f}% |")
    if peer:
        print("\n| shipped model | p50 ms | peer graph | peer p50 ms | ratio (budget <= 2x) |\n|---|---|---|---|---|")
        for r in peer:
            print(f"| {r['model']} | {r['p50_ms']:.3f} | {r['peer']} | {r['peer_p50_ms']:.3f} | {r['ratio']:.2f}x |")
    if sizes:
        print("\n| size (of small) | T | parameters | MFLOP | p50 ms | peer graph | peer p50 ms | ratio |\n"
              "|---|---|---|---|---|---|---|---|")
        for r in sizes:
            print(f"| {r['size']} | {r['horizon']} | {r['parameters'] / 1e6:.2f} M | {r['mflop']:.0f} | "
                  f"{r['p50_ms']:.3f} | {r['peer']} | {r['peer_p50_ms']:.3f} | {r['ratio']:.2f}x |")
    write_json(args.json, {"gemm_peak_gflops": peak, "threads": args.threads, "models": rows, "int8": int8,
                           "peer": peer, "sizes": sizes})


if __name__ == "__main__":
    main()
