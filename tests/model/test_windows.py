import json

import numpy as np
import pytest

from model.data import Sequence
from model.evaluate import load_peer
from model.evaluate import main as mgcn_eval
from model.windows import cmu_starts, protocol_windows, srnn_starts, training_windows
from tests.conftest import REFERENCE, require_data


def ramp_sequence(action: str, subaction: int, frames: int) -> Sequence:
    """Positions whose value is the frame index, so a window's content reveals where it starts."""
    positions = np.broadcast_to(np.arange(frames, dtype=np.float32)[:, None, None], (frames, 32, 3)).copy()
    return Sequence("S0", action, subaction, positions + 1000 * subaction)


def test_training_windows_cover_every_start_with_stride():
    windows = training_windows([30, 21], 20, stride=1)
    assert windows.tolist() == [[0, s] for s in range(11)] + [[1, 0], [1, 1]]
    assert training_windows([30, 21], 20, stride=5).tolist() == [[0, 0], [0, 5], [0, 10], [1, 0]]
    assert len(training_windows([19], 20)) == 0


def test_srnn_starts_follow_the_seeded_protocol():
    rng = np.random.RandomState(1234567890)
    expected = []
    for _ in range(4):
        first, second = rng.randint(16, 1000 - 150), rng.randint(16, 800 - 150)
        expected += [(1, first + 40), (2, second + 40)]
    assert srnn_starts(1000, 800, 4) == expected
    assert srnn_starts(1000, 800, 4) == srnn_starts(1000, 800, 4)


