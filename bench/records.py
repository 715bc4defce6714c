"""Benchmark results kept as JSON lines: one row appended per trial, all rows read back for the table."""

from __future__ import annotations

import json
from pathlib import Path


def append_row(path: Path, row: dict) -> dict:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a") as file:
        file.write(json.dumps(row) + "\n")
    return row


def read_rows(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []
