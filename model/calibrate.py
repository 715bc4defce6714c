"""mgcn-calibrate: (re)calibrate an exported model's uncertainty radii, in its card.

Without --held-out the radii come from the model's own validation split (as mgcn-export does). With it they
come from people the model never trained on, pooled: its validation split where it did not train on it, and for
each GROUP=PREDICTOR the windows of that group (a subject) predicted by a model of the same recipe that never
trained on it (leave-one-subject-out runs), so the radii hold across people rather than for one. With --carry
they are another model's: an all-subject fit leaves nobody out to calibrate on, so it takes the radii that the
same recipe's held-out runs calibrated for a new person.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from model.calibration import CALIBRATION_STRIDE, calibrate_predictors, calibrate_world
from model.cards import attach_card, validation_held_out
from model.data import default_data_root, get_dataset, load_sequences, load_split
from model.data.sequences import DatasetSpec, Representation, Sequence
from model.evaluate import load_predictor
from service.core.onnx_options import open_model
from service.core.root_path import RootPathModel


def group_sequences(spec: DatasetSpec, group: str, root: Path | None = None,
                    representation: Representation = "positions") -> list[Sequence]:
    """A group's recordings: "val" (the validation split), FOLDER:ACTION (CMU's test:walking) or FOLDER (S1)."""
    if group == "val":
        return load_split(spec, "val", root, representation=representation)
    folder, _, action = group.partition(":")
    return load_sequences(spec, [folder], root, actions=[action] if action else None, representation=representation)


def trained_on(spec: DatasetSpec, group: str, sequences: list[Sequence], trained: list[str]) -> bool:
    """Whether a model that trained on these folders saw the group; the validation split's files held out of
    the training folders (CMU) it never saw."""
    if group == "val":
        return not validation_held_out(spec, trained)
    return bool({s.folder for s in sequences} & set(trained))


def held_out_pair(text: str) -> tuple[str, Path]:
    group, _, predictor = text.partition("=")
    if not group or not predictor:
        raise argparse.ArgumentTypeError(f"{text!r} is not GROUP=PREDICTOR, e.g. S1=runs/loso-S1/best.pt")
    return group, Path(predictor)


def carried_calibration(card: dict, source: dict, source_name: str) -> dict:
    """`source`'s calibration for a model of the same recipe; refused unless it is of the same kind of forecast
    and its scores came from people their predictors never trained on (`predicted_by`, or a validation split
    that none of `source`'s networks trained on)."""
    same = ("dataset", "horizon", "representation", "input_frames")
    if any(card[key] != source[key] for key in same):
        raise ValueError(f"{source_name} is not the same kind of model: " + ", ".join(
            f"{key} {source[key]} against {card[key]}" for key in same if card[key] != source[key]))
    calibration = source.get("calibration")
    if not calibration:
        raise ValueError(f"{source_name} has no radii")
    spec = get_dataset(source["dataset"])
    networks = [source["training"], *(source.get("ensemble", [])), *([source["joined"]["first_frames"]]
                                                                    if "joined" in source else [])]
    trained = {folder for record in networks for folder in record["data"]["folders"]}
    if "predicted_by" not in calibration and not validation_held_out(spec, trained):
        raise ValueError(f"{source_name} trained on {' '.join(spec.splits['val'])}, where its radii were "
                         f"calibrated: they say nothing about a new person")
    weights = source["training"].get("weights", {})
    carried = {"model": source_name, "trained_on": source["training"]["data"]["folders"],
               "weights": weights.get("file"), "weights_sha256": weights.get("sha256")}
    itself = f"{source_name}.onnx ("  # the source's own file may be replaced by the model it calibrates now

    def relabelled(block: dict) -> dict:
        if "predicted_by" not in block:
            return block
        return block | {"predicted_by": {
            group: (f"{source_name}'s weights {carried['weights']} (sha256 {carried['weights_sha256']}) ("
                    + label.split(" (", 1)[1]) if itself in label else label
            for group, label in block["predicted_by"].items()}}
    calibration = relabelled(calibration)
    if "world" in calibration:
        calibration = calibration | {"world": relabelled(calibration["world"])}
    return calibration | {"carried_from": carried}


def radii_for(card: dict) -> str | None:
    """The sha256 of the weights a card's radii were calibrated for (a carried calibration's source weights)."""
    carried = card.get("calibration", {}).get("carried_from")
    return carried["weights_sha256"] if carried else card["training"].get("weights", {}).get("sha256")


def spliced_calibration(card: dict, first: dict, first_name: str) -> dict:
    """A joined forecast's radii (its card's) with its opening frames' taken from `first`, the network whose
    forecast those frames are (so its cross-person radii hold there exactly); refused unless `first` is that
    network and its radii were calibrated across people."""
    joined, calibration = card.get("joined"), card["calibration"]
    if joined is None:
        raise ValueError(f"{card['name']} is not a joined forecast: it has no opening frames of another network")
    opening, calibrated_for = joined["first_frames"].get("weights", {}).get("sha256"), radii_for(first)
    if opening is None or opening != calibrated_for:
        raise ValueError(f"{first_name}'s radii are not of the network that opens {card['name']} "
                         f"(weights {str(calibrated_for)[:12]} against {str(opening)[:12]})")
    source = first.get("calibration") or {}
    if "predicted_by" not in source:
        raise ValueError(f"{first_name}'s radii are not calibrated across people (no predicted_by)")
    if (source["coverages"], source["definition"]) != (calibration["coverages"], calibration["definition"]):
        raise ValueError(f"{first_name}'s radii have other levels or another scale")
    frames = first["horizon"]
    quantiles, strengths = list(calibration["quantiles"]), list(calibration["strengths"])
    for level, opening_quantiles in enumerate(source["quantiles"]):
        quantiles[level] = opening_quantiles + quantiles[level][frames:]
    strengths[:frames] = source["strengths"]
    return calibration | {"quantiles": quantiles, "strengths": strengths, "first_frames_from": {
        "model": first_name, "frames": frames, "calibrated_on": source["calibrated_on"],
        "predicted_by": source["predicted_by"]}}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="mgcn-calibrate", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", type=Path, help="an exported .onnx (its card is rewritten in place)")
    parser.add_argument("--held-out", type=held_out_pair, nargs="+", default=[], metavar="GROUP=PREDICTOR",
                        help="recordings (a subject S1, FOLDER:ACTION, or val) and a model (.onnx or .pt) of the "
                             "same recipe that never trained on them")
    parser.add_argument("--carry", type=Path, metavar="SOURCE.onnx",
                        help="take SOURCE's cross-person radii instead of calibrating (an all-subject fit)")
    parser.add_argument("--root-path", type=Path, metavar="ROOT.onnx",
                        help="a root-path model placing the world-frame forecasts (default: constant velocity)")
    parser.add_argument("--first-frames", type=Path, metavar="FIRST.onnx",
                        help="a joined forecast: its opening frames take FIRST's model-frame radii (FIRST is the "
                             "network that predicts them, calibrated across people); --held-out calibrates the rest")
    parser.add_argument("--world-only", action="store_true",
                        help="recalibrate the world-frame radii alone, keeping the model-frame ones")
    parser.add_argument("--data-root", type=Path, default=None)
    args = parser.parse_args(argv)
    if args.carry and (args.held_out or args.world_only or args.root_path or args.first_frames):
        parser.error("--carry takes another model's radii; --held-out, --first-frames, --world-only and "
                     "--root-path calibrate new ones: give one or the others")
    if args.first_frames and (args.world_only or not args.held_out):
        parser.error("--first-frames completes a --held-out calibration of the model frame")
    predict, about = load_predictor(args.model)
    if about["representation"] != "positions":
        raise SystemExit(f"{args.model}: radii are calibrated for joint positions; this is an "
                         f"{about['representation']} model")
    card = json.loads(args.model.with_suffix(".json").read_text())
    if args.carry:
        try:
            card["calibration"] = carried_calibration(card, json.loads(args.carry.with_suffix(".json").read_text()),
                                                      args.carry.stem)
        except ValueError as error:
            parser.error(str(error))
        attach_card(args.model, card)
        source = card["calibration"]["carried_from"]
        print(f"{args.model.name}: radii of {source['model']} (trained on {' '.join(source['trained_on'])})")
        return
    if args.world_only and not card.get("calibration"):
        parser.error(f"{args.model.name} has no radii to keep: calibrate it whole first")
    spec = get_dataset(about["dataset"])
    root = args.data_root or default_data_root()
    pairs = [(group, path) for group, path in args.held_out]
    own = load_split(spec, "val", root)
    if not trained_on(spec, "val", own, card["training"]["data"]["folders"]) and "val" not in dict(pairs):
        pairs.insert(0, ("val", args.model))
    parts, sources = [], {}
    for group, path in pairs:
        other, other_about = (predict, about) if path == args.model else load_predictor(path)
        if (other_about["dataset"], other_about["horizon"]) != (about["dataset"], about["horizon"]):
            parser.error(f"{path} predicts {other_about['dataset']} {other_about['horizon']} frames, not "
                         f"{about['dataset']} {about['horizon']}")
        folders = other_about["trained_on"]
        if folders is None:
            parser.error(f"{path}: its card does not say what it trained on (training.data.folders)")
        sequences = own if group == "val" else group_sequences(spec, group, root)  # the split is read once
        if trained_on(spec, group, sequences, folders):
            parser.error(f"{path} trained on {group}: its errors there say nothing about a new person")
        parts.append((other, sequences, group_sequences(spec, group, root, "world")))
        label = f"{','.join(sorted({s.folder for s in sequences}))} (validation split)" if group == "val" else group
        sources[label] = f"{path} (trained on {' '.join(folders)})"
    if not parts:
        parser.error(f"{args.model.name} trained on its validation split: name --held-out groups and models")
    described = None
    if args.held_out:
        described = (f"{spec.name} {', '.join(sources)}, each predicted by a model that never trained on it, "
                     f"a window every {CALIBRATION_STRIDE} frames")
    root_path = None if args.root_path is None else RootPathModel(args.root_path, *open_model(args.root_path))
    world = calibrate_world([(p, w) for p, _, w in parts], card, about["horizon"], root_path=root_path)
    if args.world_only:
        card["calibration"]["world"] = world | {"predicted_by": sources}
    else:
        card["calibration"] = calibrate_predictors([(p, s) for p, s, _ in parts], spec, about["horizon"],
                                                   described=described) | {"world": world}
        if args.held_out:
            card["calibration"]["predicted_by"] = sources
        if args.first_frames:
            try:
                card["calibration"] = spliced_calibration(card, json.loads(
                    args.first_frames.with_suffix(".json").read_text()), args.first_frames.stem)
            except ValueError as error:
                parser.error(str(error))
    attach_card(args.model, card)
    calibration = card["calibration"]
    if args.world_only:
        print(f"{args.model.name}: world-frame radii from {', '.join(sources)} ({world['windows']} windows), the "
              f"root placed by {world['root_path']}; model-frame radii kept")
        return
    print(f"{args.model.name}: calibrated on {calibration['calibrated_on']} ({calibration['windows']} windows), "
          f"levels {calibration['coverages']}, strengths per frame {calibration['strengths']}")


if __name__ == "__main__":
    main()
