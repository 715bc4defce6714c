"""Online adaptive radii: the update rule by its behaviour on streams of known error, its bounded state, and
the service's streams and sessions (both stores, both encodings) reporting what they measured."""

from __future__ import annotations

import struct
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.core.online import MAX_LOG_SCALE, OnlineRadii
from tests.conftest import make_settings, metric_value, require_data

HORIZON, JOINTS = 10, 6
CHI3_90 = 2.5003  # the 0.9 quantile of the norm of a standard normal 3-vector
WARM_UP = 100


def stream_errors(sigma: float, poses: int = 3000, coverage: float = 0.9, adapt: bool = True,
                  seed: int = 0) -> tuple[np.ndarray, np.ndarray, OnlineRadii]:
    """Streams a still person whose predictions are off by normal noise of `sigma` per axis, with static radii
    calibrated for sigma 1 at 0.9; -> (coverage per future frame after the warm-up, mean radius sent, state)."""
    rng = np.random.default_rng(seed)
    truth = rng.normal(scale=0.1, size=(poses + HORIZON + 1, JOINTS, 3))
    online = OnlineRadii(coverage, HORIZON, JOINTS, adapt)
    static = np.full((HORIZON, JOINTS), CHI3_90)
    inside, sent_sum, counted = np.zeros(HORIZON), np.zeros(HORIZON), 0
    for count in range(1, poses + 1):
        online.observe(truth[count:count + 1], count)
        future = truth[count + 1:count + 1 + HORIZON]
        predicted = future + rng.normal(scale=sigma, size=future.shape)
        sent = online.issue(predicted, static, count)
        if count > WARM_UP:
            inside += (np.linalg.norm(future - predicted, axis=-1) <= sent).mean(axis=1)
            sent_sum += sent.mean(axis=1)
            counted += 1
    return inside / counted, sent_sum / counted, online


def test_a_stream_with_twice_the_calibrated_error_reaches_nominal_coverage():
    static_coverage, _, _ = stream_errors(2.0, poses=400, adapt=False)
    assert static_coverage.max() < 0.4  # the calibrated radii alone fail such a person badly
    for level in (0.9, 0.95):
        coverage, radius, online = stream_errors(2.0, coverage=level)
        np.testing.assert_allclose(coverage, level, atol=0.015)
        assert np.all(radius > 1.6 * CHI3_90)  # wider, as it must be
        np.testing.assert_allclose(online.observed(), level, atol=0.03)  # its own record, warm-up included


def test_a_stream_with_smaller_errors_gets_tighter_radii():
    coverage, radius, _ = stream_errors(0.5)
    np.testing.assert_allclose(coverage, 0.9, atol=0.015)
    assert np.all(radius < 0.7 * CHI3_90)


def test_adapt_off_sends_the_calibrated_radii_and_still_reports_coverage():
    coverage, radius, online = stream_errors(2.0, poses=300, adapt=False)
    np.testing.assert_allclose(radius, CHI3_90)
    np.testing.assert_allclose(online.observed(), coverage, atol=0.03)
    assert online.scored.tolist() == [299 - h for h in range(HORIZON)]  # the last prediction waits for its truth


def test_state_is_bounded_and_survives_its_bytes():
    online = OnlineRadii(0.9, HORIZON, JOINTS)
    size = len(online.to_bytes())
    wild = np.full((1, JOINTS, 3), 1e6)  # a person far outside every radius, for a long time
    for count in range(1, 2000):
        online.observe(wild, count)
        online.issue(np.zeros((HORIZON, JOINTS, 3)), np.ones((HORIZON, JOINTS)), count)
    assert len(online.to_bytes()) == size
    np.testing.assert_allclose(online.log_scale, MAX_LOG_SCALE)  # radii at most 10 times the calibrated ones
    copy = OnlineRadii.from_bytes(online.to_bytes(), 0.9, True)
    for name in ("log_scale", "scored", "covered", "due_for", "due_frames", "due_limit", "due_joints", "seen_at",
                 "poses"):
        np.testing.assert_array_equal(getattr(copy, name), getattr(online, name))
    with pytest.raises(ValueError, match="not an online radii state"):
        OnlineRadii.from_bytes(online.to_bytes()[:-4], 0.9, True)


