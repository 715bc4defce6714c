"""Test-time variants of trained models on the windows a new default is judged on: mirror averaging and
ensembles, scored like the README's tables.

    python bench/test_time.py service/models/h36m-small-t25.onnx checkpoints/h36m-small-t25/best.pt:mirror \
        service/models/h36m-small-t10.onnx+checkpoints/h36m-small-t10/best.pt

Each argument is one variant: models joined by '+' are an ensemble (each future frame the mean of the models
that forecast it, over the longest model's horizon), and a ':mirror' suffix averages the variant's forecast
with its mirrored forecast of the mirrored poses (what `mgcn-export --mirror-average` builds into one graph).
Models may be .onnx files or checkpoints. srnn8 and 256 windows, 32-joint MPJPE in mm. A variant of k models
costs k forward passes, twice that mirrored: its batch-1 time is about that multiple of one model's
(`bench/predictor.py`).

`--dataset cmu` scores CMU models on both of the sets a CMU default is judged on: the official windows of the
test files (38-joint, as `bench/cmu_table.py` averages them) and every window of the held-out training files
(the validation split).

`--against VARIANT` also scores that variant (the shipped default, say) and says, for each of the others,
whether it is better at every horizon of every window set, the rule a new default must pass, and where not.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.data import default_data_root, get_dataset, load_split  # noqa: E402
from model.evaluate import ensemble_predictor  # noqa: E402
from model.evaluation import Predictor, evaluate  # noqa: E402
from model.metrics import HORIZONS_MS  # noqa: E402
from model.mirror import Mirror  # noqa: E402

MIRRORED = ":mirror"
# what a new default must beat the old one on, per dataset: (label, split, protocol)
JUDGED_ON = {
    "h36m": (("srnn8", "val", "srnn8"), ("256", "val", "256")),  # S11, the literature's two window sets
    "cmu": (("test", "test", "cmu"), ("held-out", "val", "all")),
}


def variant(text: str, mirror: Mirror) -> tuple[Predictor, int]:
    """'a.onnx+b.pt[:mirror]' -> (predict, horizon): the members' mean forecast, mirror-averaged if asked."""
    mean, horizon = ensemble_predictor([Path(p) for p in text.removesuffix(MIRRORED).split("+")])
    if not text.endswith(MIRRORED):
        return mean, horizon

    def flip(x: np.ndarray) -> np.ndarray:
        return mirror(torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))).numpy()
    return (lambda observed: 0.5 * (mean(observed) + flip(mean(flip(observed))))), horizon


Scores = dict[str, dict[int, float]]  # window set -> horizon (ms) -> mean MPJPE (mm)


def not_better(candidate: Scores, reference: Scores) -> list[str]:
    """The horizons of the reference's window sets where the candidate is not strictly better: empty when it
    passes the every-horizon rule. A horizon the candidate does not forecast counts as not better."""
    misses = []
    for windows, horizons in reference.items():
        for ms, value in horizons.items():
            score = candidate.get(windows, {}).get(ms)
            if score is None or score >= value:
                misses.append(f"{windows} {ms} ms" + ("" if score is None else f" ({score - value:+.2f})"))
    return misses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("variants", nargs="+")
    parser.add_argument("--dataset", choices=sorted(JUDGED_ON), default="h36m")
    parser.add_argument("--against", help="a variant to hold the others to the every-horizon rule against")
    args = parser.parse_args()
    spec = get_dataset(args.dataset)
    splits = {split: load_split(spec, split, default_data_root()) for _, split, _ in JUDGED_ON[args.dataset]}
    judged_on = [(label, splits[split], protocol) for label, split, protocol in JUDGED_ON[args.dataset]]
    mirror = Mirror(spec.skeleton)
    print("| variant | windows | " + " | ".join(f"{ms} ms" for ms in HORIZONS_MS) + " |\n|---|---|"
          + "---|" * len(HORIZONS_MS))
    scored: dict[str, Scores] = {}
    for text in dict.fromkeys(args.variants + ([args.against] if args.against else [])):
        predict, horizon = variant(text, mirror)
        scored[text] = {label: evaluate(predict, spec, sequences, horizon, (protocol,))[protocol]["average"]
                        ["model"]["full"] for label, sequences, protocol in judged_on}
        for label, average in scored[text].items():
            cells = [f"{average[ms]:.2f}" if ms in average else "–" for ms in HORIZONS_MS]
            print(f"| {text} | {label} | " + " | ".join(cells) + " |", flush=True)
    if args.against:
        for text in (name for name in scored if name != args.against):
            misses = not_better(scored[text], scored[args.against])
            print(f"{text} against {args.against}: "
                  + ("better at every horizon" if not misses else "not better at " + ", ".join(misses)))


if __name__ == "__main__":
    main()
