"""A compact float16 cache of a dataset's training and validation positions, for a machine without the raw
data (a GPU machine): `mgcn-cache --dataset h36m --out /tmp/h36m.npz`, then `mgcn-train --data-cache ...`.

Derived from the data, so it is never committed (Human3.6M is for academic research only). float16 keeps
positions to about 0.5 mm at a metre, far below what a model's error is.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from model.data.sequences import DatasetSpec, Sequence, default_data_root, get_dataset, load_split

SPLITS = ("train", "val")


def write_cache(spec: DatasetSpec, path: Path, root: Path | None = None) -> int:
    """Every training and validation recording as float16 positions; returns the file's size in bytes."""
    arrays = {f"{split}|{s.folder}|{s.action}|{s.subaction}": s.frames.astype(np.float16)
              for split in SPLITS for s in load_split(spec, split, root)}
    arrays["dataset"] = np.array(spec.name)
    np.savez(path, **arrays)
    return Path(path).stat().st_size


def load_cached_split(path: Path, split: str, actions: tuple[str, ...] | list[str] | None = None) -> list[Sequence]:
    """The sequences of one split from a cache, as float32 (what load_split would give, to float16)."""
    with np.load(path) as cache:
        sequences = []
        for key in cache.files:
            if key == "dataset" or not key.startswith(f"{split}|"):
                continue
            _, folder, action, subaction = key.split("|")
            if actions is None or action in actions:
                sequences.append(Sequence(folder, action, int(subaction), cache[key].astype(np.float32)))
    return sequences


def cached_dataset(path: Path) -> str:
    with np.load(path) as cache:
        return str(cache["dataset"])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="mgcn-cache", description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataset", choices=["h36m", "cmu"], default="h36m")
    parser.add_argument("--data-root", type=Path, default=None)
    parser.add_argument("--out", type=Path, required=True, help="the .npz to write (outside the repository)")
    args = parser.parse_args(argv)
    size = write_cache(get_dataset(args.dataset), args.out, args.data_root or default_data_root())
    print(f"wrote {args.out} ({size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