def test_poses_that_arrive_before_their_prediction_are_scored_once():
    online = OnlineRadii(0.9, 3, 1)
    truth = np.zeros((1, 1, 3))
    online.observe(truth, 10)
    online.observe(truth, 11)  # a pose came while the prediction for the window ending at 10 was made
    online.issue(np.ones((3, 1, 3)), np.full((3, 1), 2.0), 10)  # frame 1 (pose 11) is inside: 1.73 < 2
    assert online.scored.tolist() == [1, 0, 0]
    online.observe(truth, 12)
    online.observe(truth, 13)
    assert online.scored.tolist() == [1, 1, 1] and online.covered.tolist() == [1.0, 1.0, 1.0]


def s11_walking(frames: int, tree: str = "model") -> np.ndarray:
    """The first `frames` 25 fps poses of S11's walking in mm, from the shared data: the 22 used joints
    ("model"), the 32-joint tree root-relative ("h36m32") or in the world frame ("world")."""
    from model.data import get_dataset, load_sequences

    require_data("h36m", "S11")
    spec = get_dataset("h36m")
    sequences = load_sequences(spec, ["S11"], actions=["walking"], representation="world" if tree == "world"
                               else "positions")
    sequence = next(s for s in sequences if s.subaction == 1)
    return sequence.frames[:frames, list(spec.skeleton.used_joints) if tree == "model" else slice(None)]


def recount(poses: np.ndarray, answers: list[tuple[int, np.ndarray, np.ndarray]], last: int) -> np.ndarray:
    """Observed coverage per future frame recomputed from the answers (count, frames, radius) and the truth
    up to pose `last` (1-based), independently of the service; joints of radius 0 are not predicted."""
    inside, scored = np.zeros(HORIZON), np.zeros(HORIZON)
    for count, frames, radius in answers:
        for h in range(min(HORIZON, last - count)):
            truth, predicted = poses[count + h], radius[h] > 0
            inside[h] += (np.linalg.norm(frames[h] - truth, axis=-1) <= radius[h])[predicted].mean()
            scored[h] += 1
    return inside / scored


@pytest.mark.slow
@pytest.mark.parametrize("tree", ["h36m32", "world"])
def test_full_tree_sessions_score_the_joints_they_predict(client, tree):
    poses = s11_walking(40, tree)
    options = {"layout": "h36m32", "frame": "world" if tree == "world" else "model"}
    session = client.post("/v1/sessions", json={"horizon": 10, "uncertainty": 0.9, **options}).json()["session_id"]
    answers, last = [], None
    for count in range(1, len(poses) + 1):
        last = client.post(f"/v1/sessions/{session}/poses", json={"poses": [poses[count - 1].tolist()]}).json()
        if last["prediction"] is not None:
            prediction = last["prediction"]
            answers.append((count, np.array(prediction["frames"]), np.array(prediction["radius"])))
    radius = answers[-1][2]
    assert (radius > 0).sum(axis=1).tolist() == [32 if tree == "world" else 28] * 10  # model frame: 4 are exact
    observed = np.array([np.nan if v is None else v for v in last["prediction"]["observed_coverage"]])
    np.testing.assert_allclose(observed, recount(poses, answers[:-1], len(poses)), atol=1e-4)


@pytest.mark.slow
@pytest.mark.parametrize("encoding", ["json", "f32"])
def test_a_stream_reports_the_coverage_of_the_radii_it_sent(client, encoding):
    poses = s11_walking(80)
    answers, reports = [], []
    with client.websocket_connect("/v1/stream") as ws:
        ws.send_json({"type": "hello", "horizon": 10, "uncertainty": 0.9, "encoding": encoding})
        ready = ws.receive_json()
        assert ready["adapt"] is True and ready["coverage_shape"] == [10]
        for seq, pose in enumerate(poses):
            if encoding == "json":
                ws.send_json({"type": "pose", "seq": seq, "joints": pose.tolist()})
            else:
                ws.send_bytes(struct.pack("<q", seq) + pose.astype("<f4").tobytes())
            if seq < 9:
                continue
            if encoding == "json":
                body = ws.receive_json()
                frames, radius = np.array(body["frames"]), np.array(body["radius"])
                observed = np.array([np.nan if v is None else v for v in body["observed_coverage"]])
                scored = np.array(body["scored"])
            else:
                message = ws.receive_bytes()
                values = np.frombuffer(message, "<f4", offset=12)
                frames, radius = values[:660].reshape(10, 22, 3), values[660:880].reshape(10, 22)
                observed = values[880:890]
                scored = np.frombuffer(message, "<u4", 10, 12 + 4 * 890)
            answers.append((seq + 1, frames, radius))
            reports.append((observed, scored))
    observed, scored = reports[-1]
    assert scored.tolist() == [70 - h for h in range(10)]  # predictions after poses 10..79, scored up to pose 80
    np.testing.assert_allclose(observed, recount(poses, answers[:-1], 80), atol=1e-4)
    static = client.post("/v1/predict", json={"poses": poses[-10:].tolist(), "horizon": 10, "uncertainty": 0.9})
    np.testing.assert_allclose(answers[-1][1], static.json()["frames"], atol=1e-3)  # the same window ...
    assert not np.allclose(answers[-1][2], static.json()["radius"], rtol=0.01)  # ... with corrected radii


