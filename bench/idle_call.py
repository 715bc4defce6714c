"""What an idle core costs one model call: the bare onnxruntime call at batch 1 after each kind of pause.

    python bench/idle_call.py --model h36m-small-t10 --calls 300

A stream sends a pose every 10-40 ms, so its model call follows a pause, while a back-to-back benchmark
keeps everything the call needs warm. Pauses: sleeps of several lengths; 10 ms filled with other work
(a Python loop, numpy matmuls, calls of the same model); rewriting 8 MB between back-to-back calls, which
evicts the caches' data but does not idle; and the second of two calls after a 10 ms sleep. The session
is the service's own (same options and threads, `service.registry`). Run it with nothing else busy.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.registry import ModelRegistry  # noqa: E402
from service.settings import Settings  # noqa: E402

FILL_S = 0.010


def busy(work: Callable[[], object]) -> Callable[[], None]:
    """A pause of FILL_S spent repeating `work`."""
    def pause() -> None:
        until = time.perf_counter() + FILL_S
        while time.perf_counter() < until:
            work()
    return pause


def python_loop() -> int:
    return sum(range(2000))


def timed_after(pause: Callable[[], None], call: Callable[[], object], calls: int, warm: bool = False) -> float:
    """p50 ms of `call` right after `pause` (after one untimed call too, if `warm`)."""
    times = []
    for _ in range(calls):
        pause()
        if warm:
            call()
        started = time.perf_counter()
        call()
        times.append((time.perf_counter() - started) * 1000)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="h36m-small-t10")
    parser.add_argument("--calls", type=int, default=300)
    args = parser.parse_args()
    model = ModelRegistry.load(Settings()).models[args.model]
    window = np.random.default_rng(0).normal(scale=300, size=(1, model.card.input_frames, 3 * model.card.joints))
    window = window.astype(np.float32)

    def call() -> object:
        return model.predict(window)

    square = np.random.default_rng(1).random((64, 64), dtype=np.float32)
    big = np.zeros(8 << 20, np.uint8)

    def rewrite() -> None:
        big[:] += 1

    pauses: list[tuple[str, Callable[[], None], bool]] = [
        *[(f"sleep {ms:g} ms", (lambda s=ms / 1000: time.sleep(s)) if ms else (lambda: None), False)
          for ms in (0, 1, 3, 10, 40)],
        (f"{FILL_S * 1000:g} ms of a Python loop", busy(python_loop), False),
        (f"{FILL_S * 1000:g} ms of 64x64 numpy matmuls", busy(lambda: square @ square), False),
        (f"{FILL_S * 1000:g} ms of calls of the same model", busy(call), False),
        ("8 MB rewritten, no idle", rewrite, False),
        (f"sleep {FILL_S * 1000:g} ms, then one untimed call", lambda: time.sleep(FILL_S), True),
    ]
    for _ in range(20):
        call()
    print(f"| {args.model}, batch 1, after | call p50 ms |\n|---|---|")
    for label, pause, warm in pauses:
        print(f"| {label} | {timed_after(pause, call, args.calls, warm):.3f} |")


if __name__ == "__main__":
    main()
