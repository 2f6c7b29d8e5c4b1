"""Small threaded TCP server used by the arm emulators: one accept thread, one thread per
connection, `drop_all()` for the drop-connection fault, `close()` that joins everything.
Loopback and ephemeral ports (port 0) by default, so parallel tests never collide."""
from __future__ import annotations

import socket
import threading
from typing import Callable


class TCPServer:
    def __init__(self, handler: Callable[[socket.socket], None], host: str = "127.0.0.1",
                 port: int = 0, name: str = "emulator"):
        self._handler = handler
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind((host, port))
        self._sock.listen(8)
        self._sock.settimeout(0.2)
        self.host, self.port = self._sock.getsockname()[:2]
        self.name = name
        self._conns: set[socket.socket] = set()
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._accept = threading.Thread(target=self._accept_loop, name=f"{name}-accept",
                                        daemon=True)
        self._accept.start()

    def _accept_loop(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._conns.add(conn)
            t = threading.Thread(target=self._serve, args=(conn,), name=f"{self.name}-conn",
                                 daemon=True)
            with self._lock:
                self._threads = [x for x in self._threads if x.is_alive()] + [t]
            t.start()

    def _serve(self, conn: socket.socket) -> None:
        try:
            self._handler(conn)
        except OSError:
            pass  # peer went away or we dropped it: normal for an emulator
        finally:
            with self._lock:
                self._conns.discard(conn)
            try:
                conn.close()
            except OSError:
                pass

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def connections(self) -> int:
        with self._lock:
            return len(self._conns)

    def drop_all(self) -> None:
        with self._lock:
            conns = list(self._conns)
        for c in conns:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            try:
                c.close()
            except OSError:
                pass

    def close(self) -> None:
        self._stop.set()
        try:
            self._sock.close()
        except OSError:
            pass
        self.drop_all()
        self._accept.join(timeout=1.0)
        with self._lock:
            threads = list(self._threads)
        for t in threads:
            t.join(timeout=1.0)
