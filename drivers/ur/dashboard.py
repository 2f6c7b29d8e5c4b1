"""UR dashboard server client (TCP 29999, ASCII lines ending in "\\n").

Source: UR "Dashboard server" how-to (universal-robots.com, UR-DASH in protocols.md) for the
command set and the replies it quotes (`play` -> "Starting program", `stop` -> "Stopped", ...);
command names as ur_rtde's `dashboard_client.cpp` sends them. The replies we match for
`power on`, `brake release` and `unlock protective stop` ("Powering on", "Brake releasing",
"Protective stop releasing") and the greeting line are NOT verified (protocols.md: UNVERIFIED);
`EXPECTED` holds the reply prefixes and can be overridden per cell.
"""
from __future__ import annotations

import socket
import threading
import time

from drivers.tcp import close_quietly, connect_tcp
from drivers.errors import DeviceFault, DeviceTimeout, Disconnected, ProtocolError

DEFAULT_PORT = 29999

EXPECTED: dict[str, tuple[str, ...]] = {
    "power on": ("Powering on",),
    "power off": ("Powering off",),
    "brake release": ("Brake releasing",),
    "unlock protective stop": ("Protective stop releasing",),
    "close safety popup": ("closing safety popup", "Closing safety popup"),
    "play": ("Starting program",),
    "stop": ("Stopped",),
    "pause": ("Pausing program",),
}


class DashboardClient:
    def __init__(self, host: str, port: int = DEFAULT_PORT, timeout: float = 2.0,
                 device: str | None = None, max_line: int = 4096):
        self.host, self.port, self.timeout, self.device = host, port, timeout, device
        self.max_line = max_line
        self.greeting = ""
        self._sock: socket.socket | None = None
        self._buf = b""
        self._lock = threading.Lock()
        self.expected = dict(EXPECTED)

    def connect(self) -> None:
        self._sock = connect_tcp(self.host, self.port, self.timeout, "dashboard", self.device)
        self._buf = b""
        self.greeting = self._read_line("greeting")  # one line on connect (text unverified)

    def close(self) -> None:
        s, self._sock = self._sock, None
        close_quietly(s)

    def _read_line(self, what: str) -> str:
        deadline = time.monotonic() + self.timeout
        while b"\n" not in self._buf:
            if len(self._buf) > self.max_line:
                self.close()
                raise ProtocolError(f"dashboard {what}: line longer than {self.max_line} bytes",
                                    device=self.device)
            left = deadline - time.monotonic()
            if left <= 0 or self._sock is None:
                self.close()
                raise DeviceTimeout(f"dashboard {what}: no reply within {self.timeout:.1f} s",
                                    device=self.device)
            self._sock.settimeout(left)
            try:
                c = self._sock.recv(1024)
            except socket.timeout:
                continue
            except OSError as e:
                self.close()
                raise Disconnected(f"dashboard {what}: {e}", device=self.device) from None
            if not c:
                self.close()
                raise Disconnected(f"dashboard {what}: connection closed", device=self.device)
            self._buf += c
        line, _, self._buf = self._buf.partition(b"\n")
        try:
            return line.decode("utf-8").strip()
        except UnicodeDecodeError:
            self.close()
            raise ProtocolError(f"dashboard {what}: reply is not text",
                                device=self.device) from None

    def command(self, cmd: str) -> str:
        """Send one command, return its reply line (reconnects once if the link was closed)."""
        with self._lock:
            if self._sock is None:
                self.connect()
            try:
                self._sock.sendall((cmd + "\n").encode("utf-8"))  # type: ignore[union-attr]
            except OSError as e:
                self.close()
                raise Disconnected(f"dashboard {cmd!r}: {e}", device=self.device) from None
            return self._read_line(repr(cmd))

    def checked(self, cmd: str) -> str:
        """A command whose reply must start with one of `expected[cmd]`; DeviceFault otherwise."""
        reply = self.command(cmd)
        ok = self.expected.get(cmd)
        if ok and not any(reply.startswith(p) for p in ok):
            raise DeviceFault(f"dashboard {cmd!r} answered {reply!r}", device=self.device)
        return reply

    # --- named commands ----------------------------------------------------------------------
    def power_on(self) -> str:
        return self.checked("power on")

    def power_off(self) -> str:
        return self.checked("power off")

    def brake_release(self) -> str:
        return self.checked("brake release")

    def unlock_protective_stop(self) -> str:
        return self.checked("unlock protective stop")

    def play(self) -> str:
        return self.checked("play")

    def stop(self) -> str:
        return self.checked("stop")

    def robot_mode(self) -> str:
        """'Robotmode: RUNNING' -> 'RUNNING'."""
        reply = self.command("robotmode")
        if not reply.lower().startswith("robotmode:"):
            raise ProtocolError(f"dashboard robotmode answered {reply!r}", device=self.device)
        return reply.split(":", 1)[1].strip()

    def safety_status(self) -> str:
        reply = self.command("safetystatus")
        if ":" not in reply:
            raise ProtocolError(f"dashboard safetystatus answered {reply!r}", device=self.device)
        return reply.split(":", 1)[1].strip()

    def program_state(self) -> str:
        return self.command("programState")
