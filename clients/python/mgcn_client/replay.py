"""mgcn-replay: stream a real recording to a running service and score its live predictions.

At the recording's frame rate (or as fast as possible), pose by pose over the websocket; at the end,
MPJPE of each prediction against what really happened next, at 80..1000 ms, and the latency the
client saw. The end-to-end check that the deployed service predicts what the offline evaluation says.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import httpx
import numpy as np

from mgcn_client.client import MotionClient, StreamPrediction
from mgcn_client.errors import ServiceError
from mgcn_client.mcap_recording import require_mcap, write_mcap

HORIZONS_MS = (80, 160, 320, 400, 560, 1000)


FORMATS = ("'.npy': an array (frames, joints, 3) in mm; '.json': {\"frames\": [frames][joints][3]} as the demo "
           "page takes (units mm, or \"units\": \"m\"); '.txt'/'.txt.gz': H3.6M or CMU exp-map text")
DATASET_BY_JOINTS = {22: "h36m", 25: "cmu"}  # the models' used joints
DATASET_BY_WIDTH = {99: "h36m", 117: "cmu"}  # exp-map values a line


def read_positions(path: Path) -> np.ndarray | None:
    """(frames, joints, 3) mm from a .npy or .json clip; None for exp-map text; any other file is an error."""
    if path.suffix == ".npy":
        positions = np.load(path)
    elif path.suffix == ".json":
        clip = json.loads(path.read_text())
        frames = clip.get("frames") if isinstance(clip, dict) else None
        if frames is None:
            raise ValueError(f"{path}: a JSON clip needs \"frames\": [frames][joints][3]")
        positions = np.asarray(frames, dtype=np.float64) * (1000.0 if clip.get("units") == "m" else 1.0)
    elif path.name.endswith((".txt", ".txt.gz")):
        return None
    else:
        raise ValueError(f"{path}: unknown recording format; known: {FORMATS}")
    if positions.ndim != 3 or positions.shape[2] != 3:
        raise ValueError(f"{path}: expected (frames, joints, 3) positions, got {positions.shape}")
    return positions.astype(np.float32)


def guess_dataset(path: Path, positions: np.ndarray | None) -> str | None:
    """h36m or cmu: from the joint count of positions, or from the exp-map text's width."""
    if positions is not None:
        return DATASET_BY_JOINTS.get(positions.shape[1])
    import gzip

    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as text:
        return DATASET_BY_WIDTH.get(len(text.readline().split(",")))


def load_recording(path: Path, positions: np.ndarray | None, dataset: str, joints: int) -> np.ndarray:
    """(frames, joints, 3) positions in mm at 25 fps, in the model's joint order.

    Clips (.npy, .json) are taken as they are; exp-map text files go through the project's loaders
    (the same FK, downsampling and joint selection as training).
    """
    if positions is None:
        try:
            from model.data import get_dataset
            from model.data.expmap_text import load_positions
        except ImportError:
            sys.exit("exp-map files need the project's loaders (pip install the mgcn-motion package); "
                     "or pass a .npy or .json clip")
        spec = get_dataset(dataset)
        positions = load_positions(path, spec.skeleton)[:, list(spec.skeleton.used_joints)]
    if positions.shape[1:] != (joints, 3):
        sys.exit(f"{path}: the model takes (frames, {joints}, 3) positions, got {positions.shape}")
    return positions.astype(np.float32)


def score(recording: np.ndarray, predictions: dict[int, np.ndarray], fps: int) -> dict[int, float]:
    """Mean joint error (mm) per horizon over every prediction whose true future is in the recording."""
    errors: dict[int, list[float]] = {ms: [] for ms in HORIZONS_MS}
    for seq, frames in predictions.items():
        for ms in HORIZONS_MS:
            step = ms * fps // 1000
            if step <= len(frames) and seq + step < len(recording):
                errors[ms].append(float(np.linalg.norm(frames[step - 1] - recording[seq + step], axis=-1).mean()))
    return {ms: float(np.mean(v)) for ms, v in errors.items() if v}


def progress(done: int, total: int) -> None:
    width = 30
    filled = width * done // max(total, 1)
    sys.stderr.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} poses")
    sys.stderr.flush()


