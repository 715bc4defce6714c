"""Which files make up each dataset split, and loading them as position sequences."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from model.data.expmap_text import (
    FRAME_STEP,
    read_rows,
    rows_to_angles,
    rows_to_positions,
    rows_to_upright_positions,
    rows_to_world_positions,
)
from model.skeleton import CMU, H36M, Skeleton

log = logging.getLogger(__name__)

H36M_ACTIONS = (
    "walking", "eating", "smoking", "discussion", "directions", "greeting", "phoning", "posing",
    "purchases", "sitting", "sittingdown", "takingphoto", "waiting", "walkingdog", "walkingtogether",
)
CMU_ACTIONS = (
    "basketball", "basketball_signal", "directing_traffic", "jumping", "running", "soccer",
    "walking", "washwindow",
)


@dataclass(frozen=True)
class DatasetSpec:
    """A dataset's skeleton, actions and standard splits (folders under its directory)."""

    name: str
    directory: str
    skeleton: Skeleton
    actions: tuple[str, ...]
    splits: dict[str, tuple[str, ...]]
    # Splits carved out of a folder: the highest-numbered file of each action is held out for
    # validation, so that model selection never looks at the test files.
    holdout_from: dict[str, str]
    subactions: tuple[int, ...] | None  # expected file numbers per action; None: whatever is there
    test_protocols: tuple[str, ...]  # the literature's windows for this dataset (model/windows.py)
    validation_protocol: str  # what model selection scores on the validation split


DATASETS: dict[str, DatasetSpec] = {
    "h36m": DatasetSpec(
        name="h36m", directory="h36m", skeleton=H36M, actions=H36M_ACTIONS,
        splits={"train": ("S1", "S6", "S7", "S8", "S9"), "val": ("S11",), "test": ("S5",)},
        holdout_from={},
        subactions=(1, 2),
        test_protocols=("srnn8", "256"),
        validation_protocol="256",
    ),
    "cmu": DatasetSpec(
        name="cmu", directory="cmu_mocap", skeleton=CMU, actions=CMU_ACTIONS,
        splits={"train": ("train",), "val": ("train",), "test": ("test",)},
        holdout_from={"train": "val"},
        subactions=None,
        test_protocols=("cmu",),
        # every window of the held-out files: the official rule's 8 per file would be too few to select on
        validation_protocol="all",
    ),
}


# world: positions with the global motion kept; upright: those with each frame's root and heading removed, tilt kept
Representation = Literal["positions", "expmap", "world", "upright"]
# 50 fps exp-map rows -> one 25 fps sampling of them, per representation
CONVERTERS = {"positions": rows_to_positions, "expmap": lambda rows, skeleton: rows_to_angles(rows),
              "world": rows_to_world_positions, "upright": rows_to_upright_positions}


@dataclass(frozen=True)
class Sequence:
    """One recording at 25 fps over the full tree: (frames, joints, 3) positions in mm, or for the angle
    representation (frames, 1 + joints, 3) exp-map rows (the root translation, then each joint's rotation)."""

    folder: str
    action: str
    subaction: int
    frames: np.ndarray
    phase: int = 0  # which 50 fps frame the 25 fps sampling starts at; 0 is the literature's (and the tests')


def get_dataset(name: str) -> DatasetSpec:
    try:
        return DATASETS[name]
    except KeyError:
        raise ValueError(f"unknown dataset {name!r}; known: {sorted(DATASETS)}") from None


def default_data_root() -> Path:
    """MGCN_DATA_ROOT, else the shared data folder beside the project root."""
    configured = os.environ.get("MGCN_DATA_ROOT")
    if configured:
        return Path(configured)
    return Path(__file__).resolve().parents[2].parent / "shared" / "data"


