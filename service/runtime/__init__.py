"""Serving at run time: the model registry, the micro-batcher and the engine that joins them to the stores."""
