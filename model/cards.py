"""What an exported model's card says of its training, for the tools that read cards without torch."""

from __future__ import annotations

from collections.abc import Iterable

from model.data.sequences import DatasetSpec


def trained_folders(card: dict) -> list[str] | None:
    """The folders (subjects) the card's network trained on; None where an older card does not say."""
    return card.get("training", {}).get("data", {}).get("folders")


def validation_held_out(spec: DatasetSpec, trained: Iterable[str]) -> bool:
    """Whether networks that trained on these folders never saw the validation split (CMU's is files held out
    of its training folder; Human3.6M's is a subject, seen by an all-subject fit)."""
    return "val" in spec.holdout_from.values() or not set(spec.splits["val"]) & set(trained)
