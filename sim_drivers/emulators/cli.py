"""`cell emulate`: serve an arm emulator for protocol work without a robot.

    cell emulate ur    [--host 127.0.0.1] [--rtde-port 30004] [--dashboard-port 29999]
                       [--script-port 30002] [--seconds S] [--surface-z Z]
    cell emulate denso [--host 127.0.0.1] [--bcap-port 5007] [--seconds S] [--surface-z Z]

The emulator is backed by the kinematic arm (sim_drivers/emulators/kinematic_arm.py) stepped in
real time. Point a cell config's `ur.rtde` / `denso.bcap` adapter (or any RTDE / b-CAP client) at
it. Port 0 picks a free port; the ports in use are printed. `--seconds 0` (the default) serves
until Ctrl-C.
"""
from __future__ import annotations

import argparse
import time


def add_subcommand(subparsers) -> None:
    p = subparsers.add_parser("emulate", help="serve a UR or Denso arm emulator",
                              description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("arm", choices=["ur", "denso"])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--rtde-port", type=int, default=30004)
    p.add_argument("--dashboard-port", type=int, default=29999)
    p.add_argument("--script-port", type=int, default=30002)
    p.add_argument("--bcap-port", type=int, default=5007)
    p.add_argument("--seconds", type=float, default=0.0, help="serve this long (0: until Ctrl-C)")
    p.add_argument("--surface-z", type=float, default=None,
                   help="height (m) of a contact surface for guarded moves (default: none)")
    p.set_defaults(func=run)


def run(args) -> int:
    from .kinematic_arm import KinematicArm
    from .realtime import RealTimeDriver

    arm = KinematicArm(surface_z=args.surface_z)
    drv = RealTimeDriver(500.0)
    drv.add_stepper(arm.step)
    drv.start()
    try:
        if args.arm == "ur":
            from .ur_emulator import URControllerEmulator
            try:
                emu = URControllerEmulator(arm, drv.lock, host=args.host,
                                           rtde_port=args.rtde_port,
                                           dashboard_port=args.dashboard_port,
                                           script_port=args.script_port)
            except OSError as e:
                print(f"cell emulate: cannot open the UR ports on {args.host}: {e}")
                return 2
            print(f"UR emulator on {args.host}: RTDE {emu.rtde_port}, dashboard "
                  f"{emu.dashboard_port}, secondary (script) {emu.script_port}", flush=True)
        else:
            from .bcap_emulator import BCAPEmulator
            try:
                emu = BCAPEmulator(arm, drv.lock, host=args.host, port=args.bcap_port)
            except OSError as e:
                print(f"cell emulate: cannot open b-CAP port {args.bcap_port} on {args.host}: {e}")
                return 2
            print(f"b-CAP emulator on {args.host}:{emu.port}", flush=True)
        try:
            t_end = time.monotonic() + args.seconds if args.seconds > 0 else None
            while t_end is None or time.monotonic() < t_end:
                time.sleep(0.1)
        except KeyboardInterrupt:
            pass
        finally:
            emu.close()
    finally:
        drv.close()
    return 0
