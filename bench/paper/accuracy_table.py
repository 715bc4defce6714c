"""The README's Human3.6M headline table: each model and the peer on S11, srnn8 and 256, 32-joint MPJPE in mm
with zero velocity in brackets, scored on the same future frames in one run.

    python -m bench.paper.accuracy_table service/models/h36m-small-t10.onnx service/models/h36m-small-t25.onnx

Models may be exported .onnx files or checkpoints (.pt); the peer is ../shared/peers/simlpe's 25-frame graph,
scored twice: as published, on its 50 observed frames, and shown only the 10 our models see (the 40 before them
held still, `mgcn-eval --peer-history 10`), which tells how much of its lead is the longer history.
"""

from __future__ import annotations

from pathlib import Path

from tqdm import tqdm

from bench.records import PEERS, command_line
from model.data import default_data_root, get_dataset, load_sequences
from model.evaluate import load_peer, load_predictor
from model.evaluation import evaluate
from model.metrics import HORIZONS_MS
from model.windows import INPUT_FRAMES

PEER = PEERS / "simlpe_rollout25.onnx"


def rows(paths: list[Path], peer: Path | None, protocols: tuple[str, ...]) -> list[tuple[str, str, dict]]:
    spec = get_dataset("h36m")
    sequences = load_sequences(spec, ["S11"], default_data_root())
    scored = []
    candidates = [(load_predictor(p), INPUT_FRAMES) for p in paths]
    if peer is not None and peer.exists():
        for history in (None, INPUT_FRAMES):
            predict, about = load_peer(peer, history=history)
            label = (f"{about['observed_frames']} input frames" if history is None else
                     f"shown only the last {history} of its {about['observed_frames']} input frames")
            candidates.append(((predict, {**about, "model": f"siMLPe (peer, {label})"}), about["observed_frames"]))
    for (predict, about), observed in tqdm(candidates, desc="models", unit="model"):
        results = evaluate(predict, spec, sequences, about["horizon"], protocols, observed)
        for protocol in protocols:
            scored.append((about["model"], protocol, results[protocol]["average"]))
    return scored


def markdown(scored: list[tuple[str, str, dict]]) -> str:
    lines = ["| model | protocol | " + " | ".join(f"{ms} ms" for ms in HORIZONS_MS) + " |",
             "|---|---|" + "---|" * len(HORIZONS_MS)]
    for name, protocol, average in scored:
        model, zero = average["model"]["full"], average["zero_velocity"]["full"]
        cells = [f"{model[ms]:.1f} ({zero[ms]:.1f})" if ms in model else "–" for ms in HORIZONS_MS]
        lines.append(f"| {name} | {protocol} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = command_line("bench.paper.accuracy_table", __doc__)
    parser.add_argument("models", type=Path, nargs="+")
    parser.add_argument("--peer", type=Path, default=PEER, help="the peer's ONNX graph (skipped if absent)")
    parser.add_argument("--protocols", nargs="+", default=["srnn8", "256"])
    args = parser.parse_args()
    print(markdown(rows(args.models, args.peer, tuple(args.protocols))))


if __name__ == "__main__":
    main()
