"""Do the radii hold for a person the model never saw? Each group of recordings (a subject; for CMU an action's
test files) predicted by a model that never trained on it; radii calibrated on the other groups and tested on
it, static and online.

    python -m bench.subject_radii --held-out S11=service/models/h36m-small-t10.onnx S1=runs/loso-S1/best.pt \
        S6=runs/loso-S6/best.pt S7=runs/loso-S7/best.pt S8=runs/loso-S8/best.pt S9=runs/loso-S9/best.pt
    python -m bench.subject_radii --json bench/results/subject_radii_cmu.json --held-out \
        val=service/models/cmu-small-t10.onnx test:basketball=service/models/cmu-small-t10.onnx ...

A group is a folder (S1), FOLDER:ACTION (test:walking), or "val" (the dataset's validation split). Per group
and level: the coverage (fraction of joints inside their radius) and mean radius (mm) per horizon of
- "<first> only": radii calibrated on the first group alone, as a card calibrated on its validation split has
  them (name that split first; for the first group itself: not shown, it is in-sample);
- "others": calibrated on every other group pooled (what mgcn-calibrate --held-out ships, less this group);
- "online": the "others" radii corrected by the service's OnlineRadii, each recording streamed pose by pose as
  a stream would send it, scored after the first --warm-up poses (100: 4 s) of each recording (with one group:
  its own radii corrected, as a card calibrated on that group serves them);
- "own": calibrated on this subject itself (in-sample): the mean radius a static calibration needs for this person,
  the sharpness to compare the others with;
- with --strengths S ...: "others, strength S", the "others" radii with the speed scale's strength fixed at S on
  every frame instead of fitted per frame (a stronger scale widens fast people's radii more than calm ones');
- with --worst-person: "others, worst-person strengths", each frame's strength (0 to 2) chosen for the worst of
  the other groups, each left out of the rest in turn, rather than for the narrowest pooled radii.
Static numbers use a window every 5 frames; online ones every window. Results: bench/results/subject_radii.json,
keyed by the first group's model (a run replaces its key's last run).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.records import RESULTS, command_line, update_key
from model.calibrate import group_sequences, held_out_pair
from model.calibration import (
    CALIBRATION_STRIDE,
    calibration_card,
    conformal_quantile,
    fit_width,
    joint_errors,
    speed_scale,
)
from model.data import get_dataset
from model.evaluate import load_predictor
from model.metrics import horizon_frames
from model.windows import INPUT_FRAMES
from service.core.online import OnlineRadii
from service.core.uncertainty import Calibration

LEVELS = (0.9, 0.95)
WARM_UP_POSES = 100  # 4 s
WORST_PERSON_STRENGTHS = tuple(0.25 * step for step in range(9))  # 0 to 2
TIE_POINTS = 0.005  # worst-group deviations this close are equal; the narrower radii win


class Subject:
    """Every window of every recording of one group, predicted by a model that never trained on it."""

    def __init__(self, name: str, predictor: Path, spec, horizon: int) -> None:
        predict, about = load_predictor(predictor)
        if about["horizon"] != horizon:
            raise SystemExit(f"{predictor} predicts {about['horizon']} frames, the others {horizon}")
        used = list(spec.skeleton.used_joints)
        self.name, self.predictor, self.recordings = name, str(predictor), []
        for sequence in group_sequences(spec, name):
            frames = sequence.frames[:, used].astype(np.float32)  # (poses, joints, 3) mm
            starts = range(len(frames) - INPUT_FRAMES - horizon + 1)
            observed = np.stack([frames[s:s + INPUT_FRAMES] for s in starts])
            predicted = predict(observed.reshape(len(observed), INPUT_FRAMES, -1)).reshape(len(observed), horizon,
                                                                                          -1, 3)
            truth = np.stack([frames[s + INPUT_FRAMES:s + INPUT_FRAMES + horizon] for s in starts])
            self.recordings.append((frames, observed, predicted, joint_errors(predicted, truth)))

    def calibration_windows(self) -> tuple[np.ndarray, np.ndarray]:
        """(errors, observed) of a window every CALIBRATION_STRIDE frames, the windows mgcn-calibrate takes."""
        return (np.concatenate([e[::CALIBRATION_STRIDE] for _, _, _, e in self.recordings]),
                np.concatenate([o[::CALIBRATION_STRIDE] for _, o, _, _ in self.recordings]))


def worst_group_deviation(scores: np.ndarray, groups: np.ndarray) -> float:
    """(windows, joints) scores of one future frame -> the largest |coverage - level| at LEVELS of any group
    whose radii were calibrated on the other groups alone."""
    worst = 0.0
    for group in np.unique(groups):
        inside, rest = scores[groups == group], scores[groups != group]
        for level in LEVELS:
            worst = max(worst, abs(float((inside <= conformal_quantile(rest, level)).mean()) - level))
    return worst


def worst_person_strengths(errors: np.ndarray, observed: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """(frames,) per future frame, the strength whose worst left-out group is nearest the levels; deviations
    within TIE_POINTS tie, and the smallest pooled mean radius at FIT_COVERAGE breaks the tie."""
    speed, chosen = speed_scale(observed), []
    scales = [speed ** strength for strength in WORST_PERSON_STRENGTHS]  # the same for every frame
    for frame in range(errors.shape[1]):
        deviations, widths = [], []
        for scale in scales:
            scores = errors[:, frame] / scale
            deviations.append(worst_group_deviation(scores, groups))
            widths.append(fit_width(scores, scale))
        tied = [i for i, deviation in enumerate(deviations) if deviation <= min(deviations) + TIE_POINTS]
        chosen.append(WORST_PERSON_STRENGTHS[min(tied, key=widths.__getitem__)])
    return np.array(chosen)


def static_row(calibration: Calibration, errors: np.ndarray, observed: np.ndarray, level: float,
               horizon: int) -> dict:
    radii = calibration.radii(observed.reshape(len(observed), INPUT_FRAMES, -1), level, horizon)
    return {"coverage": (errors <= radii).mean(axis=(0, 2)).tolist(), "radius_mm": radii.mean(axis=(0, 2)).tolist()}


def online_row(calibration: Calibration, subject: Subject, level: float, horizon: int, warm_up: int) -> dict | None:
    """Each recording streamed through OnlineRadii from its first pose; scored after `warm_up` poses (None where
    no recording is longer than that)."""
    inside, radius, scored, per_recording = np.zeros(horizon), np.zeros(horizon), np.zeros(horizon), []
    for frames, observed, predicted, _ in subject.recordings:
        static = calibration.radii(observed.reshape(len(observed), INPUT_FRAMES, -1), level, horizon)
        online = OnlineRadii(level, horizon, frames.shape[1])
        recording_inside, recording_scored = np.zeros(horizon), np.zeros(horizon)
        for count in range(1, len(frames) + 1):
            online.observe(frames[count - 1:count], count)
            window = count - INPUT_FRAMES
            if window < 0 or window >= len(predicted):
                continue
            sent = online.issue(predicted[window], static[window], count)
            if count > warm_up:
                truth = frames[count:count + horizon]
                covered = (np.linalg.norm(truth - predicted[window], axis=-1) <= sent).mean(axis=1)
                recording_inside += covered
                recording_scored += 1
                radius += sent.mean(axis=1)
        inside += recording_inside
        scored += recording_scored
        if recording_scored[-1]:
            per_recording.append((recording_inside / recording_scored).tolist())
    if not per_recording:
        return None
    spread = np.array(per_recording)
    return {"coverage": (inside / scored).tolist(), "radius_mm": (radius / scored).tolist(),
            "recording_min": spread.min(axis=0).tolist(), "recording_median": np.median(spread, axis=0).tolist(),
            "recordings": len(per_recording)}


def study(pairs: list[tuple[str, Path]], warm_up: int = WARM_UP_POSES, strengths: tuple[float, ...] = (),
          worst_person: bool = False) -> dict:
    about = load_predictor(pairs[0][1])[1]
    spec, horizon = get_dataset(about["dataset"]), about["horizon"]
    subjects = {name: Subject(name, path, spec, horizon)
                for name, path in tqdm(pairs, desc="predicting", unit="subject")}
    windows = {name: s.calibration_windows() for name, s in subjects.items()}

    def calibrated(names: list[str], strength: float | None = None, worst: bool = False) -> Calibration:
        errors = np.concatenate([windows[n][0] for n in names])
        observed = np.concatenate([windows[n][1] for n in names])
        fixed = None if strength is None else np.full(horizon, strength)
        if worst:
            groups = np.concatenate([np.full(len(windows[n][0]), i) for i, n in enumerate(names)])
            fixed = worst_person_strengths(errors, observed, groups)
        return Calibration.from_card(calibration_card(errors, observed, ",".join(names), fixed))

    first = pairs[0][0]
    first_only = calibrated([first])
    result = {"dataset": about["dataset"], "horizon": horizon, "frames": horizon_frames(horizon), "first": first,
              "warm_up_poses": warm_up,
              "predicted_by": {n: s.predictor for n, s in subjects.items()}, "levels": list(LEVELS),
              "strengths": list(strengths), "worst_person": worst_person, "subjects": {}}
    for name in tqdm(subjects, desc="subjects", unit="subject"):
        errors, observed = windows[name]
        own = calibrated([name])
        rest = [n for n in subjects if n != name]
        others = calibrated(rest) if rest else None
        fixed_strength = {f"others, strength {strength:g}": calibrated(rest, strength)
                          for strength in strengths} if rest else {}
        if worst_person and len(rest) >= 3:
            fixed_strength["others, worst-person strengths"] = calibrated(rest, worst=True)
        rows: dict = {}
        for level in LEVELS:
            rows[str(level)] = {
                "own": static_row(own, errors, observed, level, horizon),
                "online": online_row(others or own, subjects[name], level, horizon, warm_up),
            }
            if others is not None:
                rows[str(level)]["others"] = static_row(others, errors, observed, level, horizon)
                for kind, fixed in fixed_strength.items():
                    rows[str(level)][kind] = static_row(fixed, errors, observed, level, horizon)
            if name != first:
                rows[str(level)][f"{first} only"] = static_row(first_only, errors, observed, level, horizon)
        result["subjects"][name] = rows
    return result


def markdown(result: dict) -> str:
    frames = result["frames"]
    lines = [f"{result['dataset']}, {result['horizon']} frames; each cell: coverage, mean radius mm"]
    for level in result["levels"]:
        lines += ["", f"nominal {level}:", "| subject | radii | " + " | ".join(f"{ms} ms" for ms in frames) + " |",
                  "|---|---|" + "---|" * len(frames)]
        for name, rows in result["subjects"].items():
            fixed = [f"others, strength {strength:g}" for strength in result.get("strengths", [])]
            fixed += ["others, worst-person strengths"] if result.get("worst_person") else []
            for kind in (f"{result['first']} only", "others", *fixed, "online", "own"):
                row = rows[str(level)].get(kind)
                if row is None:
                    continue
                cells = [f"{row['coverage'][i]:.3f}, {row['radius_mm'][i]:.0f}" for i in frames.values()]
                lines.append(f"| {name} | {kind} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    parser = command_line("bench.subject_radii", __doc__)
    parser.add_argument("--held-out", type=held_out_pair, nargs="+", required=True, metavar="GROUP=PREDICTOR",
                        help="each group (a subject, FOLDER:ACTION or val) with a model (.onnx or .pt) that never "
                             "trained on it; the first is the baseline's calibration (its validation split)")
    parser.add_argument("--warm-up", type=int, default=WARM_UP_POSES, help="poses of each recording before the "
                        "online radii are scored (default %(default)s, 4 s)")
    parser.add_argument("--strengths", type=float, nargs="+", default=[], metavar="S",
                        help="also the others' radii with the scale's strength fixed at S on every frame")
    parser.add_argument("--worst-person", action="store_true",
                        help="also the others' radii with each frame's strength chosen for their worst person")
    parser.add_argument("--json", type=Path, default=RESULTS / "subject_radii.json")
    args = parser.parse_args()
    result = study(args.held_out, args.warm_up, tuple(args.strengths), args.worst_person)
    print(markdown(result))
    update_key(args.json, Path(args.held_out[0][1]).stem, result)


if __name__ == "__main__":
    main()
