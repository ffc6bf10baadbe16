"""The pixel budget that admits images to decoding and detection (asyncio, no server)."""

from __future__ import annotations

import asyncio

import pytest

from activeface.server.admission import PixelAdmission
from activeface.server.errors import Overloaded


async def _hold(admission: PixelAdmission, pixels: int, log: list[str], name: str,
                release: asyncio.Event) -> None:  # fmt: skip
    async with admission.admitted(pixels):
        log.append(name)
        await release.wait()


def test_images_run_side_by_side_while_they_fit_and_in_order_after() -> None:
    async def scenario() -> list[str]:
        admission = PixelAdmission(budget_px=100, max_waiting=8, timeout_s=10)
        log: list[str] = []
        release = {name: asyncio.Event() for name in "abcd"}
        tasks = [
            asyncio.create_task(_hold(admission, pixels, log, name, release[name]))
            for name, pixels in (("a", 60), ("b", 40), ("c", 80), ("d", 10))
        ]
        await asyncio.sleep(0.01)
        assert log == ["a", "b"] and admission.waiting == 2  # d waits behind c: no overtaking
        release["a"].set()
        await asyncio.sleep(0.01)
        assert log == ["a", "b"]  # 40 + 80 > 100
        release["b"].set()
        await asyncio.sleep(0.01)
        assert log == ["a", "b", "c", "d"] and admission.in_use_px == 90
        release["c"].set()
        release["d"].set()
        await asyncio.gather(*tasks)
        assert admission.in_use_px == 0 and admission.waiting == 0
        return log

    asyncio.run(scenario())


def test_an_image_larger_than_the_budget_runs_alone() -> None:
    async def scenario() -> None:
        admission = PixelAdmission(budget_px=100, max_waiting=1, timeout_s=10)
        async with admission.admitted(10_000):
            assert admission.in_use_px == 100

    asyncio.run(scenario())


def test_a_full_queue_and_a_long_wait_are_overloaded_with_retry_after() -> None:
    async def scenario() -> None:
        admission = PixelAdmission(budget_px=100, max_waiting=1, timeout_s=0.05)
        release = asyncio.Event()
        holder = asyncio.create_task(_hold(admission, 100, [], "a", release))
        await asyncio.sleep(0.01)
        waiter = asyncio.create_task(_hold(admission, 1, [], "b", asyncio.Event()))
        await asyncio.sleep(0.01)
        with pytest.raises(Overloaded) as full:
            async with admission.admitted(1):
                pass
        assert int(full.value.headers["Retry-After"]) >= 1
        with pytest.raises(Overloaded, match="waited"):
            await waiter
        assert admission.waiting == 0
        release.set()
        await holder
        assert admission.in_use_px == 0

    asyncio.run(scenario())


def test_a_cancelled_waiter_gives_its_place_back() -> None:
    async def scenario() -> None:
        admission = PixelAdmission(budget_px=100, max_waiting=4, timeout_s=10)
        release = asyncio.Event()
        holder = asyncio.create_task(_hold(admission, 100, [], "a", release))
        await asyncio.sleep(0.01)
        waiter = asyncio.create_task(_hold(admission, 50, [], "b", asyncio.Event()))
        await asyncio.sleep(0.01)
        waiter.cancel()  # the client left while it waited
        with pytest.raises(asyncio.CancelledError):
            await waiter
        release.set()
        await holder
        assert admission.in_use_px == 0 and admission.waiting == 0

    asyncio.run(scenario())
