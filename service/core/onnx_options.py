"""How every ONNX model here runs under onnxruntime: the service and the benchmarks use the same options."""

from __future__ import annotations

import onnxruntime

onnxruntime.disable_telemetry_events()  # once per process, on first use: a service beside a robot reports to no one


def session_options(threads: int, allow_spinning: bool) -> onnxruntime.SessionOptions:
    """How the service runs every model (the predictor benchmark runs them the same way)."""
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = onnxruntime.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if allow_spinning else "0")
    return options
