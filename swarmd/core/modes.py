"""The mode machine and the start/stop services (ALGORITHM.md section 4, thesis 3.1).

Modes: idle, trajectory-only, consensus (consensus includes trajectory following). Each service
call answers ``success`` and an exit code. Preconditions (a trajectory, a pose, a ready vehicle)
are checked by the caller and passed in as a failure reason, so the machine stays pure.

The full transition table (``start``/``stop`` of each service from each mode):

==============  ======================  ===================  =======================
call            from IDLE               from TRAJECTORY      from CONSENSUS
==============  ======================  ===================  =======================
traj start      TRAJECTORY, SUCCESS     ALREADY_DONE         ALREADY_DONE (included)
traj stop       ALREADY_DONE            IDLE, SUCCESS        IDLE, SUCCESS (stops all)
cons start      CONSENSUS, SUCCESS      CONSENSUS, ESCALATION  ALREADY_DONE
cons stop       ALREADY_DONE            IDLE, SUCCESS        IDLE, SUCCESS
==============  ======================  ===================  =======================

A start with a failure reason answers FAILURE and changes nothing; a stop never fails.
When gamma reaches T_d, :func:`mission_complete` returns the machine to IDLE.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Mode(enum.IntEnum):
    IDLE = 0
    TRAJECTORY = 1
    CONSENSUS = 2

    @property
    def label(self) -> str:
        return self.name.lower()


class ExitCode(enum.IntEnum):
    SUCCESS = 0
    ESCALATION = 1
    ALREADY_DONE = 2
    FAILURE = 3


class Service(enum.Enum):
    TRAJECTORY = "trajectory"
    CONSENSUS = "consensus"


@dataclass(frozen=True, slots=True)
class Reply:
    """A service's answer: the thesis's (success, exit_code) plus a human-readable reason."""

    success: bool
    exit_code: ExitCode
    mode: Mode
    reason: str = ""
    restart: bool = False  # True when the caller must reset gamma to 0 (a fresh start)


def request(mode: Mode, service: Service, start: bool, failure: str | None = None) -> Reply:
    """Apply one service call to ``mode``; ``failure`` is why a start cannot proceed (or None)."""
    if not start:
        if mode is Mode.IDLE:
            return Reply(True, ExitCode.ALREADY_DONE, mode, "already stopped")
        if service is Service.TRAJECTORY and mode is Mode.CONSENSUS:
            return Reply(True, ExitCode.SUCCESS, Mode.IDLE,
                         "stopped trajectory following, and consensus with it")
        return Reply(True, ExitCode.SUCCESS, Mode.IDLE, "stopped")
    if service is Service.TRAJECTORY:
        if mode is Mode.TRAJECTORY:
            return Reply(True, ExitCode.ALREADY_DONE, mode, "trajectory following already running")
        if mode is Mode.CONSENSUS:
            return Reply(True, ExitCode.ALREADY_DONE, mode,
                         "consensus is running and includes trajectory following")
        if failure:
            return Reply(False, ExitCode.FAILURE, mode, failure)
        return Reply(True, ExitCode.SUCCESS, Mode.TRAJECTORY, "started", restart=True)
    # consensus
    if mode is Mode.CONSENSUS:
        return Reply(True, ExitCode.ALREADY_DONE, mode, "consensus already running")
    if failure:
        return Reply(False, ExitCode.FAILURE, mode, failure)
    if mode is Mode.TRAJECTORY:
        return Reply(True, ExitCode.ESCALATION, Mode.CONSENSUS,
                     "consensus added to the running trajectory following")
    return Reply(True, ExitCode.SUCCESS, Mode.CONSENSUS, "started", restart=True)


def mission_complete(mode: Mode) -> Mode:
    """The mode after gamma reached T_d: the active mode stops by itself."""
    return Mode.IDLE
