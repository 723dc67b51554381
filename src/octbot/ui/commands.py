"""The console's way to the daemon's one validated command path (`Daemon.command`).

A click arrives on viser's own thread. The command is run on the daemon's loop (between two control
cycles, as a command from the command line would be), and its ValueError text comes back to be
shown to the operator who clicked. A client that is not on this machine may be refused control
(`read_only_remote`): viser has no login, so anyone who can reach the port could otherwise steer
the robot.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import ipaddress
import logging
from collections.abc import Callable
from typing import Any

log = logging.getLogger("octbot.ui")

COMMAND_TIMEOUT_S = 2.0  # the loop runs a command within one cycle; this only guards a dead loop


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


def client_address(server: Any, client_id: int) -> str | None:
    """The remote IP of a connected viser client, or None if it cannot be told.

    viser (1.1) has no public API for it; its websocket server keeps the live `websockets`
    connection per client id, and that has `remote_address`. Any change there makes this None, which
    `is_loopback` treats as remote: a viser upgrade can lock remote control out, never open it
    (tests/test_ui_commands.py checks that a local browser is still seen as local)."""
    try:
        conn = server._websock_server._live_connections.get(client_id)
        addr = conn.remote_address if conn is not None else None
    except AttributeError:
        return None
    if isinstance(addr, tuple) and addr:
        return str(addr[0])
    return None


class CommandGate:
    """Runs operator commands on the daemon's loop; refuses remote clients when asked to."""

    def __init__(self, command: Callable[[str, str | None], None], read_only_remote: bool) -> None:
        self._command = command
        self.read_only_remote = read_only_remote
        self._loop: asyncio.AbstractEventLoop | None = None

    def attach(self, loop: asyncio.AbstractEventLoop | None) -> None:
        """The daemon's loop (None: the console has stopped, commands are refused)."""
        self._loop = loop

    def refusal(self, address: str | None) -> str | None:
        if self.read_only_remote and not is_loopback(address):
            return (
                f"read-only: control is accepted only from this machine (you are {address or '?'})"
            )
        return None

    def _start(
        self, name: str, value: str | None, address: str | None
    ) -> concurrent.futures.Future[None] | str:
        refused = self.refusal(address)
        if refused is not None:
            return refused
        loop = self._loop
        if loop is None or loop.is_closed():
            return "the daemon is not running"
        fut: concurrent.futures.Future[None] = concurrent.futures.Future()

        def run() -> None:
            if not fut.set_running_or_notify_cancel():
                return
            try:
                self._command(name, value)
            except Exception as exc:  # ValueError for bad input; anything else is reported too
                fut.set_exception(exc)
            else:
                fut.set_result(None)

        loop.call_soon_threadsafe(run)
        return fut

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

    def execute(
        self, name: str, value: str | None = None, address: str | None = "127.0.0.1"
    ) -> str | None:
        """Run a command from a thread other than the daemon's loop; returns the error text the
        operator should see, or None when it was accepted."""
        started = self._start(name, value, address)
        if isinstance(started, str):
            return started
        try:
            started.result(timeout=COMMAND_TIMEOUT_S)
        except concurrent.futures.TimeoutError:
            return f"'{name}' got no answer from the daemon within {COMMAND_TIMEOUT_S} s"
        except Exception:
            pass
        return self._outcome(name, started)

    async def submit(self, name: str, value: str | None, address: str | None) -> str | None:
        """`execute` for a coroutine on another loop (viser's): awaits without blocking it."""
        started = self._start(name, value, address)
        if isinstance(started, str):
            return started
        try:
            await asyncio.wait_for(asyncio.wrap_future(started), COMMAND_TIMEOUT_S)
        except TimeoutError:
            return f"'{name}' got no answer from the daemon within {COMMAND_TIMEOUT_S} s"
        except Exception:
            pass
        return self._outcome(name, started)
