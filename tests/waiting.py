"""Bounded waiting for the driver tests on pseudo-terminals."""

from __future__ import annotations

import asyncio
from collections.abc import Callable


async def eventually(predicate: Callable[[], bool], timeout_s: float = 5.0) -> bool:
    """Wait (bounded, generous: the machine is shared) until ``predicate()`` holds."""
    for _ in range(round(timeout_s / 0.01)):
        if predicate():
            return True
        await asyncio.sleep(0.01)
    return predicate()
