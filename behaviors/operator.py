"""Operator leaves: ask the operator and wait for the answer; clear an arm's protective stop.

`OperatorPause` is the "pause with an operator request" of a cell: the run keeps its process and
its tree state while a person checks the cell, and goes on (or stops) on a command:
`cell operator RUN_ID resume|abort --note ...` (cell/operator.py). `ResetProtectiveStop` is what
the operator's resume means for an arm that a fault or an e-stop stopped.
"""
from __future__ import annotations

from typing import Literal, Optional

from cell.behavior import BehaviorParams, CellBehaviour, Port, Status, behavior, param
from drivers.interfaces import Arm


@behavior("OperatorPause")
class OperatorPause(CellBehaviour):
    """Ask the operator and wait: journal an `operator_request` (this message, the answers it
    takes), print it, and stay RUNNING (commanding nothing) until the operator answers with
    `cell operator RUN_ID resume|abort [--note ...]` (cell/operator.py). resume -> SUCCESS; abort
    -> FAILURE and, with `stop_on_abort`, the run ends ('operator aborted: NOTE'). Halted while
    waiting (e-stop, safe stop, Ctrl-C), the request is journaled as withdrawn.

    `clear_station` asks the operator to take what lies on that station, and the part on the
    `part` port wherever it is, to the reject bin: the request says so, and a resume journals that
    part as rejected (place `reject_bin`, by the operator). The scripted operator of simulated runs
    does it with the simulator's hands (sim_drivers/operator_hands.py) before it resumes."""

    class Params(BehaviorParams):
        message: str = param(..., min_length=1, doc="what the operator must check or do")
        timeout_s: Optional[float] = param(None, unit="s", gt=0.0,
                                           doc="answer `on_timeout` after this long (none: wait)")
        on_timeout: Literal["resume", "abort"] = param("abort", doc="the answer when nobody answers")
        stop_on_abort: bool = param(True, doc="an abort ends the run (else only this node fails)")
        clear_station: Optional[str] = param(
            None, doc="station the operator is asked to clear: its parts, and the part on the "
                      "`part` port, go to the reject bin (resume journals that part as rejected)")

    ports = {"note": Port.output(str, "the operator's note with the answer"),
             "part": Port.input(str, "tag of the part the request is about (with clear_station)",
                                required=False)}

    def on_start(self) -> None:
        import itertools

        from cell.operator import inbox_for
        counter = self.context.service("operator.request_ids", lambda: itertools.count(1))
        self.request = f"{self.name}#{next(counter)}"
        self.inbox = inbox_for(self.context)
        self.t0 = self.now
        self.answered = False
        self.part = self.read("part", None) if self.params.clear_station else None
        message = self.params.message
        if self.part:
            message += f" [{self.part}]"
        self.message = message
        extra = {"clear_station": self.params.clear_station, "part": self.part} \
            if self.params.clear_station else {}
        self.emit("operator_request", request=self.request, message=message,
                  answers=["resume", "abort"], timeout_s=self.params.timeout_s,
                  answerable=self.inbox is not None, **extra)
        if self.inbox is None:
            how = "nobody can answer: this run has no journal"
        elif hasattr(self.inbox, "describe"):
            how = self.inbox.describe()
        else:
            how = (f"answer: cell operator {getattr(self.context, 'run_id', 'RUN_ID')} resume|abort "
                   f"--journal {getattr(self.context, 'journal_path', '')}")
        print(f"OPERATOR [{self.request}]: {self.message} ({how})", flush=True)

    def on_tick(self) -> Status:
        answer = self.inbox.answer(self.request) if self.inbox is not None else None
        if answer is None and self.params.timeout_s is not None and \
                self.now - self.t0 >= self.params.timeout_s - 1e-9:
            answer = {"action": self.params.on_timeout, "note": f"no answer within {self.params.timeout_s:g} s",
                      "user": "timeout"}
        if answer is None:
            return Status.RUNNING
        self.answered = True
        note = answer.get("note", "")
        self.emit("operator_response", request=self.request, action=answer["action"], note=note,
                  user=answer.get("user", ""), waited_s=round(self.now - self.t0, 3))
        self.write("note", note)
        if answer["action"] == "resume":
            if self.part and answer.get("user") != "timeout":
                # what the operator was asked to do with it (a timeout's resume did nothing)
                self.emit("part_state", part=self.part, state="rejected", place="reject_bin",
                          by="operator")
            return Status.SUCCESS
        if self.params.stop_on_abort:
            self.context.request_stop(f"operator aborted: {note}" if note else "operator aborted")
        return self.fail(f"operator aborted{': ' + note if note else ''}")

    def on_halt(self) -> None:
        if not self.answered:
            self.emit("operator_withdrawn", request=self.request, waited_s=round(self.now - self.t0, 3))



@behavior("ResetProtectiveStop")
class ResetProtectiveStop(CellBehaviour):
    """Clear the arm's protective stop (and the cell's safety halt) after the operator removed its
    cause; SUCCESS also when the arm was not stopped. FAILURE while the e-stop is still pressed."""

    devices = {"arm": Arm}

    def on_tick(self) -> Status:
        arm = self.device("arm")
        was = bool(getattr(arm.state(), "protective_stop", False))
        arm.reset_protective_stop()     # a DriverError (e-stop still pressed) -> FAILURE, journaled
        self.emit("protective_stop_reset", was_stopped=was)
        return Status.SUCCESS
