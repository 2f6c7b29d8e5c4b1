"""Protocol-level fault hooks shared by every emulator (the fault-injection issue drives these).

One `FaultHooks` object per emulator; set its fields from a test or a fault campaign:
- `delay_s`: every reply is held back this long (a slow or overloaded device)
- `silent`: requests are read and never answered (a hung device, an unplugged cable on a bus)
- `corrupt`: how many of the next replies are corrupted on the wire (-1: all of them)
- `fault_code`: the device reports this fault in its own protocol (Modbus exception code, Hand-E
  gFLT, Net F/T status bits, CAN status word), None for healthy
- `drop()`: close every open connection now (TCP) / stop answering one stream (UDP, CAN)
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Callable


@dataclass
class FaultHooks:
    delay_s: float = 0.0
    silent: bool = False
    corrupt: int = 0
    fault_code: int | None = None
    _droppers: list[Callable[[], None]] = field(default_factory=list, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def take_corrupt(self) -> bool:
        """True if this reply must be corrupted (consumes one from the count)."""
        with self._lock:
            if self.corrupt == 0:
                return False
            if self.corrupt > 0:
                self.corrupt -= 1
            return True

    def on_drop(self, fn: Callable[[], None]) -> None:
        self._droppers.append(fn)

    def drop(self) -> None:
        for fn in list(self._droppers):
            fn()

    def clear(self) -> None:
        self.delay_s, self.silent, self.corrupt, self.fault_code = 0.0, False, 0, None


def corrupt_bytes(data: bytes) -> bytes:
    """Flip bits in the last byte (CRC / last data byte) and the middle one: any checksum or
    length check on the receiving side must catch it."""
    if not data:
        return data
    b = bytearray(data)
    b[-1] ^= 0xA5
    b[len(b) // 2] ^= 0x5A
    return bytes(b)
