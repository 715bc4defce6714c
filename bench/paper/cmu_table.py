"""The MGCN paper's Table IV (CMU, 3D) reproduced per action, beside its "ours 3D" and LTD 3D rows.

    python -m bench.paper.cmu_table service/models/cmu-small-t10.onnx service/models/cmu-small-t25.onnx

The official CMU windows (`cmu` protocol, model/windows.py) on the CMU test files, 38-joint MPJPE in mm, as
the papers average it. The 80-400 ms columns come from the first model (a 10-frame one, as in the papers),
1000 ms from the second (25 frames); one 25-frame model may serve both. Actions without a test file here
say so, and the averages cover the actions that have one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.records import command_line
from model.data import actions_without_files, get_dataset, load_split
from model.evaluate import first_frames, load_predictor
from model.evaluation import evaluate

SHORT_MS, LONG_MS = (80, 160, 320, 400), 1000
# Table IV of Zhou et al., 3D rows, mm at 80 / 160 / 320 / 400 / 1000 ms
PAPER = {
    "LTD 3D": {
        "basketball": (14.0, 25.4, 49.6, 61.4, 106.1), "basketball_signal": (3.5, 6.1, 11.7, 15.2, 53.9),
        "directing_traffic": (7.4, 15.1, 31.7, 42.2, 152.4), "jumping": (16.9, 34.4, 76.3, 96.8, 164.6),
        "running": (25.5, 36.7, 39.3, 39.9, 58.2), "soccer": (11.3, 21.5, 44.2, 55.8, 117.5),
        "walking": (7.7, 11.8, 19.4, 23.1, 40.2), "washwindow": (5.9, 11.9, 30.3, 40.0, 79.3),
    },
    "MGCN ours 3D": {
        "basketball": (10.8, 18.9, 38.2, 49.1, 97.3), "basketball_signal": (2.2, 4.0, 10.6, 14.8, 53.5),
        "directing_traffic": (5.9, 11.5, 25.6, 34.0, 132.8), "jumping": (13.4, 29.5, 74.0, 96.9, 162.1),
        "running": (17.4, 21.2, 20.6, 26.5, 65.1), "soccer": (9.1, 16.7, 37.5, 52.5, 119.5),
        "walking": (6.3, 10.2, 17.6, 20.5, 34.9), "washwindow": (4.4, 9.6, 27.4, 37.2, 74.9),
    },
}


def ours(short_model: Path, long_model: Path,
         data_root: Path | None = None) -> tuple[dict[str, tuple[float, ...]], dict[str, tuple[float, ...]]]:
    """({action: (80, 160, 320, 400, 1000 ms)} of the models, the same of zero velocity) on the official windows,
    for the actions with a test file."""
    spec = get_dataset("cmu")
    sequences = load_split(spec, "test", data_root)
    columns: dict[str, dict[str, list[float]]] = {"model": {}, "zero_velocity": {}}
    for path, wanted in tqdm(((short_model, SHORT_MS), (long_model, (LONG_MS,))), desc="models", unit="model"):
        predict, about = load_predictor(path)
        horizon = 10 if wanted == SHORT_MS else 25
        if about["horizon"] < horizon:
            raise SystemExit(f"{path} predicts {about['horizon']} frames; {horizon} are needed for {wanted[-1]} ms")
        if about["horizon"] > horizon:
            predict = first_frames(predict, horizon)
        table = evaluate(predict, spec, sequences, horizon, ("cmu",))["cmu"]
        for action, entry in table.items():
            if action != "average" and not entry.get("missing"):
                for name, values in columns.items():
                    values.setdefault(action, []).extend(entry[name]["full"][ms] for ms in wanted)
    model, still = ({action: tuple(v) for action, v in values.items()} for values in columns.values())
    return model, still


def markdown(measured: dict[str, tuple[float, ...]], zero: dict[str, tuple[float, ...]], label: str,
             untrained: list[str]) -> str:
    """The table, zero velocity beside the models; `untrained` actions (no training file) are marked and left
    out of one of the averages, as the models never saw that motion."""
    rows = {label: measured, "zero velocity": zero, **PAPER}
    header = "| action | " + " | ".join(f"{name} 80 / 160 / 320 / 400 / 1000" for name in rows) + " |"
    lines = [header, "|---|" + "---|" * len(rows)]

    def cells(values: tuple[float, ...] | None, absent: str = "no test file here") -> str:
        return " / ".join(f"{v:.1f}" for v in values) if values else absent

    for action in PAPER["LTD 3D"]:
        name = f"{action} (no training file here)" if action in untrained else action
        lines.append(f"| {name} | " + " | ".join(cells(r.get(action)) for r in rows.values()) + " |")
    trained = [a for a in measured if a not in untrained]
    for name, actions in (("average, the 8 actions", list(PAPER["LTD 3D"])),
                          (f"**average, the {len(measured)} with test files here**", list(measured)),
                          (f"average, the {len(trained)} with training and test files here", trained)):
        averages = [tuple(np.mean([r[a] for a in actions], axis=0)) if all(a in r for a in actions) else None
                    for r in rows.values()]
        lines.append(f"| {name} | " + " | ".join(cells(a, "not every action here") for a in averages) + " |")
    worse = [f"{action} at {ms} ms" for action in measured
             for ms, ours_mm, still_mm in zip((*SHORT_MS, LONG_MS), measured[action], zero[action])
             if ours_mm > still_mm]
    lines.append("")
    lines.append(f"Above zero velocity: {', '.join(worse)}." if worse else "Below zero velocity everywhere.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = command_line("bench.paper.cmu_table", __doc__)
    parser.add_argument("short_model", type=Path, help="scores 80-400 ms (a 10- or 25-frame .onnx or .pt)")
    parser.add_argument("long_model", type=Path, help="scores 1000 ms (a 25-frame .onnx or .pt)")
    parser.add_argument("--data-root", type=Path, default=None)
    args = parser.parse_args(argv)
    label = f"{args.short_model.stem}" + ("" if args.long_model == args.short_model else f" + {args.long_model.stem}")
    spec = get_dataset("cmu")
    untrained = actions_without_files(spec, spec.splits["train"], args.data_root)
    print(markdown(*ours(args.short_model, args.long_model, args.data_root), label, untrained))


if __name__ == "__main__":
    main()