def _subaction_files(folder: Path, action: str, expected: tuple[int, ...] | None) -> dict[int, Path]:
    """Sub-action number -> file (.txt or .txt.gz); expected numbers that are absent are warned about."""
    found: dict[int, Path] = {}
    for path in sorted(folder.glob(f"{action}_*.txt*")):
        number = path.name[len(action) + 1:].split(".")[0]
        if number.isdigit() and path.name.endswith((".txt", ".txt.gz")):
            found.setdefault(int(number), path)
    for number in expected or ():
        if number not in found:
            log.warning("missing %s", folder / f"{action}_{number}.txt[.gz]")
    if not found:
        log.warning("no files for action %s in %s", action, folder)
    return {n: found[n] for n in sorted(found) if expected is None or n in expected}


def actions_without_files(spec: DatasetSpec, folders: tuple[str, ...] | list[str],
                          root: Path | None = None) -> list[str]:
    """The dataset's actions that have no file in any of these folders: a model trained on them never saw those
    motions (CMU's washwindow has no training file). Only file names are read."""
    present = {action for folder in _data_folders(spec, folders, root) for action in spec.actions
               if _subaction_files(_action_folder(spec, folder, action), action, None)}
    return [action for action in spec.actions if action not in present]


def _data_folders(spec: DatasetSpec, folders: tuple[str, ...] | list[str], root: Path | None) -> list[Path]:
    """Folder names (or paths of folders that exist) -> the folders under the data root."""
    root = Path(root) if root is not None else default_data_root()
    found = []
    for folder_name in folders:
        folder = Path(folder_name)
        if not folder.is_dir():
            folder = root / spec.directory / folder_name
        if not folder.is_dir():
            raise FileNotFoundError(f"no data folder {folder} (set MGCN_DATA_ROOT, or --data-root, to the folder "
                                    f"that holds {spec.directory}/)")
        found.append(folder)
    return found


def _action_folder(spec: DatasetSpec, folder: Path, action: str) -> Path:
    return folder / action if spec.name == "cmu" else folder


def load_sequences(
    spec: DatasetSpec,
    folders: tuple[str, ...] | list[str],
    root: Path | None = None,
    actions: tuple[str, ...] | list[str] | None = None,
    representation: Representation = "positions",
    phases: int = 1,
) -> list[Sequence]:
    """Every file of the given folders (subjects, or train/test) and actions; absent ones warned and skipped.

    A folder given as an existing path is used as it is, so any subject folder can be evaluated. `phases`
    2 adds each file's other 25 fps sampling (its odd 50 fps frames) as a sequence of its own: twice the
    distinct training windows from the same recordings. Evaluation uses phase 0 only, as the literature does.
    """
    if phases not in range(1, FRAME_STEP + 1):
        raise ValueError(f"phases must be 1 to {FRAME_STEP}, got {phases}")
    convert = CONVERTERS[representation]
    sequences = []
    for folder in _data_folders(spec, folders, root):
        for action in actions or spec.actions:
            for subaction, path in _subaction_files(_action_folder(spec, folder, action), action,
                                                    spec.subactions).items():
                rows = read_rows(path, spec.skeleton.values_per_frame)
                sequences += [Sequence(folder.name, action, subaction, convert(rows[phase:], spec.skeleton), phase)
                              for phase in range(phases)]
    return sequences


def load_split(spec: DatasetSpec, split: str, root: Path | None = None,
               actions: tuple[str, ...] | list[str] | None = None,
               representation: Representation = "positions", phases: int = 1) -> list[Sequence]:
    """A standard split ("train", "val", "test") of a dataset, with held-out files applied."""
    if split not in spec.splits:
        raise ValueError(f"unknown split {split!r}; known: {sorted(spec.splits)}")
    sequences = load_sequences(spec, spec.splits[split], root, actions, representation, phases)
    held_split = spec.holdout_from.get(split)
    if held_split is None and split not in spec.holdout_from.values():
        return sequences
    last = {}
    for sequence in sequences:
        last[sequence.action] = max(last.get(sequence.action, 0), sequence.subaction)
    is_held = [s.subaction == last[s.action] and s.subaction > 1 for s in sequences]
    keep_held = held_split is None  # asked for the held-out split itself
    return [s for s, held in zip(sequences, is_held) if held == keep_held]
