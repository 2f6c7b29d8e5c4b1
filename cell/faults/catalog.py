"""The fault types a scenario may name: where each is injected and what detecting it looks like.

Three layers:
- `world`: a key in the simulator's `world.faults` dict, set while the fault is active (the sim
  devices and the scene read it: seal loss, F/T dropout and bias, part slip, flipper jam, e-stop);
- `device`: the injector's wrapper around a device changes what one driver call does or returns
  (relay stuck, F/T spike, camera frames, protective stop, disconnect, a hung device);
- `service`: the injector wraps an algorithm service of the run (the instance segmenter);
- `emulator`: the protocol emulator behind a hardware-in-the-loop adapter (`device.emulator.faults`,
  sim_drivers/emulators/faults.py FaultHooks) goes silent or slow: the real adapter's Modbus /
  CAN / RTDE / b-CAP client must time out.

`signature` is a regular expression matched against the journal events that behaviours and the
driver-layer monitors emit (`failure`, `fault`, `part_state`, `safety`): the first matching event
after the injection is its detection. It describes the *symptom* a correct cell must report, not
the injector's own bookkeeping, so a fault nobody notices stays undetected.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

Layer = Literal["world", "device", "service", "emulator"]


@dataclass(frozen=True)
class FaultType:
    name: str
    layer: Layer
    device_kind: str | None          # interface kind the target device must have (device layer)
    doc: str
    signature: str                   # regex over "kind error_kind [device] reason message"
    default_duration_s: float | None = 1.0   # world/device faults: active this long (None: until run end)
    params: dict = field(default_factory=dict)  # name -> (default, doc)


FAULT_TYPES: dict[str, FaultType] = {t.name: t for t in [
    FaultType("vacuum_seal_loss", "world", "vacuum",
              "the cup leaks (torn lip, powder under the lip): the seal cannot hold",
              r"no vacuum seal|dropped while lifting|lost from the cup|part_state (lost|dropped)|vacuum lost",
              1.0),
    FaultType("vacuum_relay_stuck_off", "device", "vacuum",
              "the vacuum generator's relay does not close: set_vacuum(True) has no effect",
              r"no vacuum seal|dropped while lifting|lost from the cup|vacuum lost", 3.0),
    FaultType("vacuum_relay_stuck_on", "device", "vacuum",
              "the relay does not open: set_vacuum(False) has no effect (the part is not released)",
              r"vacuum release not within", 3.0),
    FaultType("ft_spike", "world", "ft",
              "the F/T signal carries a large force spike for a moment (EMI, cable knock)",
              r"F/T reads .* above|force jump",
              0.05, {"force_n": (400.0, "spike added to Fz (N)")}),
    FaultType("ft_dropout", "world", "ft",
              "the F/T sensor stops delivering samples (cable, UDP stream lost)",
              r"no F/T sample", 1.0),
    FaultType("ft_bias_drift", "world", "ft",
              "the F/T zero drifts (temperature, a knocked sensor): a ramp added to Fz",
              r"F/T zero drifted|drifted zero|from the expected part height|no contact with", None,
              {"rate_n_per_s": (5.0, "drift rate along z (N/s)")}),
    FaultType("camera_empty_frame", "device", "camera",
              "the camera delivers a frame without depth (exposure failure, projector off)",
              r"empty frame", None, {"captures": (1, "frames affected")}),
    FaultType("camera_depth_noise", "device", "camera",
              "heavy depth noise (vibration, stray light)",
              r"depth noise", None,
              {"sigma_m": (0.015, "noise added to depth (m)"), "captures": (1, "frames affected")}),
    FaultType("camera_missing_parts", "device", "camera",
              "parts return no depth (specular/dark surfaces): only the lowest surface is seen",
              r"empty: no part seen", None, {"captures": (1, "frames affected")}),
    FaultType("segmentation_false_negative", "service", None,
              "the instance segmenter misses every part in one image",
              r"empty: no part seen", None, {"calls": (1, "images affected")}),
    FaultType("segmentation_false_positive", "service", None,
              "the segmenter reports a phantom part on an empty patch of floor, with top score",
              r"from the expected part height|no contact with the part|no vacuum seal|dropped while lifting"
              r"|lost from the cup",
              None, {"calls": (1, "images affected"), "radius_px": (22, "phantom disc radius (px)")}),
    FaultType("arm_protective_stop", "device", "arm",
              "the arm controller latches a protective stop (collision detection, joint limit)",
              r"protective stop", None),
    FaultType("device_disconnect", "device", None,
              "a device drops off the network: every call fails with Disconnected",
              r"disconnected|does not answer", None),
    FaultType("device_hang", "device", None,
              "a device accepts a command and never finishes it (hung controller)",
              r"watchdog", None),
    FaultType("part_slip", "world", "vacuum",
              "the held part slips out of the cup (sideways, off the cup's footprint) while brushing",
              r"lost from the cup|part_state (lost|dropped)|dropped while lifting|slipped off the cup|shifted \d+ mm in the cup", 0.0,
              {"offset_m": (0.08, "how far the part is pushed across the cup's y axis (m, across the "
                                  "part's long axis): off the cup, or it seals on it again")}),
    FaultType("flipper_jam", "world", None,
              "the part jams in the passive flipping station and never reaches the exit tray",
              r"no part seen in flipper_exit|no pickable part in flipper_exit|in free motion", 8.0),
    FaultType("estop", "world", None,
              "the operator presses the e-stop",
              r"emergency stop|e-stop", 0.5),
    FaultType("protocol_timeout", "emulator", None,
              "the device's protocol emulator stops answering (HIL cells): requests time out",
              r"timeout|timed out|no reply|not within|does not answer", 1.0,
              {"delay_s": (0.0, "0: silent; > 0: every reply this late instead")}),
]}
