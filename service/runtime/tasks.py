"""Stopping the service's background tasks (the batchers' collectors, the loop monitor) the same way."""

from __future__ import annotations

import asyncio
import contextlib


async def cancel_and_wait(task: asyncio.Task) -> None:
    """Cancels a background task and waits until it has ended, so nothing of it runs after shutdown."""
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
