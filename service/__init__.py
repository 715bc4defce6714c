"""The MGCN prediction service: numpy, onnxruntime and FastAPI only (never torch)."""
