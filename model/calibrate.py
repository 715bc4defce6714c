"""mgcn-calibrate: (re)calibrate an exported model's uncertainty radii on the validation split, in its card.

mgcn-export calibrates every model it writes; this command does it for a model exported before that, or
again on other data, with onnxruntime (no checkpoint needed).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from model.calibration import calibrate_predictor, calibrate_world
from model.data import default_data_root, get_dataset, load_split
from model.evaluate import load_predictor
from model.export import attach_card


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="mgcn-calibrate", description=__doc__.split("\n\n")[0])
    parser.add_argument("model", type=Path, help="an exported .onnx (its card is rewritten in place)")
    parser.add_argument("--data-root", type=Path, default=None)
    args = parser.parse_args(argv)
    predict, about = load_predictor(args.model)
    if about["representation"] != "positions":
        raise SystemExit(f"{args.model}: radii are calibrated for joint positions; this is an "
                         f"{about['representation']} model")
    card = json.loads(args.model.with_suffix(".json").read_text())
    spec = get_dataset(about["dataset"])
    root = args.data_root or default_data_root()
    card["calibration"] = calibrate_predictor(predict, spec, load_split(spec, "val", root), about["horizon"])
    card["calibration"]["world"] = calibrate_world(predict, card, load_split(spec, "val", root,
                                                                            representation="world"), about["horizon"])
    attach_card(args.model, card)
    calibration = card["calibration"]
    print(f"{args.model.name}: calibrated on {calibration['calibrated_on']} ({calibration['windows']} windows), "
          f"levels {calibration['coverages']}, strengths per frame {calibration['strengths']}")


if __name__ == "__main__":
    main()
