"""Our URScript control program and its register protocol (see docs/drivers_arm.md).

The program is sent as text to the secondary interface (TCP 30002), which runs a script program
sent to it (as ur_rtde's ScriptClient does with `rtde_control.script`, protocols.md section 1). It
loops at the controller's cycle, reads a command from RTDE input registers, runs motions in a
thread that a later command (STOP, a new motion) kills, and acknowledges through output registers.
Register numbers are offset by `R` (0, or 24 to leave the lower half to ur_rtde or a fieldbus,
as ur_rtde's FLAG_UPPER_RANGE_REGISTERS does).

URScript functions used (UR Script Manual, e-Series): read_input_integer_register,
read_input_float_register, write_output_integer_register, write_output_float_register, movej,
movel, speedl, servoj, servol, stopj, stopl, force_mode, end_force_mode, zero_ftsensor,
get_actual_tcp_pose, get_actual_joint_positions, get_tcp_force, pose_add, pose_dist, sync, threads
(run/kill/join). The program was written against the manual from memory and has NOT run on a
controller; our emulator recognises it by its first line (`HEADER`) and executes the register
protocol itself.
"""
from __future__ import annotations

from string import Template

PROGRAM_NAME = "powdercell_control"
PROGRAM_VERSION = 1
HEADER = f"# powdercell-urcontrol v{PROGRAM_VERSION}"
MAGIC = 0x50430000 + PROGRAM_VERSION   # "PC" + version, written to out int R+4 while running
PATH_CHUNK = 8                         # waypoints per PATH_POINTS command
MAX_PATH = 256

# command ids (input int register R+0)
CMD_NONE = 0
CMD_MOVEJ = 1          # d0-5 q (rad), d6 speed (rad/s), d7 accel (rad/s^2)
CMD_MOVEL = 2          # d0-5 pose (base, m + rotation vector), d6 speed (m/s), d7 accel
CMD_SPEEDL = 3         # d0-5 xd (m/s, rad/s), d6 accel, d7 duration (s)
CMD_SERVOJ = 4         # d0-5 q; d6 time (s) (streamed: a new seq every cycle)
CMD_SERVOL = 5         # d0-5 pose; d6 time
CMD_PATH_POINTS = 7    # d0 start index, d1 count (<= 8), d2.. x0, y0, x1, y1, ... (base frame)
CMD_FORCE_PATH = 8     # d0 normal force (N), d1 speed, d2 time limit, d3 max depth, d4 n points
CMD_UNTIL_CONTACT = 9  # d0-2 direction (base, unit), d3 speed, d4 max distance, d5 force (N)
CMD_STOP = 10          # d0 deceleration (m/s^2)
COMMAND_NAMES = {CMD_MOVEJ: "moveJ", CMD_MOVEL: "moveL", CMD_SPEEDL: "speedL",
                 CMD_SERVOJ: "servoJ", CMD_SERVOL: "servoL", CMD_PATH_POINTS: "path points",
                 CMD_FORCE_PATH: "force path", CMD_UNTIL_CONTACT: "move until contact",
                 CMD_STOP: "stop"}

# input int registers (client -> robot), relative to R
IN_CMD, IN_SEQ, IN_WATCHDOG = 0, 1, 2
# output int registers (robot -> client), relative to R
OUT_ACK_SEQ, OUT_STATUS, OUT_ERROR, OUT_CYCLE, OUT_MAGIC = 0, 1, 2, 3, 4
N_IN_DOUBLES = 18
N_OUT_DOUBLES = 6

# status of the acknowledged command (out int R+1)
ST_IDLE, ST_RUNNING, ST_DONE, ST_FAILED, ST_REJECTED = 0, 1, 2, 3, 4
STATUS_NAMES = {0: "idle", 1: "running", 2: "done", 3: "failed", 4: "rejected"}
# error codes (out int R+2)
ERR_NONE, ERR_UNKNOWN_CMD, ERR_BAD_ARGS, ERR_WATCHDOG = 0, 1, 2, 3
ERR_DEPTH, ERR_CONTACT_LOST = 4, 5
ERR_MOTION = 6
ERROR_NAMES = {1: "unknown command", 2: "bad arguments", 3: "watchdog: client went silent",
               4: "force path exceeded max depth", 5: "contact lost", 6: "motion failed"}


