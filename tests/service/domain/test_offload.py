"""The seam for work off the serving thread (service/domain/offload.py), without HTTP: a pool that
loses a process or hangs is replaced, calls meanwhile answer Restarting, and the queue is bounded."""

import asyncio
import os
import signal
import time

import pytest

from service.domain.offload import Offload
from service.errors import Busy, Restarting


def pid(context) -> int:
    return os.getpid()


def die(context) -> None:
    os.kill(os.getpid(), signal.SIGKILL)  # as the OOM killer would


def sleep(context, seconds: float) -> float:
    time.sleep(seconds)
    return seconds


def made_in(tag: str) -> tuple[str, int]:
    return tag, os.getpid()


def context_of(context):
    return context


async def until_back(offload: Offload, timeout: float = 60) -> float:
    t0 = time.monotonic()
    while offload.restarting:
        assert time.monotonic() - t0 < timeout, "the pool did not come back"
        await asyncio.sleep(0.02)
    return time.monotonic() - t0


@pytest.fixture
def offload():
    """No spare: the restart itself is what these tests watch."""
    o = Offload(1, deadline_s=3.0, queue_limit=2, spare=False)
    yield o
    o.close()


def test_the_spare_takes_over_at_once_and_a_new_spare_is_made():
    async def scenario():
        o = Offload(1, deadline_s=3.0)
        try:
            await until_spare(o)
            first = await o.run(pid)
            with pytest.raises(Restarting, match="a process died"):
                await o.run(die)
            assert o.restarting is None
            second = await o.run(pid)  # no wait: the spare was warm
            assert second != first
            await until_spare(o)
            assert o._spare is not None and o.pids() == [second]
        finally:
            o.close()

    asyncio.run(scenario())


async def until_spare(o: Offload, timeout: float = 60) -> None:
    t0 = time.monotonic()
    while o._spare is None:
        assert time.monotonic() - t0 < timeout, "no spare was made"
        await asyncio.sleep(0.05)


def test_a_killed_process_is_replaced_and_the_call_in_flight_answers_restarting(offload):
    async def scenario():
        first = await offload.run(pid)
        with pytest.raises(Restarting, match="a process died"):
            await offload.run(die)
        assert offload.restarting == "a process died"
        with pytest.raises(Restarting):  # while the new pool starts
            await offload.run(pid)
        await until_back(offload)
        second = await offload.run(pid)
        assert second != first and offload.pids() == [second]

    asyncio.run(scenario())


@pytest.mark.full  # waits out a deadline, then a new pool
def test_a_task_past_its_deadline_is_killed_with_its_pool(offload):
    async def scenario():
        hung = offload.pids()
        with pytest.raises(Restarting, match="ran past 3 s"):
            await offload.run(sleep, 60)
        await until_back(offload)
        assert await offload.run(sleep, 0) == 0
        assert set(offload.pids()).isdisjoint(hung)

    asyncio.run(scenario())


@pytest.mark.full  # holds a pool busy for a second
def test_calls_beyond_the_queue_limit_answer_busy_and_change_nothing():
    async def scenario():
        busy = []
        o = Offload(1, queue_limit=2, on_busy=lambda: busy.append(1), spare=False)
        try:
            waiting = [asyncio.create_task(o.run(sleep, 0.5)) for _ in range(2)]
            await asyncio.sleep(0.05)
            with pytest.raises(Busy):
                await o.run(sleep, 0)
            assert await asyncio.gather(*waiting) == [0.5, 0.5]
            assert busy == [1] and o.in_flight == 0
            assert await o.run(sleep, 0) == 0
        finally:
            o.close()

    asyncio.run(scenario())


def test_without_processes_the_calls_run_in_threads_of_this_one():
    o = Offload(0, context="threads")

    async def scenario():
        return await o.run(pid), await o.run(context_of)

    assert asyncio.run(scenario()) == (os.getpid(), "threads") and o.pids() == []
    o.close()


def test_each_process_makes_its_context_once_and_every_task_gets_it():
    o = Offload(2, made_in, ("adapt",), spare=False)

    async def scenario():
        return [await o.run(context_of) for _ in range(6)]

    try:
        contexts = asyncio.run(scenario())
        assert {tag for tag, _ in contexts} == {"adapt"}
        assert {made for _, made in contexts} <= set(o.pids())  # made in the pool's processes, not here
    finally:
        o.close()


@pytest.mark.full  # waits out a deadline
def test_calls_queued_behind_a_hung_task_answer_restarting_never_an_error():
    async def scenario():
        o = Offload(1, deadline_s=2.0, queue_limit=4, spare=False)
        try:
            hung = asyncio.create_task(o.run(sleep, 60))
            await asyncio.sleep(0.05)
            queued = [asyncio.create_task(o.run(sleep, 0)) for _ in range(3)]
            outcomes = await asyncio.gather(hung, *queued, return_exceptions=True)
            assert all(isinstance(e, Restarting) for e in outcomes), outcomes
            assert outcomes[0].detail["stored_unknown"] is True  # it ran: what it did is not known
            assert outcomes[-1].detail["stored_unknown"] is False  # still queued: it never ran
            await until_back(o)
            assert await o.run(sleep, 0) == 0 and o.in_flight == 0
        finally:
            o.close()

    asyncio.run(scenario())


def test_a_dead_spare_and_a_pool_that_died_idle_are_replaced_before_a_call_needs_them():
    async def scenario():
        o = Offload(1, deadline_s=30.0)
        try:
            await until_spare(o)
            spare = o._spare
            os.kill(next(iter(spare._processes)), signal.SIGKILL)
            await until(lambda: o._spare is not None and o._spare is not spare)
            active = o.pids()
            os.kill(active[0], signal.SIGKILL)  # while no call runs
            await until(lambda: o.pids() != active and o.pids() != [])
            assert o.restarting is None
            assert await o.run(pid) not in active  # no Restarting: the spare had already taken over
        finally:
            o.close()

    asyncio.run(scenario())


async def until(condition, timeout: float = 60) -> None:
    t0 = time.monotonic()
    while not condition():
        assert time.monotonic() - t0 < timeout, "it did not happen"
        await asyncio.sleep(0.02)
