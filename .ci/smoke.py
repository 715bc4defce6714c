"""Smoke test of a running service image: /readyz, /v1/predict for every model at every horizon it serves (with
radii where it is calibrated), and one websocket stream. The answers go to a JSON file; given an earlier image's
file (--against), they must equal its answers (0.01 mm, 1e-4 rad): the same windows through another
architecture's image. Called by .ci/container.sh."""

import argparse
import asyncio
import json
import math
import sys
import urllib.request
from pathlib import Path

import websockets

TOLERANCE = {"mm": 0.01, "rad": 1e-4}


def _call(url: str, body: dict | None = None) -> dict:
    data = None if body is None else json.dumps(body).encode()
    request = urllib.request.Request(url, data, {"content-type": "application/json"})
    with urllib.request.urlopen(request, timeout=120) as response:
        return json.load(response)


def _window(model: dict) -> list:
    """The same deterministic window on every machine: small angles for an angle model, a moving line of joints
    (mm) for a position model."""
    joints, frames = len(model["skeleton"]["joint_names"]), model["input_frames"]
    if model["representation"] == "expmap":
        return [[[0.1 * math.sin(0.3 * f + j + k) for k in range(3)] for j in range(joints)] for f in range(frames)]
    return [[[20.0 * math.sin(0.2 * f + j), -400.0 + 40.0 * j, 10.0 * f] for j in range(joints)]
            for f in range(frames)]


def predictions(base: str) -> dict:
    """Every model's answer at every horizon, keyed 'name/horizon'."""
    answers = {}
    for model in _call(f"{base}/v1/models")["models"]:
        for horizon in model["horizons"]:
            body = {"model": model["name"], "horizon": horizon, "poses": _window(model)}
            if model["uncertainty_levels"]:
                body["uncertainty"] = model["uncertainty_levels"][0]
            answer = _call(f"{base}/v1/predict", body)
            assert len(answer["frames"]) == horizon, (model["name"], horizon)
            answers[f"{model['name']}/{horizon}"] = {"units": model["units"], "frames": answer["frames"],
                                                     "radius": answer.get("radius")}
    return answers


def _largest_difference(a: list | float | None, b: list | float | None) -> float:
    """The largest difference between two nested lists of numbers; infinite where their shapes differ or a
    number is not finite."""
    if a is None or b is None:
        return 0.0 if a is b else math.inf
    if isinstance(a, list) or isinstance(b, list):
        if not (isinstance(a, list) and isinstance(b, list)) or len(a) != len(b):
            return math.inf
        return max((_largest_difference(x, y) for x, y in zip(a, b)), default=0.0)
    difference = abs(a - b)
    return difference if math.isfinite(difference) else math.inf


def compare(answers: dict, reference: dict) -> list[str]:
    """What differs from the reference image's answers by more than the tolerance."""
    if answers.keys() != reference.keys():
        return [f"models/horizons differ: {sorted(answers.keys() ^ reference.keys())}"]
    problems = []
    for key, answer in answers.items():
        tolerance = TOLERANCE[answer["units"]]
        for part in ("frames", "radius"):
            difference = _largest_difference(answer[part], reference[key][part])
            if difference > tolerance:
                problems.append(f"{key} {part}: {difference:.3g} {answer['units']} apart")
    return problems


async def _stream(base: str) -> None:
    async with websockets.connect(base.replace("http", "ws", 1) + "/v1/stream", open_timeout=120) as ws:
        await ws.send(json.dumps({"type": "hello", "horizon": 10}))
        assert json.loads(await ws.recv())["type"] == "ready"
        for seq in range(10):
            await ws.send(json.dumps({"type": "pose", "seq": seq, "joints": [[0.0, 40.0 * j, seq] for j in range(22)]}))
        message = json.loads(await asyncio.wait_for(ws.recv(), 120))
        assert message["type"] == "prediction" and len(message["frames"]) == 10, message


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("base", help="the service, e.g. http://127.0.0.1:18777")
    parser.add_argument("--out", type=Path, required=True, help="where this image's answers go (JSON)")
    parser.add_argument("--against", type=Path, help="another image's answers, which these must equal")
    args = parser.parse_args()
    assert _call(f"{args.base}/readyz")["status"] == "ready"
    answers = predictions(args.base)
    args.out.write_text(json.dumps(answers))
    print(f"smoke: /readyz and /v1/predict ok ({len(answers)} model horizons)")
    if args.against is not None:
        problems = compare(answers, json.loads(args.against.read_text()))
        if problems:
            print("smoke: answers differ from the other image's:\n  " + "\n  ".join(problems))
            return 1
        print(f"smoke: every answer equals {args.against.name}'s (0.01 mm, 1e-4 rad)")
    asyncio.run(_stream(args.base))
    print("smoke: websocket stream ok")
    return 0


if __name__ == "__main__":
    sys.exit(main())