@pytest.mark.slow
def test_sessions_in_both_stores_adapt_alike_and_a_new_session_starts_afresh(models_dir, redis_server):
    poses = s11_walking(60)

    def run(store: str, adapt: bool = True) -> list[dict]:
        app = create_app(make_settings(models_dir=models_dir, session_store=store))
        with TestClient(app) as client:
            created = client.post("/v1/sessions", json={"horizon": 10, "uncertainty": 0.9, "adapt": adapt}).json()
            path = f"/v1/sessions/{created['session_id']}"
            answers = [client.post(path + "/poses", json={"poses": poses[:12].tolist()}).json()["prediction"]]
            answers += [client.post(path + "/poses", json={"poses": [pose.tolist()]}).json()["prediction"]
                        for pose in poses[12:]]
            assert client.get(path).json()["adapt"] is adapt
            fresh = client.post("/v1/sessions", json={"horizon": 10, "uncertainty": 0.9}).json()["session_id"]
            first = client.post(f"/v1/sessions/{fresh}/poses", json={"poses": poses[:12].tolist()}).json()
            np.testing.assert_allclose(first["prediction"]["radius"], answers[0]["radius"])  # nothing carried over
            assert first["prediction"]["scored"] == [0] * 10
            metrics = client.get("/metrics").text
            assert metric_value(metrics, "mgcn_radii_scored_total", model=answers[0]["model"], ms="80") > 0
        return answers

    memory, shared = run("memory"), run(redis_server.url)
    for a, b in zip(memory, shared):
        np.testing.assert_allclose(a["radius"], b["radius"], rtol=1e-6)
        assert a["observed_coverage"] == b["observed_coverage"] and a["scored"] == b["scored"]
    assert memory[-1]["scored"] == [48 - h for h in range(10)]
    assert not np.allclose(memory[-1]["radius"], run("memory", adapt=False)[-1]["radius"])


def test_stateless_predictions_keep_the_static_radii(client):
    poses = np.random.default_rng(0).normal(scale=200, size=(10, 22, 3))
    body = {"poses": poses.tolist(), "horizon": 10, "uncertainty": 0.9}
    answer = client.post("/v1/predict", json=body).json()
    assert "observed_coverage" not in answer
    assert client.post("/v1/predict", json=body | {"adapt": False}).status_code == 422  # not a stateless option


def test_closed_streams_add_their_coverage_to_the_histogram(models_dir):
    poses = np.random.default_rng(1).normal(scale=200, size=(14, 22, 3))
    with TestClient(create_app(make_settings(models_dir=models_dir))) as client:
        before = metric_value(client.get("/metrics").text, "mgcn_stream_observed_coverage_count", ms="80")
        with client.websocket_connect("/v1/stream") as ws:
            ws.send_json({"type": "hello", "horizon": 10, "uncertainty": 0.9})
            ws.receive_json()
            for seq, pose in enumerate(poses):
                ws.send_json({"type": "pose", "seq": seq, "joints": pose.tolist()})
                if seq >= 9:
                    ws.receive_json()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:  # the server notices the close on its own loop
            after = metric_value(client.get("/metrics").text, "mgcn_stream_observed_coverage_count", ms="80")
            if after > before:
                break
            time.sleep(0.02)
    assert after == before + 1


def test_a_long_append_scores_the_predictions_its_first_poses_answer():
    online = OnlineRadii(0.9, 3, 1)
    online.observe(np.zeros((1, 1, 3)), 1)
    online.issue(np.zeros((3, 1, 3)), np.ones((3, 1)), 1)  # for poses 2, 3, 4
    online.observe(np.zeros((20, 1, 3)), 21)  # poses 2..21 in one append
    assert online.scored.tolist() == [1, 1, 1]
    np.testing.assert_array_equal(online.seen_at, [21, 19, 20])  # the newest three kept for what comes next
