"""The micro-batcher: callers get their own answers, lanes overlap batches, stop drains the queue, and the
default lane count follows the usable cores."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from service.core.errors import InferenceFailed
from service.runtime.batcher import MicroBatcher
from service.runtime.registry import LoadedModel
from tests.conftest import walking_poses


def windows(registry, count: int) -> tuple[LoadedModel, np.ndarray]:
    model = registry.models["h36m-small-t10"]
    rows = [walking_poses(10, seed=seed).reshape(10, -1) for seed in range(count)]
    return model, np.stack(rows).astype(np.float32)


async def predict_each(batcher: MicroBatcher, inputs: np.ndarray) -> np.ndarray:
    batcher.start()
    try:
        answers = await asyncio.gather(*(batcher.predict(window[None]) for window in inputs))
    finally:
        await batcher.stop()
    return np.concatenate([rows for rows, _ in answers])


@pytest.mark.parametrize("lanes", [1, 2])
def test_concurrent_callers_each_get_the_prediction_of_their_own_window(registry, lanes):
    model, inputs = windows(registry, 40)
    batcher = MicroBatcher(model, max_batch=8, max_queue=256, lanes=lanes)
    answers = asyncio.run(predict_each(batcher, inputs))
    np.testing.assert_allclose(answers, model.predict(inputs), atol=1e-3)


@pytest.mark.parametrize("lanes", [1, 2])
def test_lanes_bound_how_many_batches_run_at_once(registry, monkeypatch, lanes):
    real_predict = LoadedModel.predict
    running, most = [0], [0]
    lock = threading.Lock()

    def counted(self, batch):
        with lock:
            running[0] += 1
            most[0] = max(most[0], running[0])
        time.sleep(0.02)  # long enough for the collector to start the next batch if a lane is free
        try:
            return real_predict(self, batch)
        finally:
            with lock:
                running[0] -= 1

    monkeypatch.setattr(LoadedModel, "predict", counted)
    model, inputs = windows(registry, 12)
    batcher = MicroBatcher(model, max_batch=2, max_queue=256, lanes=lanes)
    asyncio.run(predict_each(batcher, inputs))
    assert most[0] == lanes


@pytest.mark.parametrize("lanes", [1, 2])
def test_a_lone_window_runs_without_the_collector_and_a_busy_one_waits_for_it(registry, lanes):
    """Not started (no collector task): a window that finds a lane free is answered from its caller's task;
    one that finds every lane busy is queued for the collector, which then batches it."""
    model, inputs = windows(registry, 2 + lanes)  # one alone, then one more than the lanes at once
    batcher = MicroBatcher(model, max_batch=8, max_queue=256, lanes=lanes)

    async def scenario() -> tuple[np.ndarray, bool]:
        try:
            alone, _ = await asyncio.wait_for(batcher.predict(inputs[:1]), 5)
            busy = [asyncio.ensure_future(batcher.predict(w[None])) for w in inputs[1:]]
            await asyncio.sleep(0.2)
            waiting = not busy[-1].done()  # every lane taken by the others: it is in the queue
            batcher.start()
            answers = await asyncio.wait_for(asyncio.gather(*busy), 5)
            return np.concatenate([alone, *(rows for rows, _ in answers)]), waiting
        finally:
            await batcher.stop()

    answers, waited = asyncio.run(scenario())
    np.testing.assert_allclose(answers, model.predict(inputs), atol=1e-3)
    assert waited


async def until(condition, timeout_s: float = 10.0) -> None:
    """Yields to the event loop until `condition()` holds (a lane thread's progress, seen from the loop)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        await asyncio.sleep(0.001)


def hold_call(monkeypatch, held: int, each=lambda call: None) -> tuple[list[int], threading.Event]:
    """Patches the model call: call number `held` holds its lane until the event is set; `each(call number)` then
    runs in every call (a delay, a failure). Returns the batch size of each call so far, and the event."""
    real_predict = LoadedModel.predict
    sizes: list[int] = []
    release = threading.Event()

    def held_call(self, batch):
        sizes.append(len(batch))
        if len(sizes) == held:
            release.wait(10)
        each(len(sizes))
        return real_predict(self, batch)

    monkeypatch.setattr(LoadedModel, "predict", held_call)
    return sizes, release


async def queue_behind_held_call(batcher: MicroBatcher, inputs: np.ndarray, sizes: list[int],
                                 release: threading.Event, held_s: float = 0.0) -> list[asyncio.Future]:
    """inputs[0] takes the next (held) call; the others queue behind it while it holds the lane for `held_s`, then
    it is released. Their futures, the held one first."""
    calls = len(sizes) + 1
    first = asyncio.ensure_future(batcher.predict(inputs[:1]))
    await until(lambda: len(sizes) == calls)  # the lane is busy with it now
    behind = [asyncio.ensure_future(batcher.predict(w[None])) for w in inputs[1:]]
    await asyncio.sleep(held_s)  # each of them has queued (tasks run before the loop comes back here)
    release.set()
    return [first, *behind]


def test_a_lone_window_is_dispatched_at_once_and_batches_form_only_while_lanes_are_busy(registry, monkeypatch):
    """The order of events decides, not their timing: the second call holds the lane until the eight behind it
    are queued, so the machine's speed cannot change which batches form."""
    sizes, release = hold_call(monkeypatch, held=2)
    model, inputs = windows(registry, 9)

    async def scenario() -> list[np.ndarray]:
        batcher = MicroBatcher(model, max_batch=8, max_queue=256, lanes=1)
        batcher.start()
        try:
            alone, _ = await batcher.predict(inputs[:1])  # idle lane: run at once, alone, no batch to fill
            answers = await asyncio.gather(*await queue_behind_held_call(batcher, inputs, sizes, release))
        finally:
            await batcher.stop()
        return [alone, *(rows for rows, _ in answers)]

    answers = asyncio.run(scenario())
    assert sizes == [1, 1, 8]
    np.testing.assert_allclose(np.concatenate(answers), model.predict(np.concatenate([inputs[:1], inputs])),
                               atol=1e-3)


def test_each_answer_times_its_wait_for_a_lane_and_its_batch_model_call(registry, monkeypatch):
    """The timing a response's Server-Timing header reports: a window that found the lane free waited for
    nothing; windows queued behind a call that held the lane for HOLD_S waited at least that, then shared one
    batch's call. Only lower bounds and orderings, which a busy machine cannot break (it only adds time)."""
    hold_s, call_s = 0.2, 0.05
    calls, release = hold_call(monkeypatch, held=1, each=lambda _: time.sleep(call_s))
    model, inputs = windows(registry, 5)

    async def scenario():
        batcher = MicroBatcher(model, max_batch=8, max_queue=256, lanes=1)
        batcher.start()
        try:
            first, *behind = await queue_behind_held_call(batcher, inputs, calls, release, hold_s)
            queued = await asyncio.gather(*behind)
            return (await first)[1][0], [timings[0] for _, timings in queued]
        finally:
            await batcher.stop()

    alone, behind = asyncio.run(scenario())
    assert calls == [1, 4]  # the four queued windows went in one batch
    assert alone.model_s >= hold_s + call_s and all(t.model_s >= call_s for t in behind)
    assert alone.queue_s < hold_s <= min(t.queue_s for t in behind)  # it found the lane free; they did not
    assert len({t.model_s for t in behind}) == 1  # one batch, one call


def test_stop_answers_everything_already_queued(registry):
    model, inputs = windows(registry, 6)

    async def scenario() -> list[np.ndarray]:
        batcher = MicroBatcher(model, max_batch=2, max_queue=256, lanes=2)
        batcher.start()
        calls = [asyncio.ensure_future(batcher.predict(window[None])) for window in inputs]
        await asyncio.sleep(0)  # queued, not yet answered
        await batcher.stop()  # the lanes are gone after this: a call still queued would never be answered
        return [rows for rows, _ in await asyncio.wait_for(asyncio.gather(*calls), 5)]

    answers = asyncio.run(scenario())
    np.testing.assert_allclose(np.concatenate(answers), model.predict(inputs), atol=1e-3)


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="CPU affinity is a Linux feature")
def test_default_lanes_follow_the_cores_this_process_may_use():
    """A container's cpuset (here: an affinity of one core) sets the default lane count, not the host's cores."""
    probe = ("import os; os.sched_setaffinity(0, {min(os.sched_getaffinity(0))}); "
             "from service.settings import Settings; print(Settings().inference_lanes)")
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True,
                            env={k: v for k, v in os.environ.items() if k != "MGCN_INFERENCE_LANES"})
    assert result.stdout.strip() == "1"


