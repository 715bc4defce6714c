"""A replay as an MCAP file for Foxglove: the observed poses, the predictions and their radii as 3D scenes.

Topics (JSON messages, JSON-schema channels):
- /mgcn/observed   foxglove.SceneUpdate: the pose received, joints and bones, grey
- /mgcn/predicted  foxglove.SceneUpdate: the predicted pose at the horizon, red, with a translucent sphere per
                   joint of the radius asked (where the stream asked for an uncertainty)
- /mgcn/prediction mgcn.Prediction: the whole answer (frames, radius, observed coverage), for tools
Each message is logged at its pose's time (the first pose at the replay's start, 1 / fps apart). Positions go
out in metres and z up (Foxglove's convention); the service's model frame is y up. Needs the client's `mcap`
extra (pip install 'mgcn-client[mcap]').
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mgcn_client.client import StreamPrediction

Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # x, y, z (y up) -> x, -z, y
GREY, RED, HALO = {"r": 0.55, "g": 0.55, "b": 0.55, "a": 1.0}, {"r": 0.84, "g": 0.15, "b": 0.16, "a": 1.0}, \
    {"r": 0.84, "g": 0.15, "b": 0.16, "a": 0.15}
LINE_LIST = 2  # foxglove.LinePrimitive type: pairs of points

_VECTOR = {"type": "object", "properties": {a: {"type": "number"} for a in "xyz"}}
_COLOR = {"type": "object", "properties": {c: {"type": "number"} for c in "rgba"}}
_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_POSE = {"type": "object", "properties": {"position": _VECTOR, "orientation": {
    "type": "object", "properties": {a: {"type": "number"} for a in "xyzw"}}}}
SCENE_UPDATE_SCHEMA = {  # the fields of foxglove.SceneUpdate that these files use
    "title": "foxglove.SceneUpdate", "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": {"type": "object"}},
        "entities": {"type": "array", "items": {"type": "object", "properties": {
            "timestamp": _TIME, "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": _TIME,
            "frame_locked": {"type": "boolean"},
            "spheres": {"type": "array", "items": {"type": "object", "properties": {
                "pose": _POSE, "size": _VECTOR, "color": _COLOR}}},
            "lines": {"type": "array", "items": {"type": "object", "properties": {
                "type": {"type": "integer"}, "pose": _POSE, "thickness": {"type": "number"},
                "scale_invariant": {"type": "boolean"}, "points": {"type": "array", "items": _VECTOR},
                "color": _COLOR}}}}}}}}
PREDICTION_SCHEMA = {
    "title": "mgcn.Prediction", "type": "object",
    "properties": {"seq": {"type": "integer"}, "fps": {"type": "integer"}, "units": {"type": "string"},
                   "frames": {"type": "array", "description": "[horizon][joints][3], model frame, mm"},
                   "radius": {"type": ["array", "null"], "description": "[horizon][joints], mm"},
                   "observed_coverage": {"type": ["array", "null"]}, "latency_ms": {"type": "number"}}}


def require_mcap() -> None:
    """Fails early, before a replay, where the optional dependency is missing."""
    try:
        import mcap  # noqa: F401
    except ImportError:
        raise SystemExit("--mcap needs the mcap package: pip install 'mgcn-client[mcap]'") from None


def _point(position_mm: np.ndarray) -> dict:
    x, y, z = (Y_UP_TO_Z_UP @ position_mm) / 1000.0
    return {"x": float(x), "y": float(y), "z": float(z)}


def _time(ns: int) -> dict:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _figure(entity: str, pose_mm: np.ndarray, parents: list[int], color: dict, ns: int,
            radius_mm: np.ndarray | None = None) -> dict:
    """One SceneUpdate: joints as 3 cm spheres, bones as lines to the parent (the root at the origin), and a
    sphere of the radius around each joint where given."""
    identity = {"position": {"x": 0.0, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}
    bones = []
    for joint, parent in enumerate(parents):
        bones += [_point(pose_mm[joint]), _point(pose_mm[parent] if parent >= 0 else np.zeros(3))]
    spheres = [{"pose": {**identity, "position": _point(p)}, "size": {"x": 0.03, "y": 0.03, "z": 0.03},
                "color": color} for p in pose_mm]
    if radius_mm is not None:
        spheres += [{"pose": {**identity, "position": _point(p)}, "size": {a: 2 * float(r) / 1000.0 for a in "xyz"},
                     "color": HALO} for p, r in zip(pose_mm, radius_mm)]
    return {"deletions": [], "entities": [{
        "timestamp": _time(ns), "frame_id": "mgcn", "id": entity, "lifetime": _time(0), "frame_locked": False,
        "spheres": spheres, "lines": [{"type": LINE_LIST, "pose": identity, "thickness": 3.0, "scale_invariant": True,
                                       "points": bones, "color": color}]}]}


def write_mcap(path: Path, recording_mm: np.ndarray, predictions: dict[int, StreamPrediction], parents: list[int],
               fps: int, start_ns: int) -> dict[str, int]:
    """Writes the replay; -> messages per topic. `recording_mm` (frames, joints, 3), predictions by seq."""
    from mcap.writer import Writer

    counts = {"/mgcn/observed": 0, "/mgcn/predicted": 0, "/mgcn/prediction": 0}
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="mgcn-client")
        scene = writer.register_schema("foxglove.SceneUpdate", "jsonschema", json.dumps(SCENE_UPDATE_SCHEMA).encode())
        answer = writer.register_schema("mgcn.Prediction", "jsonschema", json.dumps(PREDICTION_SCHEMA).encode())
        channels = {topic: writer.register_channel(topic, "json", answer if topic == "/mgcn/prediction" else scene)
                    for topic in counts}

        def log(topic: str, ns: int, body: dict) -> None:
            writer.add_message(channels[topic], ns, json.dumps(body).encode(), ns, counts[topic])
            counts[topic] += 1

        for seq, pose in enumerate(recording_mm):
            ns = start_ns + seq * 1_000_000_000 // fps
            log("/mgcn/observed", ns, _figure("observed", pose, parents, GREY, ns))
            prediction = predictions.get(seq)
            if prediction is None:
                continue
            last = prediction.radius[-1] if prediction.radius is not None else None
            log("/mgcn/predicted", ns, _figure("predicted", prediction.frames[-1], parents, RED, ns, last))
            coverage = prediction.observed_coverage
            log("/mgcn/prediction", ns, {
                "seq": seq, "fps": fps, "units": "mm", "frames": prediction.frames.tolist(),
                "radius": None if prediction.radius is None else prediction.radius.tolist(),
                "observed_coverage": None if coverage is None else [None if np.isnan(v) else float(v)
                                                                    for v in coverage],
                "latency_ms": float(prediction.latency_ms)})
        writer.finish()
    return counts