def input_register_names(offset: int = 0) -> list[str]:
    return ([f"input_int_register_{offset + i}" for i in (IN_CMD, IN_SEQ, IN_WATCHDOG)]
            + [f"input_double_register_{offset + i}" for i in range(N_IN_DOUBLES)])


def output_register_names(offset: int = 0) -> list[str]:
    return ([f"output_int_register_{offset + i}" for i in range(5)]
            + [f"output_double_register_{offset + i}" for i in range(N_OUT_DOUBLES)])


_PROGRAM = Template(r"""$header
# powdercell work-cell executive: register-driven control program (docs/drivers_arm.md)
def $name():
  R = $offset
  WATCHDOG_S = $watchdog
  write_output_integer_register(R + 4, $magic)
  write_output_integer_register(R + 1, 0)
  global seq_done = read_input_integer_register(R + 1)
  global wd_last = read_input_integer_register(R + 2)
  global wd_age = 0.0
  global cycles = 0
  global path_x = $zeros
  global path_y = $zeros
  global a = [0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]
  global cur_seq = 0
  global cur_cmd = 0

  def ack(s, st, err):
    write_output_integer_register(R + 2, err)
    write_output_integer_register(R + 1, st)
    write_output_integer_register(R + 0, s)
  end

  def read_args():
    i = 0
    while i < 18:
      a[i] = read_input_float_register(R + i)
      i = i + 1
    end
  end

  thread heartbeat():
    while True:
      cycles = cycles + 1
      write_output_integer_register(R + 3, cycles)
      wd = read_input_integer_register(R + 2)
      if wd != wd_last:
        wd_last = wd
        wd_age = 0.0
      else:
        wd_age = wd_age + get_steptime()
      end
      sync()
    end
  end

  thread motion():
    s = cur_seq
    c = cur_cmd
    if c == $CMD_MOVEJ:
      movej([a[0], a[1], a[2], a[3], a[4], a[5]], a=a[7], v=a[6])
    elif c == $CMD_MOVEL:
      movel(p[a[0], a[1], a[2], a[3], a[4], a[5]], a=a[7], v=a[6])
    elif c == $CMD_SPEEDL:
      speedl([a[0], a[1], a[2], a[3], a[4], a[5]], a[6], a[7])
    elif c == $CMD_UNTIL_CONTACT:
      start = get_actual_tcp_pose()
      hit = 0
      gone = 0.0
      fa = 0.0
      while gone < a[4]:
        speedl([a[0] * a[3], a[1] * a[3], a[2] * a[3], 0, 0, 0], 2.0, 0.008)
        f = get_tcp_force()
        fa = -(f[0] * a[0] + f[1] * a[1] + f[2] * a[2])
        if fa >= a[5]:
          hit = 1
          break
        end
        gone = point_dist(start, get_actual_tcp_pose())
      end
      stopl(5.0)
      write_output_float_register(R + 0, hit)
      write_output_float_register(R + 1, gone)
      write_output_float_register(R + 2, fa)
    elif c == $CMD_FORCE_PATH:
      start = get_actual_tcp_pose()
      zero_ftsensor()
      # task frame = the TCP at the start: compliant along its Z, pressing with a[0] N
      force_mode(start, [0, 0, 1, 0, 0, 0], [0, 0, a[0], 0, 0, 0], 2,
                 [0.1, 0.1, 0.05, 0.35, 0.35, 0.35])
      n = floor(a[4])
      i = 0
      fsum = 0.0
      k = 0
      plen = 0.0
      prev = start
      while i < n:
        target = p[path_x[i], path_y[i], start[2], start[3], start[4], start[5]]
        movel(target, a=1.0, v=a[1])
        plen = plen + point_dist(prev, target)
        prev = target
        f = get_tcp_force()
        fsum = fsum + norm([f[0], f[1], f[2]])
        k = k + 1
        if start[2] - get_actual_tcp_pose()[2] > a[3]:
          end_force_mode()
          stopl(5.0)
          ack(s, $ST_FAILED, $ERR_DEPTH)
          halt
        end
        i = i + 1
      end
      end_force_mode()
      stopl(5.0)
      # duration and contact fraction are not measured by this program: -1 = "not measured"
      # (the time limit d2 is enforced by the client, which sends STOP when it expires)
      write_output_float_register(R + 0, -1.0)
      write_output_float_register(R + 1, fsum / max(k, 1))
      write_output_float_register(R + 2, plen)
      write_output_float_register(R + 3, -1.0)
    end
    ack(s, $ST_DONE, 0)
  end

  thrd = run heartbeat()
  mthrd = run motion()
  kill mthrd
  while True:
    if wd_age > WATCHDOG_S:
      kill mthrd
      stopj(10.0)
      ack(seq_done, $ST_FAILED, $ERR_WATCHDOG)
      halt
    end
    seq = read_input_integer_register(R + 1)
    if seq != seq_done:
      seq_done = seq
      cmd = read_input_integer_register(R + 0)
      read_args()
      if cmd == $CMD_SERVOJ:
        servoj([a[0], a[1], a[2], a[3], a[4], a[5]], 0, 0, a[6], 0.1, 300)
        ack(seq, $ST_DONE, 0)
      elif cmd == $CMD_SERVOL:
        servol(p[a[0], a[1], a[2], a[3], a[4], a[5]], 0, 0, a[6], 0.1, 300)
        ack(seq, $ST_DONE, 0)
      elif cmd == $CMD_PATH_POINTS:
        j = 0
        while j < a[1]:
          path_x[floor(a[0]) + j] = a[2 + 2 * j]
          path_y[floor(a[0]) + j] = a[3 + 2 * j]
          j = j + 1
        end
        ack(seq, $ST_DONE, 0)
      elif cmd == $CMD_STOP:
        kill mthrd
        stopl(a[0])
        ack(seq, $ST_DONE, 0)
      elif cmd >= $CMD_MOVEJ and cmd <= $CMD_UNTIL_CONTACT:
        kill mthrd
        cur_seq = seq
        cur_cmd = cmd
        ack(seq, $ST_RUNNING, 0)
        mthrd = run motion()
      else:
        ack(seq, $ST_REJECTED, $ERR_UNKNOWN_CMD)
      end
    end
    sync()
  end
end
$name()
""")


def control_program(register_offset: int = 0, watchdog_s: float = 0.1) -> str:
    """The program text sent to port 30002 (first line is `HEADER`)."""
    zeros = "[" + ", ".join(["0.0"] * MAX_PATH) + "]"
    g = {k: v for k, v in globals().items() if k.startswith(("CMD_", "ST_", "ERR_"))}
    return _PROGRAM.substitute(header=HEADER, name=PROGRAM_NAME, offset=register_offset,
                               watchdog=f"{watchdog_s:.3f}", magic=MAGIC, zeros=zeros, **g)


def parse_header(text: str) -> int | None:
    """Program version from the first line, or None if it is not our program (emulator side)."""
    first = text.lstrip().split("\n", 1)[0].strip()
    prefix = "# powdercell-urcontrol v"
    if not first.startswith(prefix):
        return None
    try:
        return int(first[len(prefix):])
    except ValueError:
        return None


def parse_offset(text: str) -> int:
    """The register offset the program was generated with (emulator side)."""
    for line in text.split("\n")[:8]:
        s = line.strip()
        if s.startswith("R = "):
            return int(s[4:])
    return 0
