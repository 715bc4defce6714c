"""The Python client against the real service on loopback."""

from __future__ import annotations

import asyncio
import json
import time

import numpy as np
import pytest

from mgcn_client import AsyncMotionClient, InvalidRequest, MotionClient, NotFound, StreamClosed, Unauthorized
from mgcn_client.replay import default_model
from mgcn_client.replay import main as replay
from model.data import get_dataset, load_sequences
from service.app import WEB_DIR
from service.core.frames import Z_UP_TO_Y_UP
from tests.conftest import free_port, require_data, walking_poses

CLIP = np.array(json.loads((WEB_DIR / "clip_cmu_walking.json").read_text())["frames"], dtype=np.float32)


def assert_answers_in_order(predictions, due: range, shape: tuple[int, ...]) -> None:
    """Answers of windows that were due, in order, none twice, the last due one among them, each of the shape
    asked and finite. Which windows in between are answered depends on the machine's speed, not checked."""
    seqs = [p.seq for p in predictions]
    assert seqs and seqs == sorted(set(seqs)) and set(seqs) <= set(due), seqs
    assert seqs[-1] == due[-1], seqs
    assert all(p.frames.shape == shape and np.isfinite(p.frames).all() for p in predictions)


@pytest.mark.slow
def test_sync_client_end_to_end(start_server):
    _, base, _ = start_server()
    window = walking_poses()
    with MotionClient(base) as client:
        assert {m["name"] for m in client.models()} >= {"h36m-small-t10", "h36m-small-t25"}
        future = client.predict(window, horizon=25)
        assert future.shape == (25, 22, 3)
        batch = client.predict_batch(np.stack([window, window + 5]), horizon=10)
        assert batch.shape == (2, 10, 22, 3)
        with client.session(horizon=10) as session:
            assert session.push(window[:9]) is None
            np.testing.assert_allclose(session.push(window[9]), batch[0], atol=1e-3)
        with pytest.raises(InvalidRequest) as error:
            client.predict(window[:5])
        assert error.value.code == "invalid_request" and error.value.status == 422
        with pytest.raises(NotFound):
            client.predict(window, model="nope")
        paced = list(client.stream(CLIP[:30], horizon=25, model="cmu-small-t25", encoding="f32", fps=50))
        as_fast_as_possible = list(client.stream(CLIP[:30], horizon=25, model="cmu-small-t25", encoding="json"))
    # paced or not, the server answers due windows in order and skips to the newest one instead of queueing
    # (how many it skips depends on the machine's speed): the last pose is always answered, the same either way
    for streamed in (paced, as_fast_as_possible):
        assert_answers_in_order(streamed, due=range(9, 30), shape=(25, 25, 3))
    np.testing.assert_allclose(as_fast_as_possible[-1].frames, paced[-1].frames, atol=1e-3)


def test_waiting_for_a_service_that_is_up_or_gone(start_server):
    _, base, _ = start_server()
    with MotionClient(base) as client:
        assert 0 <= client.wait_ready(5) < 1  # up: the first answer is 200
    with MotionClient(f"http://127.0.0.1:{free_port()}") as client:  # nothing listens there
        started = time.monotonic()
        with pytest.raises(TimeoutError, match="not ready after"):
            client.wait_ready(30, still_starting=lambda: time.monotonic() - started < 0.3)
        assert time.monotonic() - started < 5  # gave up when the server was no longer starting, not at 30 s


def test_the_client_takes_angle_models_and_their_positions(start_server, angle_models_dir):
    _, base, _ = start_server(angle_models_dir)
    angles = np.random.default_rng(0).normal(scale=0.3, size=(10, 20, 3))
    with MotionClient(base, output="both") as client:
        models = {m["name"]: m["representation"] for m in client.models()}
        assert models == {"h36m-fresh-expmap-t10": "expmap", "h36m-small-t10": "positions"}
        frames, positions = client.predict(angles, model="h36m-fresh-expmap-t10")
        (streamed,) = list(client.stream(angles, model="h36m-fresh-expmap-t10", encoding="f32"))
    with MotionClient(base, output="positions", units="m") as client:
        metres = client.predict(angles, model="h36m-fresh-expmap-t10")
    assert frames.shape == (10, 20, 3) and positions.shape == (10, 32, 3)
    np.testing.assert_allclose(streamed.frames, frames, atol=1e-5)
    np.testing.assert_allclose(streamed.positions, positions, atol=1e-2)
    np.testing.assert_allclose(metres * 1000, positions, atol=1e-2)


