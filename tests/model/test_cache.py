"""The float16 cache for machines without the raw data: the same recordings, to float16, and a run from it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from model.data import get_dataset, load_split
from model.data.cache import cached_dataset, load_cached_split, write_cache
from model.train import main as mgcn_train


def test_the_cache_holds_every_split_recording_to_float16(synthetic_root, tmp_path):
    spec = get_dataset("h36m")
    path = tmp_path / "cache.npz"
    write_cache(spec, path, synthetic_root)
    assert cached_dataset(path) == "h36m"
    for split in ("train", "val"):
        raw = sorted(load_split(spec, split, synthetic_root, ["walking"]), key=lambda s: (s.folder, s.subaction))
        cached = sorted(load_cached_split(path, split, ["walking"]), key=lambda s: (s.folder, s.subaction))
        assert [(s.folder, s.subaction) for s in cached] == [(s.folder, s.subaction) for s in raw]
        for ours, theirs in zip(cached, raw):
            np.testing.assert_allclose(ours.frames, theirs.frames, rtol=1e-3, atol=0.5)


@pytest.mark.slow
def test_a_run_trains_from_the_cache_alone(synthetic_root, tmp_path):
    path = tmp_path / "cache.npz"
    write_cache(get_dataset("h36m"), path, synthetic_root)
    out = tmp_path / "run"
    mgcn_train(["--dataset", "h36m", "--horizon", "10", "--preset", "small", "--actions", "walking", "--epochs", "1",
                "--batch-size", "64", "--stride", "10", "--threads", "1", "--data-cache", str(path),
                "--data-root", str(tmp_path / "nothing-here"), "--out", str(out)])
    (record,) = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    best = torch.load(out / "best.pt", map_location="cpu", weights_only=False)
    assert np.isfinite(record["val_mpjpe_mm"]) and best["val_mpjpe_mm"] == record["val_mpjpe_mm"]
    assert best["args"]["data_cache"] == str(path)


def test_a_checkpoint_split_for_transfer_joins_back_to_the_same_network(tmp_path):
    import torch

    from model.checkpoint import join_checkpoint, load_checkpoint, split_checkpoint
    from model.mgcn import MGCN
    from model.presets import make_config

    config = make_config("small", horizon=10)
    network = MGCN(config)
    path = tmp_path / "best.pt"
    torch.save({"config": config.to_dict(), "dataset": "h36m", "model": network.state_dict(), "epoch": 3}, path)
    parts = split_checkpoint(path, tmp_path / "parts", part_bytes=200_000)
    assert len(parts) > 1 and all(p.stat().st_size <= 200_000 for p in parts)
    joined, state = load_checkpoint(join_checkpoint(list(reversed(parts)), tmp_path / "joined.pt"))
    assert state["epoch"] == 3
    for name, value in network.state_dict().items():
        torch.testing.assert_close(joined.state_dict()[name], value, rtol=1e-3, atol=1e-3)
