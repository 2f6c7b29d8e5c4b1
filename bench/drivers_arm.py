"""Benchmarks of the arm protocols on loopback: the UR RTDE state stream and b-CAP call latency.

Each emulator runs in its own process (as a controller is its own machine), backed by the
kinematic arm stepped in real time; the client side is our real adapter code.

- `bench_rtde(seconds)`: URArm connects (RTDE negotiation, recipes, dashboard power-up, program
  upload), then the stream is recorded for `seconds`: achieved rate, p50/p99 of the arrival period
  and of its deviation from the median period (jitter), and missed packages counted two ways: by
  the program's per-cycle counter (an output register) and by the controller timestamp.
- `bench_bcap(calls)`: DensoArm connects, then `calls` Robot_Execute CurPos round trips; p50/p99.
- `bench_wakeup(seconds)`: the machine's floor: a lone SCHED_FIFO thread in its own process
  sleeping to a 2 ms schedule; how late it wakes, and the host's steal time (kept under
  `rtde_host_wakeup`). A missed RTDE package is a gap in the controller's timestamp / cycle
  counter, so only the emulator's sender can make one (TCP loses nothing; a late client reader
  shows as jitter): it skips the cycles it is more than `catch_up_cycles` (5) periods behind.

`python bench/drivers_arm.py [--seconds S] [--calls N] [--rt-priority P]` prints the figures and
merges rtde_rate_hz, rtde_jitter_p99_ms, rtde_missed_packages, bcap_call_p50_ms (and details) into
bench/results/drivers.json. The RTDE stream is measured twice: on the default scheduler
(`rtde_default_scheduler`) and, for the headline figures, with the stream threads (emulator
process, client reader) in SCHED_FIFO at priority P (drivers/rt.py; default 10, 0 = skip). bench/drivers.py (all devices) imports these two functions.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

RESULTS = ROOT / "bench" / "results" / "drivers.json"


def _serve(kind: str, conn, seconds: float, rt_priority: int | None = None) -> None:
    """Child process: real-time driver + kinematic arm + one emulator; send ports, then serve.
    With `rt_priority`, this thread goes to SCHED_FIFO first and every thread it starts inherits
    it (the stepper, the controller, the RTDE session), so none of them waits for the GIL behind
    a thread the fair scheduler has put aside."""
    sys.setswitchinterval(0.0005)  # let the 500 Hz controller thread in promptly
    from drivers.rt import set_thread_rt_priority
    rt_error = set_thread_rt_priority(rt_priority)
    from sim_drivers.emulators.kinematic_arm import KinematicArm
    from sim_drivers.emulators.realtime import RealTimeDriver
    arm = KinematicArm()
    drv = RealTimeDriver(500.0)
    drv.add_stepper(arm.step)
    drv.start()
    if kind == "ur":
        from sim_drivers.emulators.ur_emulator import URControllerEmulator
        emu = URControllerEmulator(arm, drv.lock, spin_s=0.0003)
        conn.send((emu.rtde_port, emu.dashboard_port, emu.script_port))
    else:
        from sim_drivers.emulators.bcap_emulator import BCAPEmulator
        emu = BCAPEmulator(arm, drv.lock)
        conn.send((emu.port,))
    conn.poll(seconds + 30.0)  # until the parent says stop (or a generous deadline)
    skipped = getattr(emu, "skipped_cycles", 0)
    sends = np.array(getattr(emu, "periods", [])[-int(seconds * 500):])
    emu.close()
    drv.close()
    info = {"emulator_skipped_cycles": skipped, "driver_overruns": drv.overruns,
            "emulator_rt_error": rt_error,
            # sent, but more than a period after the deadline (caught up, not missed)
            "emulator_late_cycles": getattr(emu, "late_cycles", 0),
            "emulator_max_late_ms": round(getattr(emu, "max_late_s", 0.0) * 1e3, 3),
            "driver_late_wakeups": drv.late_wakeups}
    if len(sends) > 2:  # the emulator's own send schedule, before the socket and the client
        dev = np.abs(np.diff(sends) - 1.0 / 500.0)
        info["emulator_send_jitter_p50_ms"] = round(float(np.percentile(dev, 50)) * 1e3, 4)
        info["emulator_send_jitter_p99_ms"] = round(float(np.percentile(dev, 99)) * 1e3, 4)
    conn.send(info)


def _start(kind: str, seconds: float, rt_priority: int | None = None):
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_serve, args=(kind, child, seconds, rt_priority), daemon=True)
    proc.start()
    if not parent.poll(30.0):
        proc.kill()
        raise RuntimeError(f"{kind} emulator did not start")
    return proc, parent, parent.recv()


def _stop(proc, pipe) -> dict:
    pipe.send("stop")
    info = pipe.recv() if pipe.poll(10.0) else {}
    proc.join(timeout=10.0)
    if proc.is_alive():
        proc.kill()
    return info


def bench_rtde(seconds: float = 10.0, rt_priority: int | None = None) -> dict:
    """The stream for `seconds`; `rt_priority`: SCHED_FIFO for the emulator's threads and the
    client's RTDE reader (drivers/rt.py), None: the default scheduler."""
    from drivers.ur.adapter import URArm, UROptions
    load = round(os.getloadavg()[0], 2)  # the machine's load next to the figures
    proc, pipe, (rtde_port, dash_port, script_port) = _start("ur", seconds, rt_priority)
    try:
        arm = URArm("ur", UROptions(host="127.0.0.1", rtde_port=rtde_port,
                                    dashboard_port=dash_port, script_port=script_port,
                                    rt_priority=rt_priority))
        arm.connect()
        time.sleep(0.5)  # settle after connect
        c = arm.client
        c.stats.arrivals.clear()
        c.stats.arrivals = type(c.stats.arrivals)(maxlen=int(seconds * 600) + 100)
        miss0, ts_miss0, n0 = arm.missed_cycles, c.stats.missed, c.stats.packages
        time.sleep(seconds)
        arr = np.array(c.stats.arrivals)
        missed = arm.missed_cycles - miss0
        ts_missed = c.stats.missed - ts_miss0
        n = c.stats.packages - n0
        err = c.error
        client_rt_error = c.rt_error
        arm.close()
    finally:
        info = _stop(proc, pipe)
    d = np.diff(arr)
    med = float(np.median(d))
    dev = np.abs(d - med)
    out = {
        "rtde_rate_hz": round(float((len(arr) - 1) / (arr[-1] - arr[0])), 2),
        "rtde_period_p50_ms": round(float(np.percentile(d, 50)) * 1e3, 4),
        "rtde_period_p99_ms": round(float(np.percentile(d, 99)) * 1e3, 4),
        "rtde_jitter_p50_ms": round(float(np.percentile(dev, 50)) * 1e3, 4),
        "rtde_jitter_p99_ms": round(float(np.percentile(dev, 99)) * 1e3, 4),
        "rtde_jitter_max_ms": round(float(dev.max()) * 1e3, 4),
        "rtde_missed_packages": int(missed),
        "rtde_missed_by_timestamp": int(ts_missed),
        "rtde_packages": int(n),
        "rtde_seconds": seconds,
        "rtde_stream_error": str(err) if err else None,
        "rtde_rt_priority": rt_priority, "rtde_client_rt_error": client_rt_error,
        "rtde_load_avg_1min": load,
        **{f"rtde_{k}": v for k, v in info.items()},
    }
    return out