@pytest.mark.slow
def test_async_client(start_server):
    _, base, _ = start_server()

    async def run():
        async with AsyncMotionClient(base) as client:
            future = await client.predict(walking_poses(), horizon=10)
            session = await client.session(horizon=10)
            assert await session.push(walking_poses()[:9]) is None
            await session.close()
            streamed = [p async for p in client.stream(CLIP[:15], horizon=10, model="cmu-small-t25", fps=50)]
            return future, streamed

    future, streamed = asyncio.run(run())
    assert future.shape == (10, 22, 3)
    assert_answers_in_order(streamed, due=range(9, 15), shape=(10, 25, 3))


def test_api_key_and_typed_errors(start_server):
    _, base, _ = start_server(MGCN_API_KEY="k3y")
    with MotionClient(base) as anonymous:
        with pytest.raises(Unauthorized):
            anonymous.models()
        with pytest.raises((Unauthorized, StreamClosed)):
            list(anonymous.stream(CLIP[:12], horizon=10, model="cmu-small-t25"))
    with MotionClient(base, api_key="k3y") as client:
        assert client.models()
        assert_answers_in_order(list(client.stream(CLIP[:12], horizon=10, model="cmu-small-t25", fps=50)),
                                due=range(9, 12), shape=(10, 25, 3))


