"""The inference lanes: calls run off the loop, the lane that finished last takes the next call, a failure
reaches its caller alone, and stop() lets queued calls finish."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from service.runtime.lanes import Lanes


def _thread_name() -> str:
    return threading.current_thread().name


def test_calls_one_after_another_stay_on_one_lane():
    """Light load: every call finds the lane that just finished idle and takes it, so its caches stay warm."""
    async def scenario() -> list[str]:
        lanes = Lanes(2, "lane")
        try:
            return [await lanes.call(_thread_name) for _ in range(20)]
        finally:
            lanes.stop()

    names = asyncio.run(scenario())
    assert len(set(names)) == 1 and names[0].startswith("lane_")
    assert names[0] != threading.current_thread().name


def test_calls_at_once_spread_over_every_lane():
    started = threading.Barrier(2, timeout=5)

    def meet() -> str:
        started.wait()  # returns only once both lanes hold a call: each call runs on its own lane
        return _thread_name()

    async def scenario() -> list[str]:
        lanes = Lanes(2, "lane")
        try:
            return list(await asyncio.wait_for(asyncio.gather(lanes.call(meet), lanes.call(meet)), 10))
        finally:
            lanes.stop()

    assert sorted(asyncio.run(scenario())) == ["lane_0", "lane_1"]


def test_a_failure_reaches_its_caller_and_the_lane_serves_on():
    def fail() -> None:
        raise ValueError("this call only")

    async def scenario() -> str:
        lanes = Lanes(1, "lane")
        try:
            with pytest.raises(ValueError, match="this call only"):
                await lanes.call(fail)
            return await lanes.call(str.upper, "next")
        finally:
            lanes.stop()

    assert asyncio.run(scenario()) == "NEXT"


def test_more_calls_than_lanes_queue_and_stop_lets_them_finish():
    async def scenario() -> list[int]:
        lanes = Lanes(2, "lane")
        calls = [lanes.call(lambda i=i: (time.sleep(0.01), i)[1]) for i in range(7)]
        stopper = asyncio.get_running_loop().run_in_executor(None, lanes.stop)
        answers = await asyncio.wait_for(asyncio.gather(*calls), 10)
        await stopper
        return list(answers)

    assert asyncio.run(scenario()) == list(range(7))