def _wakeup_probe(conn, seconds: float, rt_priority: int | None) -> None:
    """Child process: one thread alone, in SCHED_FIFO if asked, sleeping to a 2 ms absolute
    schedule; how late it wakes and the host's steal time meanwhile (/proc/stat)."""
    from drivers.rt import set_thread_rt_priority
    err = set_thread_rt_priority(rt_priority)

    def steal() -> int:
        try:
            with open("/proc/stat") as f:
                return int(f.readline().split()[8])
        except (OSError, IndexError, ValueError):
            return -1
    s0 = steal()
    late = np.empty(int(seconds * 500))
    nxt = time.monotonic()
    for i in range(len(late)):
        nxt += 0.002
        d = nxt - time.monotonic()
        if d > 0:
            time.sleep(d)
        late[i] = time.monotonic() - nxt
    s1 = steal()
    conn.send({"rt_error": err, "late": late, "steal_s": (s1 - s0) / os.sysconf("SC_CLK_TCK")
               if s0 >= 0 and s1 >= 0 else None})


def bench_wakeup(seconds: float = 10.0, rt_priority: int | None = 10) -> dict:
    """The floor under every stream on this machine: a lone thread (own process, nothing else
    in it) sleeping to a 500 Hz absolute schedule, in SCHED_FIFO at `rt_priority`. Its late
    wake-ups are the scheduler's and the host's (a VM's vCPU taken away: steal time), not our
    code's; an RTDE cycle woken more than one period late is what used to be a missed package."""
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_wakeup_probe, args=(child, seconds, rt_priority), daemon=True)
    proc.start()
    res = parent.recv() if parent.poll(seconds + 30.0) else None
    proc.join(timeout=5.0)
    if res is None:
        return {"wakeup_probe_error": "no result"}
    late = res["late"] * 1e3
    return {"wakeup_late_p50_ms": round(float(np.percentile(late, 50)), 4),
            "wakeup_late_p99_ms": round(float(np.percentile(late, 99)), 4),
            "wakeup_late_max_ms": round(float(late.max()), 3),
            "wakeup_late_over_2ms": int((late > 2.0).sum()),
            "wakeup_seconds": seconds, "wakeup_rt_priority": rt_priority,
            "wakeup_rt_error": res["rt_error"], "wakeup_host_steal_s": res["steal_s"],
            "wakeup_load_avg_1min": round(os.getloadavg()[0], 2)}


