"""The rule a new default must pass (bench/test_time.py --against): better at every horizon of every protocol."""

from bench.test_time import not_better

DEFAULT = {"srnn8": {80: 9.82, 1000: 95.04}, "256": {80: 9.74, 1000: 95.05}}


def test_a_candidate_better_everywhere_passes():
    assert not_better({"srnn8": {80: 9.69, 1000: 94.11}, "256": {80: 9.63, 1000: 95.0}}, DEFAULT) == []


def test_one_horizon_level_or_worse_fails_and_is_named_with_its_margin():
    candidate = {"srnn8": {80: 9.69, 1000: 94.11}, "256": {80: 9.74, 1000: 95.07}}
    assert not_better(candidate, DEFAULT) == ["256 80 ms (+0.00)", "256 1000 ms (+0.02)"]


def test_a_shorter_model_misses_the_horizons_it_does_not_forecast():
    ten_frames = {"srnn8": {80: 8.0}, "256": {80: 8.0}}
    assert not_better(ten_frames, DEFAULT) == ["srnn8 1000 ms", "256 1000 ms"]
