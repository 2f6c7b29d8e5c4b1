"""Driver benchmarks on loopback: F/T streaming rates, Modbus round trip, GelSight pipeline; plus the
arm protocol figures from bench/drivers_arm.py (RTDE, b-CAP) when that module exists.

    .venv/bin/python -m bench.drivers [--seconds 3] [--rt-priority 10] [--out bench/results/drivers.json]

Merges its keys into the figures file (other keys already there are kept):
  ft_udp_rate_hz        Net F/T RDT samples per second received by the adapter, emulator at 1 kHz
  ft_udp_missed         RDT sequence gaps (lost datagrams) during that window
  ft_can_rate_hz        ATI CAN OEM READ_SG round trips per second on python-can's virtual bus,
                        adapter polling at 1 kHz
  modbus_rtt_p50_ms / modbus_rtt_p99_ms   FC04 read of one register, pymodbus client <-> pymodbus
                        server (our vacuum coupler emulator) over TCP loopback
  hande_rtt_p50_ms      FC04 status read of the Hand-E emulator, RTU framing over TCP
  gelsight_frame_ms_p50 height map from one 320x240 frame (photometric model + Poisson)
  gelsight_contact_rmse_mm / gelsight_peak_error_mm   reconstruction error on held-out
                        simulated ball presses (model calibrated on 40 others)
  gelsight_autolabel_*  the same for a model fitted on 40 presses of one 3 mm ball labelled
                        from the images alone (ball centre and depth found by fit_ball_press),
                        the route a real sensor's calibration takes
The machine's load matters (figures are from whatever else runs): the file records the load
average next to the figures.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parent / "results" / "drivers.json"


def bench_ft_udp(seconds: float) -> dict:
    from drivers.ati_ft import NetFTOptions, NetFTSensor
    from sim_drivers.emulators.ati_ft_emulator import NetFTEmulator, SimpleFTBackend

    emu = NetFTEmulator(SimpleFTBackend(load=(0, 0, -10, 0, 0, 0)), rate_hz=1000.0).start()
    s = NetFTSensor("ft", NetFTOptions(host="127.0.0.1", port=emu.port))
    try:
        s.connect()
        time.sleep(0.3)
        n0, m0, t0 = s.samples.received, s.samples.missed, time.monotonic()
        time.sleep(seconds)
        n1, m1, t1 = s.samples.received, s.samples.missed, time.monotonic()
    finally:
        s.close()
        emu.stop()
    return {"ft_udp_rate_hz": round((n1 - n0) / (t1 - t0), 1), "ft_udp_missed": int(m1 - m0)}


def bench_ft_can(seconds: float) -> dict:
    from drivers.ati_ft import AtiCanOptions, AtiCanSensor
    from sim_drivers.emulators.ati_ft_emulator import AtiCanEmulator, SimpleFTBackend

    emu = AtiCanEmulator(SimpleFTBackend(load=(0, 0, -10, 0, 0, 0)), channel="bench-ati").start()
    s = AtiCanSensor("ftcan", AtiCanOptions(interface="virtual", channel="bench-ati",
                                            rate_hz=1000.0))
    try:
        s.connect()
        time.sleep(0.3)
        n0, t0 = s.samples.received, time.monotonic()
        time.sleep(seconds)
        n1, t1 = s.samples.received, time.monotonic()
    finally:
        s.close()
        emu.stop()
    return {"ft_can_rate_hz": round((n1 - n0) / (t1 - t0), 1)}


def _rtt(fn, n: int) -> np.ndarray:
    for _ in range(20):
        fn()
    out = np.empty(n)
    for i in range(n):
        t = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t
    return out * 1e3


def bench_modbus(n: int) -> dict:
    from drivers.modbus_vacuum import ModbusVacuum, ModbusVacuumOptions
    from drivers.robotiq_hande import HandEOptions, RobotiqHandE
    from sim_drivers.emulators.hande_emulator import hande_emulator
    from sim_drivers.emulators.modbus_io_emulator import vacuum_emulator

    emu = vacuum_emulator().start()
    vac = ModbusVacuum("vacuum", ModbusVacuumOptions(port=emu.port))
    try:
        vac.connect()
        rtt = _rtt(lambda: vac.link.read_registers(4, 0, 1), n)
    finally:
        vac.close()
        emu.stop()
    he = hande_emulator(activation_s=0.05).start()
    g = RobotiqHandE("gripper", HandEOptions(transport="rtu_over_tcp", port=he.port))
    try:
        g.connect()
        rtt_h = _rtt(g.read_status, n)
    finally:
        g.close()
        he.stop()
    return {"modbus_rtt_p50_ms": round(float(np.percentile(rtt, 50)), 3),
            "modbus_rtt_p99_ms": round(float(np.percentile(rtt, 99)), 3),
            "hande_rtt_p50_ms": round(float(np.percentile(rtt_h, 50)), 3)}


def bench_gelsight() -> dict:
    from drivers import photometric as ph

    model = ph.calibrate_on_renderer(40, seed=0)
    test = ph.render_presses(10, seed=1234)
    m = ph.evaluate(model, test)
    times = []
    for p in test:
        t = time.perf_counter()
        model.height_map(p.image)
        times.append((time.perf_counter() - t) * 1e3)
    # the real-sensor route: one 3 mm ball, presses labelled from the images alone
    from tactile import gelsight_sim as gs

    ref = gs.reference_image().astype(np.float64)
    imgs = [p.image for p in ph.render_presses(40, seed=2, radii_mm=(3.0,))]
    auto = ph.fit(ph.presses_from_images(imgs, ref, 3.0, gs.MM_PER_PIXEL), ref, gs.MM_PER_PIXEL)
    ma = ph.evaluate(auto, test)
    return {"gelsight_frame_ms_p50": round(float(np.median(times)), 2),
            "gelsight_contact_rmse_mm": round(m["contact_rmse_mm"], 4),
            "gelsight_peak_error_mm": round(m["peak_depth_error_mm"], 4),
            "gelsight_autolabel_contact_rmse_mm": round(ma["contact_rmse_mm"], 4),
            "gelsight_autolabel_peak_error_mm": round(ma["peak_depth_error_mm"], 4)}


def bench_arms(rt_priority: int = 10) -> tuple[dict, str | None]:
    """RTDE on the default scheduler (kept under rtde_default_scheduler) and, for the headline
    rtde_* figures, with the stream threads in SCHED_FIFO at `rt_priority` (as
    bench/drivers_arm.py does; 0: default scheduler only); b-CAP call latency."""
    try:
        from bench import drivers_arm
    except ImportError as e:
        return {}, f"bench/drivers_arm.py not available ({e}); rtde_* and bcap_* not measured"
    figures: dict = {}
    plain = drivers_arm.bench_rtde()
    if rt_priority:
        figures.update(drivers_arm.bench_rtde(rt_priority=rt_priority))
        figures["rtde_default_scheduler"] = plain
    else:
        figures.update(plain)
    figures.update(drivers_arm.bench_bcap())
    # the floor under the stream figures: how late a lone SCHED_FIFO thread wakes on this machine
    figures["rtde_host_wakeup"] = drivers_arm.bench_wakeup(10.0, rt_priority or None)
    return figures, None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="window per streaming rate")
    ap.add_argument("--rtt-samples", type=int, default=2000)
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--skip-arms", action="store_true")
    ap.add_argument("--rt-priority", type=int, default=10,
                    help="SCHED_FIFO priority of the RTDE stream threads for the headline run")
    args = ap.parse_args(argv)

    figures: dict = {}
    for name, fn in (("ft_udp", lambda: bench_ft_udp(args.seconds)),
                     ("ft_can", lambda: bench_ft_can(args.seconds)),
                     ("modbus", lambda: bench_modbus(args.rtt_samples)),
                     ("gelsight", bench_gelsight)):
        t = time.perf_counter()
        res = fn()
        figures.update(res)
        print(f"{name:9s} {json.dumps(res)}  ({time.perf_counter() - t:.1f} s)", flush=True)
    note = None
    if not args.skip_arms:
        arm, note = bench_arms(args.rt_priority)
        figures.update(arm)
        if arm:
            print(f"arms      {json.dumps(arm)}")
        if note:
            print(f"note: {note}")
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = None
    if not args.skip_arms and figures.get("rtde_rate_hz") is not None:
        # the rtde_* / bcap_* figures above come from this run, not from bench/drivers_arm.py
        figures["arm_bench_command"] = ("python -m bench.drivers (bench_arms: bench_rtde 10 s on "
                                        "the default scheduler and at SCHED_FIFO "
                                        f"{args.rt_priority}, bench_bcap 1000 calls, "
                                        "bench_wakeup 10 s)")
    meta = {"drivers_devices_machine": {"cpus": os.cpu_count(), "load_avg_1min": load,
                                        "python": platform.python_version(),
                                        "stream_window_s": args.seconds,
                                        "rtt_samples": args.rtt_samples,
                                        "arm_note": note}}
    old = {}
    if args.out.exists():
        try:
            old = json.loads(args.out.read_text())
        except json.JSONDecodeError:
            old = {}
    old.update(figures)
    old.update(meta)
    if figures.get("rtde_rate_hz") is not None:  # the arm figures are this run's: so is the load
        old.setdefault("machine", {}).update(
            {"cpus": os.cpu_count(), "python": platform.python_version(),
             "load_avg_at_arm_bench": [round(x, 2) for x in os.getloadavg()]})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(old, indent=2, sort_keys=True) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
