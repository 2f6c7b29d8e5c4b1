"""Semantics of every composite/decorator and the halt contract: when a RUNNING node is halted,
each RUNNING descendant's terminate runs exactly once and its device job is cancelled (the device
stopped) before the halt returns."""
from __future__ import annotations

import pytest
from py_trees.common import Status

from executive_fakes import Harness, _Tracker

S, F, R, I = Status.SUCCESS, Status.FAILURE, Status.RUNNING, Status.INVALID


def test_timeout_over_running_leaf_terminates_once_and_cancels_job(tmp_path):
    h = Harness(tmp_path, """
        root:
          timeout:
            seconds: 0.5
            child: {FakeMove: {name: move, seconds: 10}}
    """)
    for _ in range(5):
        assert h.tick() is R
    job = h.mover.jobs[0]
    assert h.mover.moving and not job.done
    assert h.tick() is F  # t = 0.5 s: deadline
    leaf = h.node("move")
    assert leaf.halt_count == 1
    assert job.cancel_count == 1 and h.mover.stops == 1 and not h.mover.moving
    assert leaf.status is I
    assert "timed out" in h.root.feedback_message
    # the timeout uses the run's clock, not the wall clock: exactly 5 ticks of 0.1 s ran
    assert len(h.mover.jobs) == 1


def test_timeout_passes_child_result_before_deadline(tmp_path):
    h = Harness(tmp_path, """
        root:
          timeout: {seconds: 5, child: {FakeMove: {seconds: 0.3}}}
    """)
    assert h.tick(3) is R
    assert h.tick() is S
    assert h.mover.stops == 0


def test_reactive_guard_turning_false_halts_child(tmp_path):
    h = Harness(tmp_path, """
        blackboard: {/ok: true}
        root:
          guard:
            key: /ok
            op: "=="
            value: true
            child: {FakeMove: {name: move, seconds: 10}}
    """)
    assert h.tick(3) is R
    h.set("/ok", False)
    assert h.tick() is F
    assert h.node("move").halt_count == 1 and h.mover.stops == 1
    assert h.mover.jobs[0].cancel_count == 1
    # stays false: the child is not restarted
    assert h.tick() is F and len(h.mover.jobs) == 1


def test_entry_guard_checked_once(tmp_path):
    h = Harness(tmp_path, """
        blackboard: {/ok: true}
        root:
          guard: {key: /ok, value: true, check: entry, child: {FakeMove: {seconds: 0.5}}}
    """)
    assert h.tick() is R
    h.set("/ok", False)
    assert h.tick(4) is R  # not re-checked while running
    assert h.tick() is S
    assert h.tick() is F  # re-entry checks again
    assert h.mover.stops == 0


@pytest.mark.parametrize("op,value,bb,expect", [
    (">", 3, 4, True), (">", 3, 3, False), ("<=", 3, 3, True), ("!=", "a", "b", True),
    ("in", [1, 2], 2, True), ("not_in", [1, 2], 2, False), ("exists", None, 0, True),
    ("missing", None, None, True), ("true", None, 1, True), ("false", None, 1, False),
    (">", 3, "text", False),
])
def test_guard_ops(op, value, bb, expect):
    from cell.nodes import _MISSING, guard_holds
    assert guard_holds(_MISSING if bb is None else bb, op, value) is expect


def test_parallel_finishing_halts_running_siblings(tmp_path):
    h = Harness(tmp_path, """
        root:
          parallel:
            success: one
            children:
              - FakeMove: {name: fast, seconds: 0.2}
              - FakeMove: {name: slow, seconds: 10}
              - Hold: {name: hold}
    """)
    assert h.tick(2) is R      # t = 0, 0.1
    assert h.tick() is S       # t = 0.2: the fast move is done
    slow, fast = h.node("slow"), h.node("fast")
    assert slow.halt_count == 1 and fast.halt_count == 0
    assert _Tracker.halts == {"hold": 1}
    assert h.mover.jobs[1].cancel_count == 1 and h.mover.jobs[0].cancel_count == 0


def test_parallel_threshold_and_failure(tmp_path):
    h = Harness(tmp_path, """
        root:
          parallel:
            success: 2
            children:
              - Fail: {}
              - Hold: {name: a, ticks: 2}
              - Hold: {name: b, ticks: 4}
    """)
    assert h.tick() is R      # one failed, two can still succeed
    assert h.tick() is R      # a succeeded (1 of 2)
    assert h.tick() is R
    assert h.tick() is S      # b succeeded
    assert _Tracker.starts == {"a": 1, "b": 1}  # finished children are not re-ticked
    h2 = Harness(tmp_path, """
        root:
          parallel:
            children:
              - Fail: {}
              - Hold: {name: c}
    """)
    assert h2.tick() is F     # success 'all' impossible after one failure
    assert _Tracker.halts == {"c": 1}


def test_reactive_sequence_halts_running_child_when_condition_fails(tmp_path):
    h = Harness(tmp_path, """
        blackboard: {/go: true}
        root:
          reactive_sequence:
            children:
              - CheckBlackboard: {key: /go, value: true}
              - FakeMove: {name: move, seconds: 10}
    """)
    assert h.tick(2) is R
    h.set("/go", False)
    assert h.tick() is F
    assert h.node("move").halt_count == 1 and h.mover.stops == 1