def bench_bcap(calls: int = 1000) -> dict:
    from drivers.denso.adapter import DensoArm, DensoOptions
    proc, pipe, (port,) = _start("bcap", 60.0)
    try:
        arm = DensoArm("denso", DensoOptions(host="127.0.0.1", port=port))
        arm.connect()
        for _ in range(20):  # warm-up
            arm._exec("CurPos")
        lat = []
        for _ in range(calls):
            t = time.perf_counter()
            arm._exec("CurPos")
            lat.append(time.perf_counter() - t)
        arm.close()
    finally:
        _stop(proc, pipe)
    lat = np.array(lat) * 1e3
    return {"bcap_call_p50_ms": round(float(np.percentile(lat, 50)), 4),
            "bcap_call_p99_ms": round(float(np.percentile(lat, 99)), 4),
            "bcap_calls": calls}


def merge_results(figures: dict, path: Path = RESULTS) -> dict:
    path.parent.mkdir(parents=True, exist_ok=True)
    data = {}
    if path.exists():
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError:
            data = {}
    data.update(figures)
    data.setdefault("machine", {})
    data["machine"].update({"cpus": os.cpu_count(), "python": platform.python_version(),
                            "load_avg_at_arm_bench": [round(x, 2) for x in os.getloadavg()]})
    path.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
    return data


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="RTDE recording length (s)")
    ap.add_argument("--calls", type=int, default=1000, help="b-CAP round trips")
    ap.add_argument("--rt-priority", type=int, default=10,
                    help="SCHED_FIFO priority of the stream threads for the headline RTDE run "
                         "(0: default scheduler only)")
    a = ap.parse_args(argv)
    figs = {}
    # the stream on the default scheduler first, then (headline) with the stream threads in
    # SCHED_FIFO, as a robot PC runs them; both are kept
    plain = bench_rtde(a.seconds)
    if a.rt_priority:
        figs.update(bench_rtde(a.seconds, a.rt_priority))
        figs["rtde_default_scheduler"] = {k: v for k, v in plain.items()
                                          if k not in ("rtde_rt_priority",)}
    else:
        figs.update(plain)
    figs.update(bench_bcap(a.calls))
    figs["rtde_host_wakeup"] = bench_wakeup(a.seconds, a.rt_priority or None)
    figs["arm_bench_command"] = f"python bench/drivers_arm.py --seconds {a.seconds:g} " \
                                f"--calls {a.calls} --rt-priority {a.rt_priority}"
    for k, v in figs.items():
        print(f"{k:32s} {v}")
    goals = {"rtde_rate_hz >= 495": figs["rtde_rate_hz"] >= 495,
             "rtde_jitter_p99_ms < 1": figs["rtde_jitter_p99_ms"] < 1.0,
             "rtde_missed_packages == 0": figs["rtde_missed_packages"] == 0}
    for g, ok in goals.items():
        print(f"goal {g:28s} {'met' if ok else 'NOT met'}")
    merge_results(figs)
    print(f"wrote {RESULTS.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
