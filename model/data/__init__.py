"""Motion capture datasets as sequences of joint positions (mm, 25 fps, global motion removed)."""

from model.data.sequences import (
    DATASETS,
    DatasetSpec,
    Sequence,
    actions_without_files,
    default_data_root,
    get_dataset,
    load_sequences,
    load_split,
)

__all__ = ["DATASETS", "DatasetSpec", "Sequence", "actions_without_files", "default_data_root", "get_dataset",
           "load_sequences", "load_split"]
