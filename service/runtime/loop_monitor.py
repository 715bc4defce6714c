"""The event loop's own health for /metrics: how late its callbacks run (lag) and the CPU its thread spends, so
an operator can split a process's CPU into the service's share (the loop) and the model's (the lanes)."""

from __future__ import annotations

import asyncio
import time

from service.metrics import METRICS
from service.runtime.tasks import cancel_and_wait

PERIOD_S = 0.25  # one sample a quarter second: negligible work, and a stall longer than that shows at once


class LoopMonitor:
    """A task that sleeps PERIOD_S, records how much later than asked it woke up, and adds the loop thread's CPU
    since its last wake-up to a counter (rate(cpu) / rate(messages) is the loop's CPU per message)."""

    def __init__(self, period_s: float = PERIOD_S) -> None:
        self.period_s = period_s
        self._task: asyncio.Task | None = None

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run())

    async def stop(self) -> None:
        if self._task is not None:
            await cancel_and_wait(self._task)
            self._task = None

    async def _run(self) -> None:
        cpu = time.thread_time()  # the loop's thread: this task runs on it
        while True:
            due = time.perf_counter() + self.period_s
            await asyncio.sleep(self.period_s)
            METRICS.loop_lag.observe(max(0.0, time.perf_counter() - due))
            now = time.thread_time()
            METRICS.loop_cpu.inc(now - cpu)
            cpu = now