@pytest.mark.parametrize("protocol, count", [("srnn8", 8), ("256", 256)])
def test_protocol_windows_are_reproducible_and_alternate(protocol, count):
    sequences = [ramp_sequence("eating", 1, 1000), ramp_sequence("eating", 2, 800)]
    windows = protocol_windows(sequences, "eating", protocol, 35)
    assert windows.shape == (count, 35, 32, 3)
    starts = srnn_starts(1000, 800, count // 2)
    for window, (subaction, start) in zip(windows, starts):
        assert window[0, 0, 0] == 1000 * subaction + start
        assert window[-1, 0, 0] == 1000 * subaction + start + 34
    np.testing.assert_array_equal(windows, protocol_windows(sequences, "eating", protocol, 35))


def test_cmu_starts_follow_the_official_rule():
    # idx = RandomState(1234567890).randint(0, n - 75), 8 draws per file; observed frames start at idx + 40
    assert cmu_starts(180) == [i + 40 for i in (2, 102, 47, 12, 51, 33, 43, 60)]
    assert cmu_starts(82) == [i + 40 for i in (2, 6, 4, 3, 1, 3, 1, 4)]  # CMU running: its 82-frame test file
    assert cmu_starts(75) == []


def test_cmu_windows_are_the_same_for_both_horizons_and_every_file():
    sequences = [ramp_sequence("running", 1, 82), ramp_sequence("soccer", 1, 180), ramp_sequence("soccer", 2, 82)]
    running = protocol_windows(sequences, "running", "cmu", 20)
    assert running.shape == (8, 20, 32, 3)
    np.testing.assert_array_equal(running[:, 0, 0, 0], [1000 + s for s in cmu_starts(82)])
    long = protocol_windows(sequences, "running", "cmu", 35)
    np.testing.assert_array_equal(long[:, :20], running)  # 10- and 25-frame models see the same windows
    assert long[:, -1, 0, 0].max() <= 1000 + 81  # inside the file
    soccer = protocol_windows(sequences, "soccer", "cmu", 35)
    expected = [1000 + s for s in cmu_starts(180)] + [2000 + s for s in cmu_starts(82)]  # a fresh draw per file
    np.testing.assert_array_equal(soccer[:, 0, 0, 0], expected)
    led = protocol_windows(sequences, "soccer", "cmu", 35, lead=40)  # a 50-frame peer: the same future frames
    np.testing.assert_array_equal(led[:, 40:], soccer)


def test_all_protocol_and_missing_actions():
    sequences = [ramp_sequence("eating", 1, 40), ramp_sequence("eating", 2, 36)]
    assert len(protocol_windows(sequences, "eating", "all", 35)) == 6 + 2
    assert len(protocol_windows(sequences, "walking", "srnn8", 35)) == 0
    with pytest.raises(ValueError, match="unknown protocol"):
        protocol_windows(sequences, "eating", "random", 35)


def test_mgcn_eval_reproduces_the_reference_zero_velocity_on_s11(tmp_path):
    require_data("h36m", "S11")
    reference = json.loads((REFERENCE / "zero_velocity_S11.json").read_text())["protocols"]
    out = tmp_path / "zero_velocity.json"
    mgcn_eval(["--dataset", "h36m", "--folder", "S11", "--horizon", "25", "--protocols", "srnn8", "256",
               "--json", str(out)])
    results = json.loads(out.read_text())["results"]
    for protocol, actions in reference.items():
        for action, expected in actions.items():
            entry = results[protocol][action]
            assert entry["windows"] == expected["windows"]
            for ours, theirs in (("full", "mpjpe32"), ("used", "mpjpe22")):
                for ms, value in expected[theirs].items():
                    assert abs(entry["zero_velocity"][ours][ms] - value) < 0.01, (protocol, action, ms)


def test_windows_with_lead_end_on_the_same_future_frames():
    sequences = [ramp_sequence("eating", 1, 1000), ramp_sequence("eating", 2, 800)]
    plain = protocol_windows(sequences, "eating", "srnn8", 35)
    led = protocol_windows(sequences, "eating", "srnn8", 35, lead=40)
    assert led.shape == (8, 75, 32, 3)
    np.testing.assert_array_equal(led[:, 40:], plain)
    np.testing.assert_array_equal(led[:, 0, 0, 0], plain[:, 0, 0, 0] - 40)


@pytest.mark.slow
def test_mgcn_eval_scores_the_peer_on_the_same_future_frames_as_its_published_table(tmp_path):
    """siMLPe's ONNX, given 50 frames that end where ours begin predicting, reproduces its measured S11 table."""
    require_data("h36m", "S11")
    peer = REFERENCE.parents[1] / "peers" / "simlpe"
    if not (peer / "simlpe_rollout25.onnx").exists():
        pytest.skip(f"peer model not present in {peer}")
    out = tmp_path / "peer.json"
    mgcn_eval(["--peer", str(peer / "simlpe_rollout25.onnx"), "--folder", "S11", "--protocols", "srnn8", "256",
               "--json", str(out)])
    results = json.loads(out.read_text())["results"]
    for protocol in ("srnn8", "256"):
        published = json.loads((peer / f"S11_{protocol}.json").read_text())["rows"]
        for action, expected in published.items():
            for ms, value in expected["simlpe32"].items():
                assert abs(results[protocol][action]["model"]["full"][ms] - value) < 0.05, (protocol, action, ms)


def test_a_peer_shown_ten_real_frames_forecasts_from_those_alone():
    """--peer-history 10: the 40 earlier frames no longer reach the forecast, and the last 10 still do."""
    path = REFERENCE.parents[1] / "peers" / "simlpe" / "simlpe_rollout25.onnx"
    if not path.exists():
        pytest.skip(f"peer model not present in {path.parent}")
    moving = np.random.default_rng(0).normal(scale=20, size=(2, 50, 66)).cumsum(axis=1)
    earlier_changed = moving.copy()
    earlier_changed[:, :40] += 100.0
    last_changed = moving.copy()
    last_changed[:, 45:] += 100.0
    full, _ = load_peer(path)
    ten, about = load_peer(path, history=10)
    assert about["model"].endswith("(last 10 frames real)")
    np.testing.assert_array_equal(ten(earlier_changed), ten(moving))
    assert np.abs(full(earlier_changed) - full(moving)).max() > 1.0  # the full peer does use them
    assert np.abs(ten(last_changed) - ten(moving)).max() > 1.0
    with pytest.raises(ValueError, match="history of 0"):
        load_peer(path, history=0)


def test_mgcn_eval_scores_every_cmu_test_file_by_the_official_rule(tmp_path, capsys):
    require_data("cmu_mocap", "test")
    out = tmp_path / "zero_velocity.json"
    mgcn_eval(["--dataset", "cmu", "--folder", "test", "--horizon", "25", "--json", str(out)])
    results = json.loads(out.read_text())["results"]
    assert list(results) == ["cmu"]  # the dataset's own protocol by default
    assert results["cmu"]["running"]["windows"] == 8  # the 82-frame running file is kept
    assert all(results["cmu"][a]["windows"] == 8 for a in ("basketball", "jumping", "soccer", "walking", "washwindow"))
    assert results["cmu"]["basketball_signal"] == {"missing": True}
    printed = capsys.readouterr().out
    assert "38-joint" in printed and "25 used joints" in printed and "32-joint" not in printed
    assert "| directing_traffic | no file here |" in printed


@pytest.mark.slow
def test_mgcn_eval_reproduces_the_reference_zero_velocity_euler_mae_on_s11(tmp_path):
    require_data("h36m", "S11")
    reference = json.loads((REFERENCE / "zero_velocity_mae_S11.json").read_text())
    out = tmp_path / "mae.json"
    mgcn_eval(["--dataset", "h36m", "--folder", "S11", "--horizon", "25", "--representation", "expmap",
               "--protocols", "srnn8", "256", "--json", str(out)])
    results = json.loads(out.read_text())["results"]
    differences = {}
    for protocol in ("srnn8", "256"):
        for ms, value in reference[protocol]["average"].items():
            assert abs(results[protocol]["average"]["zero_velocity"]["mae"][ms] - value) < 0.001, (protocol, ms)
        for action, row in reference[protocol]["rows"].items():
            for ms, value in row.items():
                differences[protocol, action, ms] = abs(results[protocol][action]["zero_velocity"]["mae"][ms] - value)
    # 179 of the 180 per-action values agree to 1e-4; 256/sitting/320 ms differs by 0.011 (open in issue 14: a
    # window near gimbal lock), so per action the bound is 0.001 for all but that one
    assert sum(d >= 0.001 for d in differences.values()) <= 1 and max(differences.values()) < 0.02