@pytest.mark.slow
def test_stream_resumes_after_the_server_restarts(start_server, tmp_path):
    """A stream dropped by a restart reconnects and carries on with a full window at once."""
    process, base, port = start_server()
    poses = list(CLIP[:40])

    def poses_with_a_restart():
        for seq, pose in enumerate(poses):
            if seq == 20:
                process.terminate()
                process.wait(timeout=15)
                restarted.append(start_server_on(port))
            yield pose

    restarted: list = []

    def start_server_on(fixed_port):
        import os
        import subprocess
        import sys

        from service.settings import BUNDLED_MODELS
        new = subprocess.Popen([sys.executable, "-m", "service.process.cli", "--port", str(fixed_port), "--models",
                                str(BUNDLED_MODELS)], env={**os.environ, "MGCN_THREADS": "1"},
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        with MotionClient(base) as client:
            client.wait_ready(30, poll_s=0.1)
        return new

    try:
        with MotionClient(base) as client:
            seqs = [p.seq for p in client.stream(poses_with_a_restart(), horizon=10, model="cmu-small-t25",
                                                 fps=50, reconnect=5)]
    finally:
        for new in restarted:
            new.terminate()
            new.wait(timeout=15)
    assert restarted and seqs[-1] == 39 and seqs == sorted(seqs)
    after = [s for s in seqs if s >= 20]
    # the resent window is full at once: the first answer after the restart needs no 10 new poses
    assert after and after[0] <= 22


@pytest.mark.slow
def test_replay_scores_a_recording(start_server, tmp_path, capsys):
    _, base, _ = start_server()
    recording = tmp_path / "walking.npy"
    np.save(recording, CLIP)
    replay([str(recording), "--url", base, "--model", "cmu-small-t25", "--horizon", "25", "--speed", "3"])
    out = capsys.readouterr().out
    answered, expected = map(int, out.split(" predictions")[0].split(", ")[-1].split("/"))
    # at 3x real time a busy machine answers only the newest of the windows that came in meanwhile: it says so
    assert expected == 171 and 0 < answered <= expected and "| MPJPE mm |" in out and "p99" in out
    assert answered == expected or f"scored the {answered} windows the server answered of 171" in out
    mpjpe = [float(v) for v in out.split("| MPJPE mm |")[1].split("\n")[0].strip(" |").split("|")]
    assert len(mpjpe) == 6 and all(0 < v < 300 for v in mpjpe) and mpjpe == sorted(mpjpe[:4]) + mpjpe[4:]


@pytest.mark.slow
def test_streams_end_once_the_last_due_prediction_is_in(start_server):
    _, base, _ = start_server()

    drain_s = 120.0  # a stream that waited for pose 21's answer would take this long; one that did not, seconds

    async def async_stream() -> list[int]:
        async with AsyncMotionClient(base) as client:
            return [p.seq async for p in client.stream(CLIP[:22], horizon=10, model="cmu-small-t25", every=5,
                                                       drain_s=drain_s)]

    with MotionClient(base) as client:
        started = time.perf_counter()
        seqs = [p.seq for p in client.stream(CLIP[:22], horizon=10, model="cmu-small-t25", every=5,
                                             drain_s=drain_s)]
        took = time.perf_counter() - started
    assert seqs[-1] == 19 and took < drain_s / 2  # poses 9, 14 and 19 are due; pose 21 is not: no drain wait
    started = time.perf_counter()
    assert asyncio.run(async_stream())[-1] == 19 and time.perf_counter() - started < drain_s / 2


def test_replay_chooses_the_services_default_position_model_of_the_shortest_serving_horizon(start_server):
    _, base, _ = start_server()
    with MotionClient(base) as client:
        models = client.models()
    names = {m["name"] for m in models}
    assert {"h36m-ensemble-t10", "cmu-ensemble-t10", "cmu-ensemble-t25", "h36m-small-expmap-t10"} <= names
    assert default_model(models, "h36m", 10) == "h36m-small-t10"  # not the ensemble, nor the angle model
    assert default_model(models, "h36m", 25) == "h36m-small-t25-joined"  # the service's own 25-frame default
    assert default_model(models, "cmu", 10) == "cmu-small-t10"
    assert default_model(models, "cmu", 25) == "cmu-small-t25-joined"  # CMU's joined one, by the same rule
    assert default_model(models, "cmu", 50) is None


def test_replay_takes_the_demo_clip_and_infers_the_skeleton(start_server, tmp_path, capsys):
    _, base, _ = start_server()
    replay([str(WEB_DIR / "clip_cmu_walking.json"), "--url", base, "--horizon", "25", "--frames", "40", "--fast"])
    out = capsys.readouterr().out  # 25 joints: the CMU model, without --dataset
    assert "with cmu-small-t25" in out and "| MPJPE mm |" in out
    answered, expected = map(int, out.split(" predictions")[0].split(", ")[-1].split("/"))
    assert expected == 31 and (answered == expected or f"scored the {answered} windows" in out)
    unknown = tmp_path / "motion.csv"
    unknown.write_text("1,2,3\n")
    with pytest.raises(SystemExit) as error:
        replay([str(unknown), "--url", base])
    assert "unknown recording format" in str(error.value) and ".npy" in str(error.value) and ".json" in str(error.value)


def test_the_client_returns_radii_with_the_frames_when_asked(start_server):
    _, base, _ = start_server()
    window = walking_poses()
    with MotionClient(base) as client:
        plain = client.predict(window, horizon=10)
        frames, radius = client.predict(window, horizon=10, uncertainty=0.9)
        np.testing.assert_allclose(frames, plain, atol=1e-4)
        assert radius.shape == (10, 22) and np.all(radius > 0)
        batch_frames, radii = client.predict_batch(np.stack([window, window]), horizon=10, uncertainty=0.9)
        assert batch_frames.shape == (2, 10, 22, 3) and np.allclose(radii[0], radius, rtol=1e-5)
        with client.session(horizon=10, uncertainty=0.9) as session:
            _, pushed = session.push(window)
        np.testing.assert_allclose(pushed, radius, rtol=1e-5)
        for encoding in ("f32", "json"):
            last = list(client.stream(window, horizon=10, encoding=encoding, uncertainty=0.9))[-1]
            np.testing.assert_allclose(last.radius, radius, rtol=1e-5)
            assert np.isnan(last.observed_coverage).all() and last.scored.tolist() == [0] * 10
            longer = walking_poses(16)
            answers = list(client.stream(longer, horizon=10, encoding=encoding, uncertainty=0.9, adapt=False,
                                         fps=25))  # paced: a prediction for every pose
            last = answers[-1]
            assert 1 <= last.scored[0] <= 6 and last.scored[-1] == 0  # predictions after poses 10..15, scored so far
            assert 0 <= last.observed_coverage[0] <= 1 and np.isnan(last.observed_coverage[-1])
            static = client.predict(longer[-10:], horizon=10, uncertainty=0.9)[1]
            np.testing.assert_allclose(last.radius, static, rtol=1e-5)  # adapt off: the calibrated radii
        with pytest.raises(InvalidRequest) as refused:
            client.predict(window, horizon=10, uncertainty=0.2)
        assert refused.value.code == "unsupported_uncertainty"


@pytest.mark.slow
def test_a_robot_in_ros_frame_streams_a_pose_estimators_keypoints(start_server):
    """docs/api.md's worked example: 17 keypoints, world frame, z up, metres, binary stream with radii."""
    require_data("h36m", "S11")
    world = load_sequences(get_dataset("h36m"), ["S11"], actions=["walking"], representation="world")[0].frames
    keypoints = world[:14, [0, 1, 2, 3, 6, 7, 8, 12, 13, 14, 15, 17, 18, 19, 25, 26, 27]] @ Z_UP_TO_Y_UP / 1000
    _, base, _ = start_server()
    with MotionClient(base, layout="h36m17", frame="world", up="z", units="m") as robot:
        frames, radius = robot.predict(keypoints[-10:], horizon=25, uncertainty=0.9)
        assert frames.shape == (25, 17, 3) and radius.shape == (25, 17)
        assert abs(frames[0, 0, 2] - keypoints[-1, 0, 2]) < 0.05  # the hip's height, z up, in metres
        answers = list(robot.stream(keypoints, horizon=25, uncertainty=0.9, fps=25))
    assert_answers_in_order(answers, range(9, 14), (25, 17, 3))
    assert answers[-1].radius.shape == (25, 17)
    np.testing.assert_allclose(answers[-1].frames, frames, atol=1e-4)
