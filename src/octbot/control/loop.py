"""The 4 ms control loop: paced on absolute deadlines (t0 + k·dt), it snapshots SharedState, runs
the controller and the supervisor, writes the actuators and publishes its status. It counts missed
cycles (a deadline passed before the previous cycle finished: whole periods overslept are counted
and skipped) and keeps its wake-up jitter and step time for the loop benchmark.

Nothing the controller does can end the loop: an exception in the step holds the last safe command
and latches a fault (the next cycle withdraws through the ordinary path), and a fault the
controller latches itself is reported once. After every command that left, the loop stamps
`last_command_s` (monotonic), which the watchdog (`control/watchdog.py`) reads from its own
thread.

Where it runs. On a clock that is not `thread_safe` (virtual time: experiments and tests; the
plain `LoopClock`) the loop is a task on the asyncio loop, as it always was, and its results are
bit-for-bit those of before. On the real clock (`PreciseClock`: `serve`, the benches) it wakes and
steps on a thread of its own ("octbot-control"), under SCHED_FIFO where the OS permits
(`daemon.realtime`), and the event loop's thread steps aside for each cycle (`StepAside`: from
0.9 ms before the deadline until the commands have left, it blocks with the GIL released).
Measured (README, "Clocks"): on the asyncio loop, the loop's lateness was the timer thread's
wake-up behind other processes and the GIL, then the wait behind the other tasks' callbacks; on
its own thread, what was left was the GIL, held by the event loop's thread in the middle of a
batch of callbacks, or by a thread of ours that another process had preempted.

Threads, and what each may touch (the loop's thread is the only new writer):
- the controller and the supervisor: the loop's thread only, under `ControlLoop.lock`; the one
  other caller, the operator's clear-fault (`Daemon.clear_fault`), takes the same lock; the
  console and the status line only read counters and the list of last interventions (one read
  each, whole under the GIL), as they do `LoopStats`' counters;
- `OperatorInputs`: written by the event loop's thread (commands) and the loop's (a fault it
  latches), always under its own lock; the loop reads it in one consistent `read()`;
- SharedState: the loop's thread puts `state.control` (and the galvo's `state.galvo`) and reads the
  sensors' latest samples; a `Slot` puts and hands out what is new under its lock, and a sample
  once put is never changed;
- the actuators' `write()`: called on the loop's thread and must complete without suspending
  (checked; one that suspends is a device fault). The simulated ones guard the shared `SimWorld`
  with its lock;
- a fault found on the loop's thread is latched there at once and reported (log, status, faults
  list) on the event loop's thread through `call_soon_threadsafe`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from octbot.clock import LOOP_PRIORITY, Clock, enter_realtime
from octbot.control.controller import ControlInput, Controller, ControlOutput
from octbot.hw.protocols import GalvoOffsets, ReferenceArm, Robot
from octbot.state import ControlStatus, DeviceHealth, SharedState, Stamped

log = logging.getLogger("octbot.loop")


@dataclass
class OperatorInputs:
    """What the operator (command line, console) sets; read by the loop every cycle. A withdrawal or
    an emergency stop is a change here, never a second code path."""

    armed: bool
    mode: str
    estop: bool = False
    fault: str | None = None
    # written from the event loop's thread (commands) and the control loop's (a fault it latches):
    # every change, and the loop's read, under this lock, so no check-then-set interleaves
    _lock: threading.Lock = field(
        default_factory=threading.Lock, init=False, repr=False, compare=False
    )

    def arm(self) -> None:
        with self._lock:
            if self.estop:
                raise ValueError("emergency stop is latched: reset it before arming")
            if self.fault is not None:
                raise ValueError(
                    f"a fault is latched ({self.fault}): arming does nothing until it is cleared "
                    "(clear-fault)"
                )
            self.armed = True

    def latch_fault(self, message: str) -> None:
        """A fault withdraws and disarms: clearing it later does not re-arm by itself."""
        with self._lock:
            if self.fault is None:
                self.fault = message
            self.armed = False

    def clear_fault(self) -> None:
        with self._lock:
            self.fault = None

    def set_mode(self, mode: str) -> None:
        with self._lock:
            self.mode = mode

    def withdraw(self) -> None:
        with self._lock:
            self.armed = False

    def emergency_stop(self) -> None:
        with self._lock:
            self.estop = True
            self.armed = False

    def reset_estop(self) -> None:
        with self._lock:
            self.estop = False

    def read(self) -> tuple[bool, str, str | None]:
        """(armed and no emergency stop, mode, fault), as one consistent reading."""
        with self._lock:
            return self.armed and not self.estop, self.mode, self.fault


class _Ring:
    """A preallocated ring of floats (no allocation on the control path)."""

    def __init__(self, size: int) -> None:
        self.data = np.zeros(size)
        self.n = 0

    def add(self, v: float) -> None:
        self.data[self.n % len(self.data)] = v
        self.n += 1

    def values(self) -> np.ndarray:
        return self.data[: min(self.n, len(self.data))]


@dataclass
class LoopStats:
    cycles: int = 0
    missed: int = 0
    step_errors: int = 0  # cycles whose controller step raised (held, fault latched)
    jitter_s: _Ring = field(default_factory=lambda: _Ring(1 << 16))
    step_s: _Ring = field(default_factory=lambda: _Ring(1 << 16))


def _stamped(slot_latest: Stamped | None) -> tuple[int, object] | None:  # type: ignore[type-arg]
    return None if slot_latest is None else (slot_latest.seq, slot_latest.sample)


def snapshot(
    state: SharedState, t_s: float, ops: OperatorInputs, late_s: float = 0.0
) -> ControlInput:
    armed, mode, fault = ops.read()
    return ControlInput(
        t_s=t_s,
        robot=state.robot.get(),
        eye=(_stamped(state.eye_left.latest), _stamped(state.eye_right.latest)),  # type: ignore[arg-type]
        pupil=_stamped(state.pupil.latest),  # type: ignore[arg-type]
        armed=armed,
        mode=mode,
        fault=fault,
        loop_late_s=late_s,
        apex=_stamped(state.apex.latest),  # type: ignore[arg-type]
    )


def _complete(coro: Coroutine[Any, Any, Any]) -> Any:
    """Run a device's `write()` coroutine to its end on this thread, without an event loop: it
    must not suspend (the control loop's thread has no loop to wait on)."""
    try:
        coro.send(None)
    except StopIteration as done:
        return done.value
    coro.close()
    raise RuntimeError("its write() waited; on the control loop's thread a write must not suspend")


class Pacer:
    """Absolute deadlines t0 + k·dt: counts the whole periods overslept as missed and skips them,
    and keeps the wake-up jitter. Shared by the control loop (on the asyncio loop or its thread)
    and the benchmark's bare loop, so both pace alike."""

    def __init__(self, period_s: float, stats: LoopStats, t0: float) -> None:
        self.period_s = period_s
        self.stats = stats
        self.t0 = t0
        self.k = 0

    @property
    def deadline(self) -> float:
        return self.t0 + self.k * self.period_s

    def woke(self, now: float) -> float:
        """The loop woke at `now` for `deadline`: count what it missed; returns how late it is."""
        period, stats = self.period_s, self.stats
        deadline = self.t0 + self.k * period
        late = now - deadline
        if late >= period:
            # whole periods overslept are missed cycles: skip them rather than run back to back
            skipped = math.floor(late / period)
            stats.missed += skipped
            self.k += skipped
            deadline = self.t0 + self.k * period
        stats.jitter_s.add(now - deadline)
        return late

    def done(self) -> None:
        self.stats.cycles += 1
        self.k += 1


# the event loop's thread steps aside this long before each deadline: long enough for it to finish
# the batch of callbacks it is in (measured, 10 s runs side by side: 0.6 ms left p99 0.07–0.29 ms
# and 0–4 missed cycles, 0.9 ms p99 0.04–0.22 ms and none, for 5 % more of its time)
STEP_ASIDE_LEAD_S = 0.0009


class StepAside:
    """The event loop's thread steps aside for each cycle of the loop's thread: from just before
    the deadline until the cycle's commands have left it blocks, the GIL released, so the loop's
    thread does not wait for the GIL behind the other tasks' callbacks (measured: that wait, up to
    the 0.5 ms switch interval, was most of what was left of the loop's lateness once it had a
    thread of its own). Bounded: it steps aside for one period at most, and a loop that has
    stopped releases it for good. Costs the event loop 25–30 % of its time (`held_s`).

    The daemon's other threads that take the GIL often (the OCT engine's pipe threads) hold back
    for the cycle too (`wait_clear`): each of their system calls hands the GIL over and takes it
    back within the switch interval, in the middle of the loop's cycle (traced: they handed the
    GIL back to the loop's thread in a third of its late cycles). Never the watchdog: it must run
    when the cycle does not end."""

    def __init__(self, loop: asyncio.AbstractEventLoop, timeout_s: float) -> None:
        self._loop = loop
        self._cv = threading.Condition()
        self._done_k = -1
        self._queued = False  # set by the loop's thread, cleared by the event loop's
        self._queued_at_s = 0.0  # time.monotonic() of the request still queued
        self._in_cycle = False  # from the request to the cycle's end (the loop's thread)
        self.timeout_s = timeout_s
        self.held_s = 0.0  # how long the event loop's thread has stepped aside in all

    def request(self, k: int) -> None:
        """(The loop's thread) ask the event loop to step aside until cycle `k` is done."""
        self._in_cycle = True
        if not self._queued:
            self._queued_at_s = time.monotonic()
            self._queued = True
            _call_soon(self._loop, self._step_aside, k)

    def event_loop_delay_s(self) -> float:
        """How long the event loop's thread has not got round to a request (0 when it has): the
        time its tasks, the devices' feedback among them, have been held up."""
        return time.monotonic() - self._queued_at_s if self._queued else 0.0

    def done(self, k: int) -> None:
        """(The loop's thread) cycle `k` and those before it are done."""
        with self._cv:
            self._done_k = k
            self._in_cycle = False
            self._cv.notify_all()

    def close(self) -> None:
        self.done(1 << 62)

    def wait_clear(self, timeout_s: float) -> None:
        """(Another thread) wait, the GIL released, while a cycle is in progress: at most
        `timeout_s`."""
        if self._in_cycle:
            with self._cv:
                self._cv.wait_for(lambda: not self._in_cycle, timeout_s)

    def _step_aside(self, k: int) -> None:
        self._queued = False
        t0 = time.monotonic()
        with self._cv:
            self._cv.wait_for(lambda: self._done_k >= k, self.timeout_s)
        self.held_s += time.monotonic() - t0


async def run_paced_thread(
    clock: Any,
    period_s: float,
    stats: LoopStats,
    cycle: Callable[[float, float], None],
    *,
    stop: threading.Event,
    realtime: bool,
    name: str,
    started: Callable[[str, StepAside], None] = lambda status, aside: None,
    seconds: float | None = None,
) -> None:
    """Pace `cycle(now, late)` on absolute deadlines on a thread of its own (SCHED_FIFO where asked
    for and permitted), with the event loop stepping aside for each cycle; until `stop` is set,
    `seconds` have passed, or `cycle` raises (which this coroutine then raises). Cancelling it
    stops and joins the thread. The control loop's and the benchmark's bare loop's one pacing."""
    loop = asyncio.get_running_loop()
    ended: asyncio.Future[None] = loop.create_future()
    aside = StepAside(loop, period_s)

    def body() -> None:
        try:
            started(enter_realtime(LOOP_PRIORITY) if realtime else "off", aside)
            pacer = Pacer(period_s, stats, clock.now())
            end = math.inf if seconds is None else pacer.t0 + seconds
            while not stop.is_set() and pacer.deadline < end:
                deadline = pacer.deadline
                clock.wait_until(deadline - STEP_ASIDE_LEAD_S, spin=False)
                aside.request(pacer.k)
                clock.wait_until(deadline)
                now = clock.now()
                late = pacer.woke(now)
                # feedback that aged while the event loop (which receives it) was held up is our
                # delay, not the robot's; bounded by the watchdog's limit (`cycle` is told how
                # late, the fault policy decides)
                cycle(now, max(late, aside.event_loop_delay_s()))
                aside.done(pacer.k)
                pacer.done()
        except BaseException as exc:  # handed to the task, which re-raises it
            _call_soon(loop, _settle, ended, exc)
        else:
            _call_soon(loop, _settle, ended, None)
        finally:
            aside.close()

    thread = threading.Thread(target=body, name=name, daemon=True)
    thread.start()
    try:
        await ended
    finally:
        stop.set()
        thread.join(timeout=1.0)  # it sees `stop` within a period


async def bare_loop(
    clock: Any, period_s: float, seconds: float, realtime: bool = False
) -> tuple[LoopStats, str, float]:
    """The control loop's real-time pacing with nothing in it (the benchmark's baseline): the same
    thread, priority and stepping aside, no work. Returns the stats, the real-time status and the
    time the event loop stepped aside."""
    stats = LoopStats()
    got: list[Any] = ["off", None]

    def started(status: str, aside: StepAside) -> None:
        got[:] = [status, aside]

    await run_paced_thread(clock, period_s, stats, lambda now, late: None,
                           stop=threading.Event(), realtime=realtime, name="octbot-control-bare",
                           started=started, seconds=seconds)
    return stats, got[0], 0.0 if got[1] is None else got[1].held_s


class ControlLoop:
    def __init__(
        self,
        clock: Clock,
        state: SharedState,
        controller: Controller,
        ops: OperatorInputs,
        robot: Robot,
        galvo: GalvoOffsets,
        stage: ReferenceArm,
        realtime: bool = False,
    ) -> None:
        self.clock = clock
        self.state = state
        self.controller = controller
        self.ops = ops
        self.robot = robot
        self.galvo = galvo
        self.stage = stage
        self.period_s = controller.cfg.control.period_s
        self.stats = LoopStats()
        self.last: ControlOutput | None = None
        self.on_fault: Callable[[str], None] = lambda message: None
        self.last_command_s: float | None = None  # time.monotonic() after the last command left
        self.lock = threading.Lock()  # the controller: this loop's step vs the operator's clear
        self.realtime_requested = realtime  # SCHED_FIFO for the loop's thread (daemon.realtime)
        # what the loop runs under: "asyncio task" (virtual time), "SCHED_FIFO 50", "off" (not
        # asked for), or "not in effect: ..." (asked for, not permitted)
        self.realtime = "asyncio task" if not getattr(clock, "thread_safe", False) else "starting"
        self.aside: StepAside | None = None  # the event loop stepping aside (its own thread)
        self._report: Callable[[str], None] = self._report_here
        self._health: tuple[DeviceHealth, ...] = ()  # state.health's entries, as last copied
        # the recorder's tap (record/recorder.py `Recorder.step`): every step's input, output,
        # published status and whether it was held, on the loop's thread; it must not wait (a
        # deque append). None: no recording.
        self.tap: Callable[[ControlInput, ControlOutput | None, ControlStatus | None, bool],
                           None] | None = None
        self._inp: ControlInput | None = None  # the step's snapshot, for the tap
        self._held = False

    def wait_clear(self) -> None:
        """For the daemon's other GIL-taking threads (not the watchdog): wait while a cycle is in
        progress on the loop's thread (at most a period; nothing in virtual time)."""
        aside = self.aside
        if aside is not None:
            aside.wait_clear(self.period_s)

    def _report_here(self, message: str) -> None:
        self.on_fault(message)

    async def _write(self, device: Robot | GalvoOffsets | ReferenceArm, value: Any) -> None:
        """A write that fails is a device fault (reported, and the rig withdraws), not the end of
        the loop: the other actuators still need their commands."""
        try:
            await device.write(value)
        except Exception as exc:  # a driver may raise anything on a broken link
            self._report(f"{device.name} write failed: {exc}")

    def _write_now(self, device: Robot | GalvoOffsets | ReferenceArm, value: Any) -> None:
        """`_write` on the loop's own thread."""
        try:
            _complete(device.write(value))
        except Exception as exc:
            self._report(f"{device.name} write failed: {exc}")

    def _step(self, now: float, late_s: float) -> ControlOutput | None:
        """The controller's cycle, which nothing may turn into the end of the loop."""
        with self.lock:
            return self._step_locked(now, late_s)

    def _step_locked(self, now: float, late_s: float) -> ControlOutput | None:
        if self.ops.fault is None:
            # a device that says it cannot be used now (EGM: motors off; a stage rejecting its
            # moves): latched like any fault, so the next cycle withdraws. The devices are added
            # at start-up (by the event loop's thread): the tuple is copied again only when their
            # number changes (tuple() copies the dict in one step under the GIL), not every cycle.
            health = self.state.health
            if len(health) != len(self._health):
                self._health = tuple(health.values())
            for h in self._health:
                if h.fault is not None:
                    message = f"{h.name}: {h.fault}"
                    self._report(message)
                    self.ops.latch_fault(message)
                    break
        self._inp, self._held = None, False
        try:
            self._inp = inp = snapshot(self.state, now, self.ops, late_s)
            out = self.controller.run_step(inp)
        except Exception as exc:  # a bug, or a library raising where it should return
            self.stats.step_errors += 1
            self._held = True
            message = f"controller step failed: {type(exc).__name__}: {exc}"
            if self.ops.fault is None:
                log.exception("%s — holding the last safe command", message)
                self._report(message)
            self.ops.latch_fault(message)
            try:
                return self.controller.hold(now, self.ops.fault or message, self.ops.mode)
            except Exception:  # nothing safe to compute: send nothing; the watchdog stops the robot
                log.exception("holding the last command failed too")
                return None
        if out is not None and out.fault is not None and out.fault != self.ops.fault:
            self._report(out.fault)  # a fault the controller latched itself (robot feedback)
            self.ops.latch_fault(out.fault)
        if (
            out is not None
            and out.withdrawal is not None
            and not self.controller.cfg.behaviour.auto_reapproach
        ):
            # a withdrawal for the patient's behaviour is a disarm: the operator arms again
            self.ops.withdraw()
        return out

    def _publish(self, out: ControlOutput, now: float) -> ControlStatus:
        cmd = out.command
        self.last_command_s = time.monotonic()
        status = ControlStatus(
            t_s=now,
            state=out.state.value,
            mode=out.mode,
            armed=out.armed,
            aligned=out.aligned,
            fault=out.fault,
            robot_command_mm=cmd.robot_mm,
            galvo_offset_mm=cmd.galvo_mm,
            stage_mm=cmd.stage_mm,
            error_mm=out.error_mm,
            interventions=self.controller.supervisor.interventions,
            overruns=self.stats.missed,
            planner_errors=self.controller.planner_errors,
            hold=out.hold,
            withdrawal=out.withdrawal,
        )
        self.state.control.put(status, now)
        return status

    def _tap(self, out: ControlOutput | None, status: ControlStatus | None) -> None:
        tap, inp = self.tap, self._inp
        if tap is not None and inp is not None:
            try:
                tap(inp, out, status, self._held)
            except Exception:  # the recording is no safety path: it stops, the loop goes on
                self.tap = None
                log.exception("the recorder's tap failed: steps are no longer recorded")

    async def run(self) -> None:
        """Run until cancelled: on the clock's own thread where it has one, else on this loop."""
        if getattr(self.clock, "thread_safe", False):
            await self._run_on_thread()
        else:
            await self._run_on_loop()

    async def _run_on_loop(self) -> None:
        clock = self.clock
        stats = self.stats
        pacer = Pacer(self.period_s, stats, clock.now())
        while True:
            await clock.sleep_until(pacer.deadline, precise=True)
            now = clock.now()
            late = pacer.woke(now)
            w0 = time.perf_counter()
            out = self._step(now, late)
            stats.step_s.add(time.perf_counter() - w0)
            status = None
            if out is not None:
                self.last = out
                cmd = out.command
                await self._write(self.robot, cmd.robot_mm)
                await self._write(self.galvo, cmd.galvo_mm)
                await self._write(self.stage, cmd.stage_mm)
                status = self._publish(out, now)
            self._tap(out, status)
            pacer.done()

    async def _run_on_thread(self) -> None:
        """On the loop's own thread (`run_paced_thread`); cancelling this task stops and joins it.
        The task ends with the thread's exception if the thread dies (the daemon halts the
        robot)."""
        loop = asyncio.get_running_loop()

        def report(message: str) -> None:
            self.ops.latch_fault(message)  # at once: the next cycle already withdraws
            _call_soon(loop, self.on_fault, message)  # logs, status, faults: the event loop

        def started(status: str, aside: StepAside) -> None:
            self.realtime = status
            self.aside = aside
            if self.realtime_requested and not status.startswith("SCHED_FIFO"):
                log.warning("daemon.realtime: %s; the control loop runs at the normal priority",
                            status)

        self._report = report
        await run_paced_thread(self.clock, self.period_s, self.stats, self._cycle_here,
                               stop=threading.Event(), realtime=self.realtime_requested,
                               name="octbot-control", started=started)

    def _cycle_here(self, now: float, late: float) -> None:
        """One cycle on the loop's own thread: as `_run_on_loop`'s, the writes made at once."""
        w0 = time.perf_counter()
        out = self._step(now, late)
        self.stats.step_s.add(time.perf_counter() - w0)
        status = None
        if out is not None:
            self.last = out
            cmd = out.command
            self._write_now(self.robot, cmd.robot_mm)
            self._write_now(self.galvo, cmd.galvo_mm)
            self._write_now(self.stage, cmd.stage_mm)
            status = self._publish(out, now)
        self._tap(out, status)


def _call_soon(loop: asyncio.AbstractEventLoop, fn: Callable[..., Any], *args: Any) -> None:
    """`call_soon_threadsafe`, which a loop that has closed (shutdown) refuses: then nothing."""
    with contextlib.suppress(RuntimeError):
        loop.call_soon_threadsafe(fn, *args)


def _settle(fut: asyncio.Future[None], exc: BaseException | None) -> None:
    if fut.done():
        return
    if exc is None:
        fut.set_result(None)
    else:
        fut.set_exception(exc)
