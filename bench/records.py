"""Where benchmark results live: one canonical file per benchmark under bench/results/, named after it.

A trial benchmark appends a JSON line per trial and reads them all back for its table; a benchmark whose runs
come in kinds (the load benchmark's sweeps and soaks, the uncertainty study's models) keeps one JSON document
with a key per kind, so a run replaces only the last run of its own kind.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
PEERS = ROOT.parent / "shared" / "peers" / "simlpe"  # the peer's published graphs, beside the checkout


def append_row(path: Path, row: dict) -> dict:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as file:
        file.write(json.dumps(row) + "\n")
    return row


def read_rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def write_json(path: Path, result: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1) + "\n")


def update_key(path: Path, key: str, result: dict) -> None:
    """Sets `key` of the JSON document at `path` to `result`, keeping the other keys' runs."""
    document = json.loads(path.read_text()) if path.exists() else {}
    write_json(path, {**document, key: result})


def command_line(module: str, doc: str | None) -> argparse.ArgumentParser:
    """A benchmark's parser, named as it runs (`python -m MODULE`), its module docstring with the usage lines as
    its help."""
    return argparse.ArgumentParser(prog=f"python -m {module}", description=doc,
                                   formatter_class=argparse.RawDescriptionHelpFormatter)
