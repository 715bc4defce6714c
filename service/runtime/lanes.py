"""Inference lanes: threads that run model calls off the event loop.

A call is a tuple on a C-level queue and its result one callback on the loop, so a hop costs the loop less than
`run_in_executor` (no concurrent.futures Future to create, lock and chain to an asyncio one).
"""

from __future__ import annotations

import asyncio
import queue
import threading
from collections.abc import Callable
from typing import Any

_STOP = None  # a lane that takes this from the queue ends


def _settle(future: asyncio.Future, result: Any, error: BaseException | None) -> None:
    if future.cancelled():  # its caller went away meanwhile
        return
    if error is not None:
        future.set_exception(error)
    else:
        future.set_result(result)


class Lanes:
    """`count` threads taking calls in order, started by the first call; a call's result (or exception) settles its
    future on its loop."""

    def __init__(self, count: int, name: str) -> None:
        self.count, self.name = count, name
        self._calls: queue.SimpleQueue = queue.SimpleQueue()
        self._threads: list[threading.Thread] = []

    def _start(self) -> None:
        self._threads = [threading.Thread(target=self._work, name=f"{self.name}_{i}", daemon=True)
                         for i in range(self.count)]
        for thread in self._threads:
            thread.start()

    def stop(self) -> None:
        """Ends every lane after the calls queued before this; waits for them."""
        for _ in self._threads:
            self._calls.put(_STOP)
        for thread in self._threads:
            thread.join()
        self._threads = []

    def call(self, function: Callable[..., Any], *args: Any) -> asyncio.Future:
        """`function(*args)` on a lane; await the future for its result."""
        if not self._threads:
            self._start()
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        self._calls.put((loop, future, function, args))
        return future

    def _work(self) -> None:
        while (call := self._calls.get()) is not _STOP:
            loop, future, function, args = call
            try:
                result, error = function(*args), None
            except Exception as failure:  # handed to the caller; the lane lives on
                result, error = None, failure
            try:
                loop.call_soon_threadsafe(_settle, future, result, error)
            except RuntimeError:  # the loop closed meanwhile: nobody is waiting any more
                pass