def test_a_failed_batch_answers_each_of_its_callers_and_the_lanes_serve_on(registry, monkeypatch):
    """The batch is the four windows queued behind a held call; its failure reaches every one of them as
    InferenceFailed (nothing of the model's message), and the next window is answered."""
    def fail_the_batch(call: int) -> None:
        if call == 2:
            raise RuntimeError("simulated onnxruntime failure in /secret/path")

    calls, release = hold_call(monkeypatch, held=1, each=fail_the_batch)
    model, inputs = windows(registry, 5)

    async def scenario():
        batcher = MicroBatcher(model, max_batch=8, max_queue=256, lanes=1)
        batcher.start()
        try:
            calls_made = await queue_behind_held_call(batcher, inputs, calls, release)
            outcomes = await asyncio.wait_for(asyncio.gather(*calls_made, return_exceptions=True), 10)
            after, _ = await batcher.predict(inputs[:1])
            return outcomes, after
        finally:
            await batcher.stop()

    outcomes, after = asyncio.run(scenario())
    assert calls == [1, 4, 1]
    assert not isinstance(outcomes[0], BaseException)
    assert all(isinstance(o, InferenceFailed) and "secret" not in str(o) for o in outcomes[1:])
    np.testing.assert_allclose(after, model.predict(inputs[:1]), atol=1e-3)
