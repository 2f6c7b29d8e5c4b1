"""`cell probe`: bring-up check of one real device through its adapter.

    cell probe modbus.vacuum -o host=192.168.0.20 -o port=502
    cell probe ati.netft -o host=192.168.1.1 -o counts_source=tcp --seconds 2
    cell probe robotiq.hande -o transport=serial -o serial_port=/dev/ttyUSB0

Creates the adapter from the registry with the given options (each `-o key=value`, the value
parsed as YAML so numbers and lists work), connects, reads what the device kind offers (vacuum
state; F/T stream rate and mean wrench; gripper state; one tactile or depth capture), closes.
Prints one line per reading; a driver error is printed as `error: <kind>: <message>` with exit
code 2, a bad option as `error: options: ...` with exit code 1, never a traceback.
"""
from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np


def _parse_options(pairs: list[str]) -> dict[str, Any]:
    import yaml

    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"option {pair!r} is not key=value")
        out[key.strip()] = yaml.safe_load(value)
    return out


def _wait(job, timeout: float):
    end = time.monotonic() + timeout
    while job.poll().value == "running" and time.monotonic() < end:
        time.sleep(0.005)
    if job.poll().value == "running":
        job.cancel()
    return job


def probe(adapter: str, options: dict[str, Any], seconds: float = 1.0) -> list[str]:
    """Connect, read, close; returns the lines to print. Raises DriverError / ValueError."""
    from cell.clock import WallClock
    from drivers.registry import CellResources, create_device

    res = CellResources(WallClock())
    dev = create_device("probe", adapter, options, res)
    lines = [f"{adapter}: {type(dev).__name__} ({dev.kind})"]
    t0 = time.monotonic()
    dev.connect()
    lines.append(f"connected in {(time.monotonic() - t0) * 1e3:.1f} ms")
    try:
        if dev.kind == "vacuum":
            st = dev.state()
            lines.append(f"vacuum on={st.on} level={st.vacuum_level:.2f} kPa seal_ok={st.seal_ok}")
        elif dev.kind == "ft":
            t = dev.wrench().stamp
            time.sleep(seconds)
            samples = dev.samples_since(t)
            rate = len(samples) / seconds
            mean = np.mean([w.as_array() for w in samples], axis=0) if samples else np.zeros(6)
            lines.append(f"ft {rate:.1f} samples/s, mean F=({mean[0]:.3f}, {mean[1]:.3f}, "
                         f"{mean[2]:.3f}) N T=({mean[3]:.4f}, {mean[4]:.4f}, {mean[5]:.4f}) N m")
        elif dev.kind == "gripper":
            st = dev.state()
            lines.append(f"gripper width={st.width * 1e3:.1f} mm object={st.object_detected} "
                         f"moving={st.moving} fault={st.fault}")
        elif dev.kind in ("tactile", "camera"):
            job = _wait(dev.capture(), max(seconds, 5.0))
            if job.error is not None:
                raise job.error
            r = job.result
            if dev.kind == "tactile":
                lines.append(f"tactile frame {r.image.shape}, max indentation "
                             f"{float(r.height_map.max()):.3f} mm, {r.mm_per_pixel} mm/px")
            else:
                valid = float(np.mean(np.isfinite(r.depth)))
                lines.append(f"depth frame {r.depth.shape}, {valid * 100:.1f} % valid, "
                             f"fx={r.intrinsics.fx:.1f}")
        else:
            lines.append("(no reading defined for this kind)")
    finally:
        if dev.kind == "gripper":
            type(dev).close(dev)  # the lifecycle close, not "close the fingers"
        else:
            dev.close()
        res.close()
    return lines


def add_subcommand(subparsers) -> None:
    p = subparsers.add_parser("probe", help="connect one device through its adapter and read it",
                              description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("adapter", help="registry name, e.g. modbus.vacuum, ati.netft")
    p.add_argument("-o", "--option", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--seconds", type=float, default=1.0, help="F/T stream window")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from pydantic import ValidationError

    from drivers.errors import DriverError
    from drivers.registry import UnknownAdapter, available_adapters

    try:
        opts = _parse_options(args.option)
        lines = probe(args.adapter, opts, args.seconds)
    except UnknownAdapter:
        print(f"error: unknown adapter {args.adapter!r}; known: "
              f"{', '.join(sorted(available_adapters()))}")
        return 1
    except ValidationError as e:
        msgs = "; ".join(f"{'.'.join(map(str, err['loc']))}: {err['msg']}" for err in e.errors())
        print(f"error: options: {msgs}")
        return 1
    except ValueError as e:
        print(f"error: options: {e}")
        return 1
    except DriverError as e:
        print(f"error: {e.kind}: {e}")
        return 2
    for line in lines:
        print(line)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="probe")
    sub = ap.add_subparsers(dest="cmd", required=True)
    add_subcommand(sub)
    args = ap.parse_args(["probe", *(argv or [])])
    return args.func(args)


if __name__ == "__main__":
    import sys

    raise SystemExit(main(sys.argv[1:]))
