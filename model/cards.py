"""What an exported model's card says of its training, and writing a card into its model file, for the tools
that handle cards without torch."""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterable
from pathlib import Path

import onnx

from model.data.sequences import DatasetSpec, actions_without_files, get_dataset


def trained_folders(card: dict) -> list[str] | None:
    """The folders (subjects) the card's network trained on; None where an older card does not say."""
    return card.get("training", {}).get("data", {}).get("folders")


def note_untrained_actions(card: dict, root: Path | None = None) -> list[str]:
    """Writes into the card's training record the actions its training folders have no file of (motions the
    model never saw, so a user knows which of its accuracy numbers are of unseen motion); returns them. A weight
    average's record names its runs instead, and is left as it is."""
    data = card["training"].get("data")
    if data is None:
        return []
    data["actions_without_files"] = actions_without_files(get_dataset(card["dataset"]), data["folders"], root)
    return data["actions_without_files"]


def validation_held_out(spec: DatasetSpec, trained: Iterable[str]) -> bool:
    """Whether networks that trained on these folders never saw the validation split (CMU's is files held out
    of its training folder; Human3.6M's is a subject, seen by an all-subject fit)."""
    return "val" in spec.holdout_from.values() or not set(spec.splits["val"]) & set(trained)


def attach_card(path: Path, card: dict) -> None:
    """Stores the card in the file's metadata_props (the service reads only these) and beside it."""
    model = onnx.load(str(path))
    del model.metadata_props[:]
    entries = {"card": json.dumps(card), "name": card["name"], "horizon": str(card["horizon"]),
               "input_frames": str(card["input_frames"]), "fps": str(card["fps"]), "units": card["units"]}
    for key, value in entries.items():
        model.metadata_props.add(key=key, value=value)
    model.doc_string = (f"MGCN {card['preset']} on {card['dataset']}: 10 poses -> {card['horizon']} future poses "
                        f"({card['representation']}, {card['units']})")
    onnx.save(model, str(path))
    onnx.checker.check_model(str(path), full_check=True)
    path.with_suffix(".json").write_text(json.dumps(card, indent=1) + "\n")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m model.cards", description="Write into exported models' cards "
                                     "the actions their training folders have no file of (mgcn-export does this "
                                     "for every model it writes).")
    parser.add_argument("models", type=Path, nargs="+", help="exported .onnx files (cards rewritten in place)")
    parser.add_argument("--data-root", type=Path, default=None)
    args = parser.parse_args(argv)
    for path in args.models:
        card = json.loads(path.with_suffix(".json").read_text())
        untrained = note_untrained_actions(card, args.data_root)
        attach_card(path, card)
        said = f"no training file of {', '.join(untrained)}" if untrained else "a training file of every action"
        print(f"{path.name}: {said}")


if __name__ == "__main__":
    main()
