"""How every ONNX model here is opened and run under onnxruntime: the service, the tools and the benchmarks alike."""

from __future__ import annotations

import json
from pathlib import Path

import onnxruntime

from service.core.card import ModelLoadError

onnxruntime.disable_telemetry_events()  # once per process, on first use: a service beside a robot reports to no one


def session_options(threads: int, allow_spinning: bool) -> onnxruntime.SessionOptions:
    """How the service runs every model (the predictor benchmark runs them the same way)."""
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if allow_spinning else "0")
    return options


def open_model(path: Path, threads: int = 1, allow_spinning: bool = False) -> tuple[onnxruntime.InferenceSession, dict]:
    """An ONNX file's session and its parsed card, or ModelLoadError saying what is wrong with the file."""
    options = session_options(threads, allow_spinning)
    try:
        session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as error:  # onnxruntime raises its own exception types for corrupt files
        raise ModelLoadError(f"{path}: not a loadable ONNX model ({type(error).__name__}: {error})") from None
    metadata = session.get_modelmeta().custom_metadata_map
    if "card" not in metadata:
        raise ModelLoadError(f"{path}: no model card in the file's metadata_props")
    try:
        card = json.loads(metadata["card"])
    except ValueError as error:
        raise ModelLoadError(f"{path}: invalid model card: {error}") from None
    if not isinstance(card, dict):
        raise ModelLoadError(f"{path}: invalid model card: not a JSON object")
    return session, card