def default_model(models: list[dict], dataset: str, horizon: int) -> str | None:
    """The model the service would choose for this dataset: positions, the shortest own horizon that serves
    `horizon`, a joined forecast where there is one, else one pass a window (not an ensemble or a mirrored
    model); None if there is none."""
    candidates = [m for m in models if m["dataset"] == dataset and horizon in m["horizons"]
                  and m["representation"] == "positions"]
    chosen = min(candidates, key=lambda m: (max(m["horizons"]), m.get("joined_from") is None, m["passes"],
                                            m["name"]), default=None)
    return chosen["name"] if chosen else None


def main(argv: list[str] | None = None) -> None:
    try:
        _replay(argv)
    except (httpx.HTTPError, ServiceError, OSError, ValueError) as error:
        sys.exit(f"mgcn-replay: {error}")


def _replay(argv: list[str] | None) -> None:
    parser = argparse.ArgumentParser(prog="mgcn-replay", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("recording", type=Path, help=f"the motion to replay: {FORMATS}")
    parser.add_argument("--url", default="http://127.0.0.1:8000", help="service base URL")
    parser.add_argument("--model", help="model name (default: the service's default for the horizon)")
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--dataset", choices=["h36m", "cmu"],
                        help="default: from the joint count of a clip, or the width of exp-map text")
    parser.add_argument("--speed", type=float, default=1.0, help="playback speed: 1 = the recording's frame rate")
    parser.add_argument("--fast", action="store_true", help="as fast as possible: the server then answers only the "
                                                            "newest window, so only those predictions are scored")
    parser.add_argument("--frames", type=int, help="replay only the first N frames")
    parser.add_argument("--uncertainty", type=float, help="ask for radii at this coverage, e.g. 0.9")
    parser.add_argument("--mcap", type=Path, help="also write the observed poses, predictions and radii to this "
                                                  "MCAP file, as Foxglove scenes (needs the client's mcap extra)")
    parser.add_argument("--api-key")
    args = parser.parse_args(argv)
    if args.mcap:
        require_mcap()

    with MotionClient(args.url, args.api_key) as client:
        models = {m["name"]: m for m in client.models()}
        positions = read_positions(args.recording)
        dataset = args.dataset or guess_dataset(args.recording, positions) or "h36m"
        model_name = args.model or default_model(list(models.values()), dataset, args.horizon)
        if model_name not in models:
            sys.exit(f"mgcn-replay: no {dataset} model for horizon {args.horizon}; models: {sorted(models)}")
        card = models[model_name]
        recording = load_recording(args.recording, positions, card["dataset"], len(card["skeleton"]["joint_names"]))
        if args.frames:
            recording = recording[:args.frames]
        predictions: dict[int, StreamPrediction] = {}
        sent_at: dict[int, float] = {}
        latencies: list[float] = []

        def timed_poses():
            for seq, pose in enumerate(recording):
                sent_at[seq] = time.perf_counter()
                if seq % 25 == 0:
                    progress(seq, len(recording))
                yield pose

        started, start_ns = time.perf_counter(), time.time_ns()
        for prediction in client.stream(timed_poses(), args.horizon, model_name, encoding="f32",
                                        fps=None if args.fast else card["fps"] * args.speed,
                                        uncertainty=args.uncertainty):
            latencies.append((time.perf_counter() - sent_at[prediction.seq]) * 1000)
            predictions[prediction.seq] = prediction
        progress(len(recording), len(recording))
        sys.stderr.write("\n")
    elapsed = time.perf_counter() - started
    errors = score(recording, {seq: p.frames for seq, p in predictions.items()}, card["fps"])
    expected = max(0, len(recording) - card["input_frames"] + 1)
    print(f"{args.recording.name}: {len(recording)} poses in {elapsed:.1f} s with {model_name}, "
          f"{len(predictions)}/{expected} predictions")
    if len(predictions) < expected:
        print(f"scored the {len(predictions)} windows the server answered of {expected} (with --fast it answers "
              f"only the newest window when poses arrive faster than it predicts; replay in real time to score all)")
    print("| horizon | " + " | ".join(f"{ms} ms" for ms in errors) + " |")
    print("|---|" + "---|" * len(errors))
    print("| MPJPE mm | " + " | ".join(f"{v:.1f}" for v in errors.values()) + " |")
    if latencies:
        p50, p99 = np.percentile(latencies, [50, 99])
        print(f"client-side latency: p50 {p50:.2f} ms, p99 {p99:.2f} ms")
    if args.mcap:
        counts = write_mcap(args.mcap, recording, predictions, card["skeleton"]["parents"], card["fps"], start_ns)
        print(f"wrote {args.mcap}: " + ", ".join(f"{n} {topic}" for topic, n in counts.items()))


if __name__ == "__main__":
    main()
