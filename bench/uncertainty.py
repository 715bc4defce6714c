"""Which scale makes conformal radii sharp and still calibrated: calibrate on S11 sub-action 1, test on
sub-action 2 and the reverse, for each scale tried; then calibrate on S11 and test on a training subject.

    python -m bench.uncertainty service/models/h36m-small-t10.onnx
    python -m bench.uncertainty service/models/h36m-small-t25.onnx

Coverage is the fraction of (window, joint) pairs whose true position lies within the radius, per horizon;
width is the mean radius (mm). Windows start every --stride frames of every S11 recording. Results go to
bench/results/uncertainty.json, keyed by model: a run replaces its model's entry and keeps the others.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.records import RESULTS, command_line, update_key
from model.calibration import (
    COVERAGES,
    adaptive_quantiles,
    calibrate,
    coverage_and_width,
    errors_and_observed,
    fit_strengths,
    make_scale,
    speed_scale,
    windows_of,
    world_errors_and_scales,
)
from model.data import get_dataset, load_sequences
from model.evaluate import load_predictor
from model.metrics import horizon_frames

SCALES = ([("fixed", 0.0)] + [(kind, floor) for kind in ("speed2", "speed5", "speed9") for floor in (1.0, 3.0, 6.0)]
          + [("speed5", 12.0), ("sqrt5", 1.0), ("sqrt5", 4.0), ("body5", 1.0), ("body5", 3.0)])
REPORTED = (0.9, 0.95)


def study(model: Path, stride: int, other_subject: str) -> dict:
    predict, about = load_predictor(model)
    horizon, spec = about["horizon"], get_dataset(about["dataset"])
    used = list(spec.skeleton.used_joints)
    halves = {sub: errors_and_observed(predict, w, horizon)
              for sub, w in windows_of(load_sequences(spec, ["S11"]), horizon, stride, used).items()}
    other = np.concatenate(list(windows_of(load_sequences(spec, [other_subject]), horizon, stride, used).values()))
    other_errors, other_observed = errors_and_observed(predict, other, horizon)
    rows = [fitted_row(halves, other_errors, other_observed)]
    for kind, floor in tqdm(SCALES, desc="scales", unit="scale"):
        scale = make_scale(kind, floor)
        coverage, width = [], []
        for calibrate_on, test_on in ((1, 2), (2, 1)):
            errors, observed = halves[calibrate_on]
            quantiles = calibrate(errors, scale(observed))
            test_errors, test_observed = halves[test_on]
            c, w = coverage_and_width(test_errors, scale(test_observed), quantiles)
            coverage.append(c)
            width.append(w)
        all_errors = np.concatenate([halves[1][0], halves[2][0]])
        all_observed = np.concatenate([halves[1][1], halves[2][1]])
        quantiles = calibrate(all_errors, scale(all_observed))
        cross, _ = coverage_and_width(other_errors, scale(other_observed), quantiles)
        rows.append({"scale": kind, "floor_mm": floor, "coverage_1_to_2": coverage[0].tolist(),
                     "coverage_2_to_1": coverage[1].tolist(), "width_mm": np.mean(width, axis=0).tolist(),
                     "cross_subject_coverage": cross.tolist()})
    card = json.loads(model.with_suffix(".json").read_text())
    world = world_errors_and_scales(predict, card, load_sequences(spec, ["S11"], representation="world"), horizon,
                                    stride)
    return {"model": about["model"], "horizon": horizon, "stride": stride, "other_subject": other_subject,
            "world": world_row(world),
            "windows": {str(s): len(h[0]) for s, h in halves.items()}, "coverages": list(COVERAGES),
            "frames": horizon_frames(horizon), "rows": rows}


def fitted_row(halves: dict, other_errors: np.ndarray, other_observed: np.ndarray) -> dict:
    """What export ships: (speed5 + 4) ** strength, the strength fitted per frame on the calibration half."""
    coverage, width, strengths = [], [], []
    for calibrate_on, test_on in ((1, 2), (2, 1)):
        errors, observed = halves[calibrate_on]
        speed = speed_scale(observed)
        fitted = fit_strengths(errors, speed)
        quantiles = adaptive_quantiles(errors, speed, fitted)
        test_errors, test_observed = halves[test_on]
        test_scale = speed_scale(test_observed)[:, None, :] ** fitted[None, :, None]  # (windows, frames, joints)
        radii = quantiles[:, None] * test_scale[None]
        coverage.append((test_errors[None] <= radii).mean(axis=(1, 3)))
        width.append(radii.mean(axis=(1, 3)))
        strengths.append(fitted.tolist())
    errors = np.concatenate([halves[1][0], halves[2][0]])
    speed = speed_scale(np.concatenate([halves[1][1], halves[2][1]]))
    fitted = fit_strengths(errors, speed)
    radii = adaptive_quantiles(errors, speed, fitted)[:, None] * (
        speed_scale(other_observed)[:, None, :] ** fitted[None, :, None])[None]
    return {"scale": "fitted (shipped)", "floor_mm": 4.0, "coverage_1_to_2": coverage[0].tolist(),
            "coverage_2_to_1": coverage[1].tolist(), "width_mm": np.mean(width, axis=0).tolist(),
            "cross_subject_coverage": (other_errors[None] <= radii).mean(axis=(1, 3)).tolist(),
            "strengths": strengths}


def world_row(world: dict) -> dict:
    """The shipped world-frame radii (full tree, root extrapolation included), sub-action 1 <-> 2."""
    coverage, width = [], []
    for calibrate_on, test_on in ((1, 2), (2, 1)):
        errors, scale = world[calibrate_on]
        fitted = fit_strengths(errors, scale)
        test_errors, test_scale = world[test_on]
        radii = adaptive_quantiles(errors, scale, fitted)[:, None] * (
            test_scale[:, None, :] ** fitted[None, :, None])[None]
        coverage.append((test_errors[None] <= radii).mean(axis=(1, 3)))
        width.append(radii.mean(axis=(1, 3)))
    return {"scale": "world frame, fitted (shipped)", "coverage_1_to_2": coverage[0].tolist(),
            "coverage_2_to_1": coverage[1].tolist(), "width_mm": np.mean(width, axis=0).tolist()}


def markdown(result: dict) -> str:
    frames = result["frames"]
    lines = [(f"**{result['model']}**: calibrated on S11 sub-action 1, tested on 2, and the reverse (windows "
              f"{result['windows']}); then calibrated on S11, tested on {result['other_subject']}. Per horizon: "
              f"coverage 1->2 / 2->1, mean radius mm\n")]
    for level in REPORTED:
        index = result["coverages"].index(level)
        lines += [f"\nnominal {level}:\n", "| scale | floor mm/frame | " +
                  " | ".join(f"{ms} ms" for ms in frames) + f" | S11 -> {result['other_subject']}, mean |",
                  "|---|---|" + "---|" * (len(frames) + 1)]
        for row in result["rows"]:
            cells = [f"{row['coverage_1_to_2'][index][i]:.3f} / {row['coverage_2_to_1'][index][i]:.3f}, "
                     f"{row['width_mm'][index][i]:.0f}" for i in frames.values()]
            cross = float(np.mean([row["cross_subject_coverage"][index][i] for i in frames.values()]))
            lines.append(f"| {row['scale']} | {row['floor_mm']:g} | " + " | ".join(cells) + f" | {cross:.3f} |")
        world = result["world"]
        cells = [f"{world['coverage_1_to_2'][index][i]:.3f} / {world['coverage_2_to_1'][index][i]:.3f}, "
                 f"{world['width_mm'][index][i]:.0f}" for i in frames.values()]
        lines.append(f"| {world['scale']}, 32 joints | 4 | " + " | ".join(cells) + " | |")
    return "\n".join(lines)


def main() -> None:
    parser = command_line("bench.uncertainty", __doc__)
    parser.add_argument("model", type=Path, help="an exported .onnx (or a checkpoint)")
    parser.add_argument("--stride", type=int, default=5)
    parser.add_argument("--other-subject", default="S1", help="a training subject, for the cross-subject check")
    parser.add_argument("--json", type=Path, default=RESULTS / "uncertainty.json",
                        help="the results document, keyed by model (default: %(default)s)")
    args = parser.parse_args()
    result = study(args.model, args.stride, args.other_subject)
    print(markdown(result))
    update_key(args.json, result["model"], result)


if __name__ == "__main__":
    main()
