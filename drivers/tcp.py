"""TCP link helpers shared by the adapters that talk to a controller over a socket
(UR RTDE and dashboard, Denso b-CAP): one place that turns socket errors into our typed errors."""
from __future__ import annotations

import socket

from .errors import DeviceTimeout, Disconnected


def connect_tcp(host: str, port: int, timeout: float, what: str, device: str | None,
                nodelay: bool = False) -> socket.socket:
    """Open a TCP connection; a timeout becomes DeviceTimeout, any other OSError Disconnected,
    both naming `what` (e.g. "b-CAP") and the address."""
    try:
        s = socket.create_connection((host, port), timeout=timeout)
    except socket.timeout:
        raise DeviceTimeout(f"{what} connect to {host}:{port} timed out", device=device) from None
    except OSError as e:
        raise Disconnected(f"{what} connect to {host}:{port}: {e}", device=device) from None
    if nodelay:
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def close_quietly(sock: socket.socket | None, shutdown: bool = False) -> None:
    """Close a socket that may already be dead (closing never raises)."""
    if sock is None:
        return
    if shutdown:
        try:
            sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
    try:
        sock.close()
    except OSError:
        pass
