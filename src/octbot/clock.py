"""Real and virtual clocks.

Everything in octbot reads time from the running asyncio loop (`loop.time()`), so one clock serves
the whole process. `octbot serve` runs on the ordinary loop (the monotonic clock) and paces the
control loop with a precise timer thread, because asyncio's own timers wake on a 1 ms grid (epoll's
resolution) which alone would cost the 4 ms loop up to 1 ms of jitter. Experiments and tests run on
`VirtualTimeLoop`: whenever nothing is ready to run, time jumps to the next timer, so a 20 s
experiment takes a fraction of that and is bit-for-bit repeatable.
"""

from __future__ import annotations

import asyncio
import heapq
import selectors
import threading
import time
from collections.abc import Awaitable, Callable, Coroutine
from typing import Any, Protocol, TypeVar

T = TypeVar("T")


class Clock(Protocol):
    """The time base of one process: `now()` in seconds, and waiting for an absolute deadline."""

    def now(self) -> float: ...

    async def sleep_until(self, deadline_s: float, precise: bool = False) -> None: ...

    @property
    def virtual(self) -> bool: ...


class LoopClock:
    """Reads the running loop's clock. On a `VirtualTimeLoop` that is virtual time."""

    def __init__(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        self._loop = loop

    @property
    def loop(self) -> asyncio.AbstractEventLoop:
        return self._loop or asyncio.get_running_loop()

    @property
    def virtual(self) -> bool:
        return isinstance(self.loop, VirtualTimeLoop)

    def now(self) -> float:
        return self.loop.time()

    async def sleep_until(self, deadline_s: float, precise: bool = False) -> None:
        """Wake at `deadline_s` (loop time). `precise` asks for sub-millisecond wake-up where the
        clock offers it (the control loop); other tasks ride the loop's ordinary 1 ms timers."""
        loop = self.loop
        if deadline_s <= loop.time():
            await asyncio.sleep(0)
            return
        fut = loop.create_future()
        handle = loop.call_at(deadline_s, _set_done, fut)
        try:
            await fut
        finally:
            handle.cancel()


def _set_done(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


class PreciseClock(LoopClock):
    """The real monotonic clock with sub-millisecond wake-ups for the control loop (only: a task
    that asks for `precise` wake-ups costs the timer thread a spin and the GIL a hand-over).

    A single timer thread sleeps (clock_nanosleep, ~0.1 ms precision) to each deadline and wakes the
    loop through `call_soon_threadsafe`, whose self-pipe ends the loop's epoll wait at once.
    """

    SPIN_S = 0.0002  # the last 0.2 ms are spun with time.sleep(0) for a tighter wake-up

    def __init__(self) -> None:
        super().__init__()
        self._heap: list[tuple[float, int, asyncio.AbstractEventLoop, asyncio.Future[None]]] = []
        self._seq = 0
        self._cv = threading.Condition()
        self._thread: threading.Thread | None = None
        self._stopped = False

    def _ensure_thread(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="octbot-timer", daemon=True)
            self._thread.start()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._heap and not self._stopped:
                    self._cv.wait()
                if self._stopped:
                    return
                deadline, _, loop, fut = self._heap[0]
                remaining = deadline - time.monotonic()
                if remaining > self.SPIN_S:
                    self._cv.wait(remaining - self.SPIN_S)
                    continue
                heapq.heappop(self._heap)
            while time.monotonic() < deadline:
                time.sleep(0)
            if not loop.is_closed():
                loop.call_soon_threadsafe(_set_done, fut)

    async def sleep_until(self, deadline_s: float, precise: bool = False) -> None:
        if not precise:
            await super().sleep_until(deadline_s)
            return
        loop = asyncio.get_running_loop()
        if deadline_s <= loop.time():
            await asyncio.sleep(0)
            return
        fut: asyncio.Future[None] = loop.create_future()
        with self._cv:
            self._ensure_thread()
            self._seq += 1
            heapq.heappush(self._heap, (deadline_s, self._seq, loop, fut))
            self._cv.notify()
        await fut

    def close(self) -> None:
        with self._cv:
            self._stopped = True
            self._cv.notify()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None


# ----------------------------------------------------------------------------------- virtual time
class _VirtualSelector(selectors.BaseSelector):
    """Wraps the loop's real selector: polls real file descriptors without blocking; when none is
    ready advances the loop's virtual time by the timeout instead of waiting it out."""

    def __init__(self, inner: selectors.BaseSelector, loop: VirtualTimeLoop) -> None:
        self._inner = inner
        self._loop = loop

    def register(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        return self._inner.register(fileobj, events, data)

    def unregister(self, fileobj: Any) -> selectors.SelectorKey:
        return self._inner.unregister(fileobj)

    def modify(self, fileobj: Any, events: int, data: Any = None) -> selectors.SelectorKey:
        return self._inner.modify(fileobj, events, data)

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        ready = self._inner.select(0)
        if ready:
            return ready
        if timeout is None:
            # No timer is scheduled: only real I/O (a worker thread finishing) can wake us.
            return self._inner.select(None)
        if timeout > 0:
            self._loop.advance(timeout)
        return []

    def close(self) -> None:
        self._inner.close()

    def get_key(self, fileobj: Any) -> selectors.SelectorKey:
        return self._inner.get_key(fileobj)

    def get_map(self) -> Any:
        return self._inner.get_map()


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """An asyncio loop whose `time()` is virtual: it jumps forward whenever the loop would wait."""

    def __init__(self, start_s: float = 0.0) -> None:
        super().__init__()
        self._virtual_s = float(start_s)
        self._selector = _VirtualSelector(self._selector, self)  # type: ignore[has-type]

    def time(self) -> float:
        return self._virtual_s

    def advance(self, dt_s: float) -> None:
        self._virtual_s += dt_s


def run_virtual(main: Callable[[], Coroutine[Any, Any, T]] | Awaitable[T]) -> T:
    """Run a coroutine to completion on a fresh virtual-time loop (time starts at 0)."""
    loop = VirtualTimeLoop()
    try:
        asyncio.set_event_loop(loop)
        coro = main() if callable(main) else main
        return loop.run_until_complete(coro)
    finally:
        try:
            _cancel_all(loop)
            loop.run_until_complete(loop.shutdown_asyncgens())
        finally:
            asyncio.set_event_loop(None)
            loop.close()


def _cancel_all(loop: asyncio.AbstractEventLoop) -> None:
    tasks = [t for t in asyncio.all_tasks(loop) if not t.done()]
    for t in tasks:
        t.cancel()
    if tasks:
        loop.run_until_complete(asyncio.gather(*tasks, return_exceptions=True))
