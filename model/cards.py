"""What an exported model's card says of its training, for the tools that read cards without torch."""

from __future__ import annotations


def trained_folders(card: dict) -> list[str] | None:
    """The folders (subjects) the card's network trained on; None where an older card does not say."""
    return card.get("training", {}).get("data", {}).get("folders")
