"""mgcn-replay --mcap against a real server, read back with the mcap reader: what a Foxglove user opens."""

from __future__ import annotations

import json
from collections import defaultdict

import numpy as np
from mcap.reader import make_reader

from mgcn_client.replay import main as replay
from service.app import WEB_DIR

CLIP = WEB_DIR / "clip_cmu_walking.json"


def test_a_replay_writes_observed_poses_predictions_and_radii(start_server, tmp_path, capsys):
    _, base, _ = start_server()
    path = tmp_path / "walking.mcap"
    replay([str(CLIP), "--url", base, "--horizon", "10", "--frames", "40", "--speed", "2", "--uncertainty", "0.9",
            "--mcap", str(path)])
    printed = capsys.readouterr().out
    answered = int(printed.split(" predictions")[0].rsplit(", ", 1)[1].split("/")[0])
    messages = defaultdict(list)
    with path.open("rb") as stream:
        for schema, channel, message in make_reader(stream).iter_messages():
            messages[channel.topic].append((schema.name, message.log_time, json.loads(message.data)))
    assert {t: len(m) for t, m in messages.items()} == {"/mgcn/observed": 40, "/mgcn/predicted": answered,
                                                         "/mgcn/prediction": answered}
    assert {name for m in messages.values() for name, _, _ in m} == {"foxglove.SceneUpdate", "mgcn.Prediction"}
    observed_times = [t for _, t, _ in messages["/mgcn/observed"]]
    assert set(np.diff(observed_times)) == {40_000_000}  # 25 fps, in nanoseconds
    first = messages["/mgcn/prediction"][0][2]
    assert first["seq"] >= 9 and np.array(first["frames"]).shape == (10, 25, 3)
    assert messages["/mgcn/prediction"][0][1] == observed_times[first["seq"]]  # logged at its pose's time
    scene = messages["/mgcn/predicted"][0][2]["entities"][0]
    halos = scene["spheres"][25:]  # after the 25 joints, one sphere of the radius around each
    np.testing.assert_allclose([h["size"]["x"] for h in halos], 2 * np.array(first["radius"][-1]) / 1000, rtol=1e-5)
    assert len(scene["lines"][0]["points"]) == 2 * 25  # a bone from each joint to its parent
    pose = np.array(json.loads(CLIP.read_text())["frames"][0])
    spheres = messages["/mgcn/observed"][0][2]["entities"][0]["spheres"]
    np.testing.assert_allclose([spheres[3]["pose"]["position"][a] for a in "xyz"],
                               [pose[3][0] / 1000, -pose[3][2] / 1000, pose[3][1] / 1000], rtol=1e-6)  # z up, m
