"""Micro-batching: windows from many callers become one onnxruntime call, off the event loop."""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass

import numpy as np

from service.core.errors import InferenceFailed, Overloaded
from service.metrics import METRICS
from service.runtime.lanes import Lanes
from service.runtime.registry import LoadedModel
from service.runtime.tasks import cancel_and_wait

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class CallTiming:
    """Where one window's time went in the batcher, so a response can say how much of its latency was the
    model's own call (timed in the lane thread) and how much waiting for a lane."""
    queue_s: float  # queued -> its batch started
    model_s: float  # its batch's onnxruntime call


@dataclass
class _Pending:
    window: np.ndarray
    future: asyncio.Future
    queued_at: float


class MicroBatcher:
    """Continuous batching: a window goes to a free lane at once; batches (up to `max_batch`) form only
    from what queued while every lane was busy, so a lone stream never waits for company. A lone window
    that finds the queue empty and a lane free runs from its caller's task, skipping the collector.

    One collector task per model; inference runs in `lanes` worker threads, so the event loop
    keeps serving and, with more than one lane, a batch need not wait for the previous one to finish.
    A full queue raises Overloaded at once (load shedding) instead of queueing forever.
    """

    def __init__(self, model: LoadedModel, max_batch: int, max_queue: int, lanes: int = 1) -> None:
        self.model = model
        self.max_batch = max_batch
        self.max_queue = max_queue
        self._queue: asyncio.Queue[_Pending] = asyncio.Queue()
        self._lanes = Lanes(lanes, f"ort-{model.card.name}")
        self._free_lanes = asyncio.Semaphore(lanes)
        self._running: set[asyncio.Task] = set()
        self._worker: asyncio.Task | None = None
        name = model.card.name  # the metrics' children, looked up once rather than a batch
        self._queue_seconds = METRICS.queue_seconds.labels(model=name)
        self._inference_seconds = METRICS.inference_seconds.labels(model=name)
        self._batch_size = METRICS.batch_size.labels(model=name)
        self._predictions = METRICS.predictions.labels(model=name)

    def start(self) -> None:
        self._worker = asyncio.get_running_loop().create_task(self._run())

    async def stop(self) -> None:
        """Finishes what is queued, then stops the collector and the lanes."""
        if self._worker is not None:
            await self._queue.join()
            await cancel_and_wait(self._worker)
            self._worker = None
        self._lanes.stop()

    async def predict(self, windows: np.ndarray) -> tuple[np.ndarray, list[CallTiming]]:
        """(n, input_frames, joints*3) float32 mm -> (n, horizon, joints*3) and each window's timing: queued
        window by window."""
        if self._queue.qsize() + len(windows) > self.max_queue:
            METRICS.shed.labels(model=self.model.card.name).inc()
            raise Overloaded(f"model {self.model.card.name} has {self._queue.qsize()} windows queued; retry shortly")
        now = time.perf_counter()
        if len(windows) == 1 and self._queue.empty() and not self._free_lanes.locked():
            await self._free_lanes.acquire()  # free: taken at once, no hop through the collector task
            try:
                rows, started, model_s = await self._call(windows, [now])
            finally:
                self._free_lanes.release()
            self._predictions.inc()
            return rows, [CallTiming(started - now, model_s)]
        loop = asyncio.get_running_loop()
        pending = [_Pending(window, loop.create_future(), now) for window in windows]
        for item in pending:
            self._queue.put_nowait(item)
        answers, timings = zip(*await asyncio.gather(*(item.future for item in pending)))
        self._predictions.inc(len(answers))
        return np.stack(answers), list(timings)

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = [await self._queue.get()]
            await self._free_lanes.acquire()  # the batch forms while every lane is busy
            while len(batch) < self.max_batch and not self._queue.empty():  # what waited meanwhile; no waiting
                batch.append(self._queue.get_nowait())
            task = loop.create_task(self._infer_and_release(batch))
            self._running.add(task)  # held until done: the loop keeps only weak references to tasks
            task.add_done_callback(self._running.discard)

    async def _infer_and_release(self, batch: list[_Pending]) -> None:
        """One call for a batch from the queue; every caller gets its row, or the failure."""
        try:
            rows, started, model_s = await self._call(np.stack([p.window for p in batch]),
                                                      [p.queued_at for p in batch])
        except InferenceFailed as failure:
            for pending in batch:
                if not pending.future.done():
                    pending.future.set_exception(InferenceFailed(str(failure)))
        else:
            for pending, row in zip(batch, rows):
                if not pending.future.done():  # a caller that went away has cancelled its future
                    pending.future.set_result((row, CallTiming(started - pending.queued_at, model_s)))
        finally:
            self._free_lanes.release()
            for _ in batch:
                self._queue.task_done()

    async def _call(self, windows: np.ndarray, queued_at: list[float]) -> tuple[np.ndarray, float, float]:
        """One onnxruntime call on a lane -> (rows, when it started, the model's own seconds). A failure raises
        InferenceFailed for the callers and is logged, never raised into the loop."""
        started = time.perf_counter()
        for queued in queued_at:
            self._queue_seconds.observe(started - queued)
        try:
            rows, model_s = await self._lanes.call(self._timed_predict, windows)
        except Exception as error:
            log.warning("inference failed", extra={"model": self.model.card.name,
                                                   "error": f"{type(error).__name__}: {error}"})
            raise InferenceFailed("the model failed on this input") from None
        self._inference_seconds.observe(time.perf_counter() - started)
        self._batch_size.observe(len(windows))
        return rows, started, model_s

    def _timed_predict(self, windows: np.ndarray) -> tuple[np.ndarray, float]:
        """The model call and its duration, both in the lane thread (without the hops to and from it)."""
        started = time.perf_counter()
        result = self.model.predict(windows)
        return result, time.perf_counter() - started
