"""The console's way to the daemon's one validated command path (`Daemon.command`).

A click arrives on viser's own thread. The command is run on the daemon's loop (between two control
cycles, as a command from the command line would be), and its ValueError text comes back to be
shown to the operator who clicked.

Who may do what (SPEC §5, "The console's door"; `door.py` finds out who a client is):
- STOP and Withdraw are accepted from every connected client, token or not, here or elsewhere:
  they only ever take the scanner away from the eye, and refusing them could keep it there.
- every other command needs the session's token (a client without it watches);
- with `read_only_remote`, it also needs a client on this machine (loopback): a token that leaked
  does not give control from elsewhere. Behind an SSH tunnel or a proxy every client is loopback,
  which is why the token, not the address, is the gate and this only an extra one.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import ipaddress
import logging
from collections.abc import Callable
from dataclasses import dataclass

log = logging.getLogger("octbot.ui")

COMMAND_TIMEOUT_S = 2.0  # the loop runs a command within one cycle; this only guards a dead loop
ALWAYS_ACCEPTED = frozenset({"stop", "withdraw"})  # safer for the patient from anyone, always


@dataclass(frozen=True)
class Caller:
    """A console client as the gate sees it: its IP (None: unknown) and whether its websocket
    handshake carried the session's token."""

    address: str | None
    token: bool


def is_loopback(address: str | None) -> bool:
    """True for 127.0.0.0/8, ::1 and IPv4-mapped loopback; False for anything else, including an
    address that could not be found (fail closed)."""
    if not address:
        return False
    try:
        ip = ipaddress.ip_address(address.split("%", 1)[0])
    except ValueError:
        return address == "localhost"
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return ip.is_loopback


class CommandGate:
    """Runs operator commands on the daemon's loop, for the clients allowed to send them."""

    def __init__(self, command: Callable[[str, str | None], None], read_only_remote: bool,
                 journal: Callable[[str, str | None, str, str | None], None] | None = None
                 ) -> None:
        self._command = command
        # every command and who sent it, with its outcome (the daemon's recording)
        self._journal = journal
        self.read_only_remote = read_only_remote
        self._loop: asyncio.AbstractEventLoop | None = None

    def attach(self, loop: asyncio.AbstractEventLoop | None) -> None:
        """The daemon's loop (None: the console has stopped, commands are refused)."""
        self._loop = loop

    def standing(self, caller: Caller) -> str | None:
        """Why `caller` may only watch, STOP and Withdraw; None when it has control."""
        if not caller.token:
            return (
                "watch-only: this browser has no session token (open the console URL printed "
                "at start-up, …/?token=…, to control); STOP and Withdraw work for everyone"
            )
        if self.read_only_remote and not is_loopback(caller.address):
            return (
                "read-only: control is accepted only from this machine "
                f"(you are {caller.address or '?'}); STOP and Withdraw work for everyone"
            )
        return None

    def refusal(self, name: str, caller: Caller) -> str | None:
        return None if name in ALWAYS_ACCEPTED else self.standing(caller)

    def _start(
        self, name: str, value: str | None, caller: Caller
    ) -> concurrent.futures.Future[None] | str:
        refused = self.refusal(name, caller)
        source = f"console {caller.address or 'unknown'} token={'yes' if caller.token else 'no'}"
        loop = self._loop
        if refused is not None:
            if loop is not None and not loop.is_closed() and self._journal is not None:
                loop.call_soon_threadsafe(self._journal, name, value, source, f"refused: {refused}")
            return refused
        if loop is None or loop.is_closed():
            return "the daemon is not running"
        fut: concurrent.futures.Future[None] = concurrent.futures.Future()

        def run() -> None:
            if not fut.set_running_or_notify_cancel():
                return
            try:
                self._command(name, value)
            except Exception as exc:  # ValueError for bad input; anything else is reported too
                self._log(name, value, source, f"{type(exc).__name__}: {exc}")
                fut.set_exception(exc)
            else:
                self._log(name, value, source, None)
                fut.set_result(None)

        loop.call_soon_threadsafe(run)
        return fut

    def _log(self, name: str, value: str | None, source: str, error: str | None) -> None:
        if self._journal is not None:
            try:
                self._journal(name, value, source, error)
            except Exception:  # the journal must not change the command's outcome
                log.exception("journaling the command %s failed", name)

    @staticmethod
    def _outcome(name: str, fut: concurrent.futures.Future[None]) -> str | None:
        exc = fut.exception()
        if exc is None:
            log.info("console command %s", name)
            return None
        if not isinstance(exc, ValueError):
            log.error("console command %s failed", name, exc_info=exc)
            return f"{type(exc).__name__}: {exc}"
        return str(exc)

    def execute(self, name: str, value: str | None, caller: Caller) -> str | None:
        """Run a command from a thread other than the daemon's loop; returns the error text the
        operator should see, or None when it was accepted."""
        started = self._start(name, value, caller)
        if isinstance(started, str):
            return started
        try:
            started.result(timeout=COMMAND_TIMEOUT_S)
        except concurrent.futures.TimeoutError:
            return f"'{name}' got no answer from the daemon within {COMMAND_TIMEOUT_S} s"
        except Exception:
            pass
        return self._outcome(name, started)

    async def submit(self, name: str, value: str | None, caller: Caller) -> str | None:
        """`execute` for a coroutine on another loop (viser's): awaits without blocking it."""
        started = self._start(name, value, caller)
        if isinstance(started, str):
            return started
        try:
            await asyncio.wait_for(asyncio.wrap_future(started), COMMAND_TIMEOUT_S)
        except TimeoutError:
            return f"'{name}' got no answer from the daemon within {COMMAND_TIMEOUT_S} s"
        except Exception:
            pass
        return self._outcome(name, started)
