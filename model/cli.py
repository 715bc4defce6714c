"""Console entry points of the model package: one line, not a traceback, when extras or data are missing."""

from __future__ import annotations

import importlib
import importlib.util
import sys

TRAINING_EXTRAS = ("pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu "
                   "&& pip install '.[train]'")


def require_training_extras(command: str, modules: tuple[str, ...] = ("torch",)) -> None:
    """Exits with what to install when `modules` (the [train] extras) are absent, as after `pip install .`."""
    missing = [name for name in modules if importlib.util.find_spec(name) is None]
    if missing:
        sys.exit(f"{command} needs the training extras ({', '.join(missing)} not installed): {TRAINING_EXTRAS}")


def _run(command: str, module: str, needs: tuple[str, ...]) -> None:
    require_training_extras(command, needs)
    try:
        importlib.import_module(module).main()
    except FileNotFoundError as error:  # data or a checkpoint that is not there: say which, in one line
        sys.exit(f"{command}: {error}")


def train() -> None:
    _run("mgcn-train", "model.train", ("torch", "tqdm"))


def evaluate() -> None:
    _run("mgcn-eval", "model.evaluate", ())  # ONNX models and zero velocity need no torch; checkpoints do


def export() -> None:
    _run("mgcn-export", "model.export", ("torch", "onnx", "onnxscript"))


def checkpoint() -> None:
    _run("mgcn-checkpoint", "model.checkpoint", ("torch",))


def cache() -> None:
    _run("mgcn-cache", "model.data.cache", ())


def calibrate() -> None:
    _run("mgcn-calibrate", "model.calibrate", ("onnx",))


def keypoints() -> None:
    _run("mgcn-keypoints", "model.keypoints", ("onnx",))


def info() -> None:
    _run("mgcn-info", "model.info", ("torch",))


def root_path() -> None:
    _run("mgcn-root-path", "model.root_path", ("torch", "onnx"))
