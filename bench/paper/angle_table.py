"""The MGCN paper's Table I (joint angles, Euler MAE) reproduced on S11, and the angle model's MPJPE through
forward kinematics beside a position model's (Table II's "ours" row).

    python -m bench.paper.angle_table service/models/h36m-small-expmap-t10.onnx service/models/h36m-small-t10.onnx

The paper's 4 main actions and the 15-action average, at 80 / 160 / 320 / 400 ms, zero velocity in brackets,
under `srnn8` and `256`; the paper's average (measured on S5; S5 is not in the shared data) beside it. A row
with every angle difference wrapped onto the circle shows where one angle crossing +-pi moves the literature's
average (on `srnn8`'s 8 windows an action, one crossing adds about 2 pi / 120 = 0.05 rad to the average).
"""

from __future__ import annotations

from pathlib import Path

from tqdm import tqdm

from bench.records import command_line
from model.data import get_dataset, load_sequences
from model.evaluate import load_predictor
from model.evaluation import evaluate

MS = (80, 160, 320, 400)
MAIN_ACTIONS = ("walking", "eating", "smoking", "discussion")
PAPER_AVERAGE_MAE = (0.26, 0.49, 0.81, 0.92)  # Zhou et al., Table I, "ours", 15-action average on S5
PROTOCOLS = ("srnn8", "256")
REPRESENTATION_NAMES = {"expmap": "joint angles", "positions": "joint positions"}


def scores(path: Path, representation: str, folder: str, data_root: Path | None) -> dict:
    """{protocol: {action: entry}} of one model on `folder`, at 10 frames; refused before any data is loaded
    unless the model predicts `representation`."""
    predict, about = load_predictor(path)
    predicted = about.get("representation", "positions")
    if predicted != representation:
        raise SystemExit(f"{path} predicts {predicted}, not {REPRESENTATION_NAMES[representation]}")
    spec = get_dataset("h36m")
    sequences = load_sequences(spec, [folder], data_root, representation=representation)
    return evaluate(predict, spec, sequences, 10, PROTOCOLS, representation=representation)


def cells(entry: dict, metric: str, digits: int) -> str:
    model, zero = entry["model"][metric], entry["zero_velocity"][metric]
    return " | ".join(f"{model[ms]:.{digits}f} ({zero[ms]:.{digits}f})" for ms in MS)


def table_i(results: dict, name: str) -> str:
    lines = []
    for protocol in PROTOCOLS:
        lines += [f"**{name}, `{protocol}` windows, Euler MAE (rad), zero velocity in brackets**", "",
                  "| action | 80 ms | 160 ms | 320 ms | 400 ms |", "|---|---|---|---|---|"]
        table = results[protocol]
        lines += [f"| {action} | {cells(table[action], 'mae', 3)} |" for action in MAIN_ACTIONS]
        lines.append(f"| **average, 15 actions** | {cells(table['average'], 'mae', 3)} |")
        lines.append(f"| average, each angle difference wrapped to [-pi, pi) | "
                     f"{cells(table['average'], 'mae_wrapped', 3)} |")
        lines += ["| MGCN paper (S5), average | " + " | ".join(f"{v:.2f}" for v in PAPER_AVERAGE_MAE) + " |", ""]
    return "\n".join(lines)


def fk_beside_positions(angle_results: dict, angle_name: str, position_results: dict, position_name: str) -> str:
    lines = [("**32-joint MPJPE (mm), 15-action average: the angle model through forward kinematics beside a "
              "position model, zero velocity in brackets**"), "",
             "| model | protocol | 80 ms | 160 ms | 320 ms | 400 ms |", "|---|---|---|---|---|---|"]
    for protocol in PROTOCOLS:
        lines.append(f"| {angle_name} (angles, FK) | {protocol} | "
                     f"{cells(angle_results[protocol]['average'], 'fk', 1)} |")
        lines.append(f"| {position_name} (positions) | {protocol} | "
                     f"{cells(position_results[protocol]['average'], 'full', 1)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = command_line("bench.paper.angle_table", __doc__)
    parser.add_argument("angle_model", type=Path, help="a 10-frame expmap model (.onnx or .pt)")
    parser.add_argument("position_model", type=Path, nargs="?", help="a position model to set the FK MPJPE beside")
    parser.add_argument("--folder", default="S11")
    parser.add_argument("--data-root", type=Path, default=None)
    args = parser.parse_args(argv)
    models = [(args.angle_model, "expmap")] + ([(args.position_model, "positions")] if args.position_model else [])
    angles, *positions = [scores(path, representation, args.folder, args.data_root)
                          for path, representation in tqdm(models, desc="models", unit="model")]
    print(table_i(angles, args.angle_model.stem))
    if positions:
        print(fk_beside_positions(angles, args.angle_model.stem, positions[0], args.position_model.stem))


if __name__ == "__main__":
    main()
