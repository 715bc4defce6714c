"""Inference lanes: threads that run model calls off the event loop.

A call is a tuple on a C-level queue and its result one callback on the loop, so a hop costs the loop less than
`run_in_executor` (no concurrent.futures Future to create, lock and chain to an asyncio one). A call goes to
the idle lane that finished last: under light load one lane takes nearly every call and its core's caches stay
warm with the model, instead of each call waking a lane that has sat idle longest.
"""

from __future__ import annotations

import asyncio
import queue
import threading
from collections.abc import Callable
from typing import Any

_STOP = None  # a lane that takes this from its queue ends


def _settle(future: asyncio.Future, result: Any, error: BaseException | None) -> None:
    if future.cancelled():  # its caller went away meanwhile
        return
    if error is not None:
        future.set_exception(error)
    else:
        future.set_result(result)


class Lanes:
    """`count` threads, started by the first call, each taking its own calls in order; a call's result (or
    exception) settles its future on its loop. With no lane idle a call waits behind the shortest backlog.

    Which lanes are idle is kept on the event loop alone (a call is made there, and its result handled there),
    so the loop shares no lock with the lanes. One event loop makes a Lanes' calls.
    """

    def __init__(self, count: int, name: str) -> None:
        self.count, self.name = count, name
        self._calls: list[queue.SimpleQueue] = [queue.SimpleQueue() for _ in range(count)]
        self._idle = list(range(count - 1, -1, -1))  # a stack: the lane that finished last is taken first
        self._backlog = [0] * count
        self._threads: list[threading.Thread] = []

    def _start(self) -> None:
        self._threads = [threading.Thread(target=self._work, args=(lane,), name=f"{self.name}_{lane}", daemon=True)
                         for lane in range(self.count)]
        for thread in self._threads:
            thread.start()

    def stop(self) -> None:
        """Ends every lane after the calls queued before this; waits for them."""
        for calls in self._calls[:len(self._threads)]:
            calls.put(_STOP)
        for thread in self._threads:
            thread.join()
        self._threads = []

    def call(self, function: Callable[..., Any], *args: Any) -> asyncio.Future:
        """`function(*args)` on a lane; await the future for its result."""
        if not self._threads:
            self._start()
        future = asyncio.get_running_loop().create_future()
        lane = self._idle.pop() if self._idle else min(range(self.count), key=self._backlog.__getitem__)
        self._backlog[lane] += 1
        self._calls[lane].put((future, function, args))
        return future

    def _done(self, future: asyncio.Future, lane: int, result: Any, error: BaseException | None) -> None:
        """On the loop: the lane is idle again (before its caller hears, so the caller's next call takes it)."""
        self._backlog[lane] -= 1
        if not self._backlog[lane]:
            self._idle.append(lane)
        _settle(future, result, error)

    def _work(self, lane: int) -> None:
        calls = self._calls[lane]
        while (call := calls.get()) is not _STOP:
            future, function, args = call
            try:
                result, error = function(*args), None
            except Exception as failure:  # handed to the caller; the lane lives on
                result, error = None, failure
            try:
                future.get_loop().call_soon_threadsafe(self._done, future, lane, result, error)
            except RuntimeError:  # the loop closed meanwhile: nobody is waiting any more
                pass
