"""Accuracy of world-frame requests through the service's own transforms, by the layout the poses come in:
the full tree (y up, mm) against, for Human3.6M, the 17 keypoints of pose estimators (z up, metres), on
recordings with the global motion kept, scored over the 17 keypoints and (full tree) over all its joints.

    python -m bench.layouts service/models/h36m-small-t10.onnx
    python -m bench.layouts service/models/h36m-small-t10.onnx --folder S11
    python -m bench.layouts service/models/h36m-small-t10.onnx --root-path service/models/h36m-root-path.onnx
    python -m bench.layouts service/models/cmu-small-t10.onnx --folder test

MPJPE in mm under the test protocols' windows (srnn8, 256), averaged over actions; zero velocity (the last
observed pose held, global motion included) beside. Results go to bench/results/layouts.json, keyed by model and
folder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime

from bench.records import RESULTS, command_line, update_key
from model.calibration import FULL_LAYOUT
from model.data import get_dataset, load_sequences
from model.metrics import horizon_frames
from model.windows import INPUT_FRAMES, protocol_windows
from service.core.card import ModelCard
from service.core.frames import Z_UP_TO_Y_UP, PoseFormat, to_model_frame
from service.core.onnx_options import open_model
from service.core.root_path import RootPathModel, client_answers

FORMATS = {"h36m32": PoseFormat(layout="h36m32", frame="world"), "cmu38": PoseFormat(layout="cmu38", frame="world"),
           "h36m17": PoseFormat(layout="h36m17", frame="world", up="z", units="m")}


def keypoint_windows(windows: np.ndarray, card: ModelCard) -> np.ndarray:
    """World windows (y up, mm, full tree) as a pose estimator feeding a robot sends them: h36m17, z up, m."""
    return windows[:, :, list(card.keypoint_layouts["h36m17"].joints)] @ Z_UP_TO_Y_UP / 1000.0


def answers_in_mm(session: onnxruntime.InferenceSession, card: ModelCard, observed: np.ndarray, layout: str,
                  horizon: int, root_path: RootPathModel | None = None) -> np.ndarray:
    """(n, 10, joints, 3) client poses -> (n, horizon, joints, 3) answers, back in y-up mm; the root placed by
    `root_path`, else at constant velocity."""
    fmt = FORMATS[layout]
    rows, motions = (np.stack(part) for part in zip(*(to_model_frame(window, fmt, card) for window in observed)))
    future = session.run(None, {"poses": rows})[0][:, :horizon]
    answers = np.stack(client_answers(future, rows, motions, fmt, card, root_path))
    return answers if layout != "h36m17" else answers @ Z_UP_TO_Y_UP.T * 1000.0


def mpjpe(predicted: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.linalg.norm(predicted - truth, axis=-1).mean(axis=(0, 2))


def study(model: Path, folder: str, threads: int = 1, root_path_file: Path | None = None) -> dict:
    session, card_dict = open_model(model, threads)
    card = ModelCard.from_dict(card_dict, model)
    root_path = None if root_path_file is None else RootPathModel(root_path_file, *open_model(root_path_file,
                                                                                              threads))
    spec = get_dataset(card.dataset)
    full = FULL_LAYOUT[card.skeleton]
    tree = f"{card.full_tree_joints} joints"
    keypoints = list(card.keypoint_layouts["h36m17"].joints) if "h36m17" in card.keypoint_layouts else None
    sequences = load_sequences(spec, [folder], representation="world")
    horizon, frames_at = card.horizon, horizon_frames(card.horizon)
    result: dict = {}
    for protocol in spec.test_protocols:
        rows: dict[str, list[np.ndarray]] = {}
        for action in spec.actions:
            windows = protocol_windows(sequences, action, protocol, INPUT_FRAMES + horizon).astype(np.float64)
            if len(windows) == 0:
                continue
            truth = windows[:, INPUT_FRAMES:]
            held = np.repeat(windows[:, INPUT_FRAMES - 1:INPUT_FRAMES], horizon, axis=1)
            scores = {f"zero velocity, {tree}": mpjpe(held, truth)}
            if keypoints is not None:
                sent = keypoint_windows(windows[:, :INPUT_FRAMES], card)
                scores["zero velocity, 17 keypoints"] = mpjpe(held[:, :, keypoints], truth[:, :, keypoints])
            for placed, by in (("constant velocity", None), ("root path", root_path))[:1 + (root_path is not None)]:
                answers = answers_in_mm(session, card, windows[:, :INPUT_FRAMES], full, horizon, by)
                scores[f"{full} in, {tree}, {placed}"] = mpjpe(answers, truth)
                if keypoints is not None:
                    from_keypoints = answers_in_mm(session, card, sent, "h36m17", horizon, by)
                    scores |= {f"{full} in, 17 keypoints, {placed}": mpjpe(answers[:, :, keypoints],
                                                                           truth[:, :, keypoints]),
                               f"h36m17 in (z up, m), {placed}": mpjpe(from_keypoints, truth[:, :, keypoints])}
            for name, per_frame in scores.items():
                rows.setdefault(name, []).append(per_frame)
        result[protocol] = {name: {str(ms): round(float(np.mean(per_action, axis=0)[i]), 2)
                                   for ms, i in frames_at.items()} for name, per_action in rows.items()}
    return result


def table(result: dict) -> str:
    lines = []
    for protocol, rows in result.items():
        times = list(next(iter(rows.values())))
        lines += [f"{protocol}: | " + " | ".join(f"{t} ms" for t in times) + " |"]
        lines += [f"  {name}: " + " / ".join(f"{v:.2f}" for v in values.values()) for name, values in rows.items()]
    return "\n".join(lines)


def main() -> None:
    parser = command_line("bench.layouts", __doc__)
    parser.add_argument("model", type=Path)
    parser.add_argument("--folder", default="S11", help="a subject folder with the global motion kept")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--root-path", type=Path, default=None,
                        help="a root-path model (.onnx) placing the answers, beside constant velocity")
    args = parser.parse_args()
    result = study(args.model, args.folder, args.threads, args.root_path)
    update_key(RESULTS / "layouts.json", f"{args.model.stem} {args.folder}", result)
    print(table(result))


if __name__ == "__main__":
    main()