def test_sequence_with_memory_does_not_recheck(tmp_path):
    h = Harness(tmp_path, """
        blackboard: {/go: true}
        root:
          sequence:
            children:
              - CheckBlackboard: {key: /go, value: true}
              - FakeMove: {name: move, seconds: 0.3}
    """)
    assert h.tick() is R
    h.set("/go", False)
    assert h.tick(2) is R
    assert h.tick() is S


def test_reactive_selector_higher_priority_preempts(tmp_path):
    h = Harness(tmp_path, """
        blackboard: {/alarm: false}
        root:
          reactive_selector:
            children:
              - CheckBlackboard: {key: /alarm, value: true}
              - FakeMove: {name: work, seconds: 10}
    """)
    assert h.tick(2) is R
    h.set("/alarm", True)
    assert h.tick() is S
    assert h.node("work").halt_count == 1 and h.mover.stops == 1


def test_selector_with_memory_and_fallback(tmp_path):
    h = Harness(tmp_path, """
        root:
          selector:
            children:
              - Fail: {}
              - FakeMove: {seconds: 0.2}
    """)
    assert h.tick(2) is R and h.tick() is S


def test_retry_attempts(tmp_path):
    h = Harness(tmp_path, """
        root:
          retry: {attempts: 3, child: {Counter: {fail_at: 0}}}
    """)
    assert h.tick() is R and h.tick() is R and h.tick() is F
    h2 = Harness(tmp_path, """
        root:
          retry: {attempts: 3, child: {Succeed: {}}}
    """)
    assert h2.tick() is S


def test_repeat_count_and_until_failure(tmp_path):
    h = Harness(tmp_path, """
        root:
          repeat: {count: 3, child: {Counter: {ports: {count: /n}}}}
    """)
    assert h.tick() is R and h.tick() is R and h.tick() is S
    import py_trees
    assert py_trees.blackboard.Blackboard.get("/n") == 3
    h2 = Harness(tmp_path, """
        root:
          repeat: {until_failure: true, child: {Counter: {fail_at: 2, ports: {count: /m}}}}
    """)
    assert [h2.tick() for _ in range(3)] == [R, R, F]


def test_delay_then_child_and_halt_during_delay(tmp_path):
    h = Harness(tmp_path, """
        root:
          delay: {seconds: 0.3, child: {FakeMove: {name: m, seconds: 0.2}}}
    """)
    assert h.tick(3) is R and not h.mover.jobs   # t=0, .1, .2: delaying
    assert h.tick() is R and len(h.mover.jobs) == 1
    assert h.tick(2) is S
    h.root.stop(I)
    assert h.node("m").halt_count == 0


def test_run_once_and_converters(tmp_path):
    h = Harness(tmp_path, """
        root:
          sequence:
            children:
              - run_once: {child: {Counter: {ports: {count: /k}}}}
              - inverter: {child: {Fail: {}}}
              - force_success: {child: {Fail: {}}}
              - inverter: {child: {force_failure: {child: {Succeed: {}}}}}
    """)
    import py_trees
    assert h.tick() is S and h.tick() is S
    assert py_trees.blackboard.Blackboard.get("/k") == 1


def test_root_halt_terminates_every_running_leaf_exactly_once(tmp_path):
    h = Harness(tmp_path, """
        root:
          parallel:
            children:
              - sequence:
                  children:
                    - FakeMove: {name: m1, seconds: 10}
              - timeout: {seconds: 100, child: {FakeMove: {name: m2, seconds: 10}}}
              - guard: {key: /x, op: missing, child: {Hold: {name: h1}}}
              - retry: {attempts: 2, child: {Hold: {name: h2}}}
    """)
    assert h.tick(3) is R
    h.root.stop(I)
    assert h.node("m1").halt_count == 1 and h.node("m2").halt_count == 1
    assert _Tracker.halts == {"h1": 1, "h2": 1}
    assert h.mover.stops == 2 and all(j.cancel_count == 1 for j in h.mover.jobs)
    h.root.stop(I)  # a second halt is a no-op
    assert h.node("m1").halt_count == 1 and h.mover.stops == 2
    assert all(n.status is I for n in h.root.iterate())


def test_driver_error_becomes_failure_and_fault(tmp_path):
    h = Harness(tmp_path, """
        root: {FakeMove: {seconds: 5}}
    """)
    assert h.tick() is R
    h.mover.faulted = True
    assert h.tick() is F
    kinds = [k for k, _ in h.ctx.events]
    assert "fault" in kinds
    fault = dict(h.ctx.events)["fault"]
    assert fault["error_kind"] == "device_fault" and fault["code"] == 7


def test_cancel_that_cannot_confirm_stop_is_journaled_as_fault(tmp_path):
    h = Harness(tmp_path, """
        root:
          timeout: {seconds: 0.2, child: {FakeMove: {name: move, seconds: 10}}}
    """)
    h.mover.stop_fails = True
    assert h.tick(2) is R
    assert h.tick() is F                      # the halt returns; the error is not swallowed silently
    faults = [d for k, d in h.ctx.events if k == "fault"]
    assert len(faults) == 1 and faults[0]["node"] == "timeout/move"
    assert faults[0]["error_kind"] == "device_fault" and "standstill" in faults[0]["message"]
    assert h.node("move").halt_count == 1 and h.mover.stops == 1
