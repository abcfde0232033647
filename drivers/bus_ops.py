"""The operations the motor controller asks of the drives' bus, as data: the controller decides
(`Write`s out), `drivers.motors.MotorBus.execute` carries them out in order and answers what
failed (`BusFailure`, `QuickStopReport`), which goes back to the controller."""

from __future__ import annotations

import enum
from dataclasses import dataclass


class BusOp(enum.StrEnum):
    CONFIGURE = "configure"  # Table A3 ramps and the torque limit into one drive
    ENABLE_POSITION = "enable_position"  # one drive in position mode with ramp
    ENABLE_TORQUE = "enable_torque"  # one drive in torque mode at zero effort
    DISABLE = "disable"  # one drive's power stage off
    QUICK_STOP_ALL = "quick_stop_all"  # every drive brakes at once, and the bus latches: targets are refused
    RELEASE_STOP = "release_stop"  # lift the latch for the quick stops up to a count (a hand-back's, no later one)
    RAMP = "ramp"  # one drive's ramp speed and acceleration (= deceleration) registers
    MOVE_TO = "move_to"  # one drive's position target (rad, joint side)
    SET_TORQUE = "set_torque"  # one drive's torque target (N·m, joint side)


@dataclass(frozen=True)
class Write:
    """One bus operation: `joint` for the per-drive ones, `args` its values."""

    op: BusOp
    joint: int | None = None
    args: tuple = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "op", BusOp(self.op))  # an unknown operation fails here, not on the bus


@dataclass(frozen=True)
class BusFailure:
    """A write the bus refused (never sent) or a drive that stopped answering. `fatal` False
    only for a refused torque target: the drives are as they were, so no fault."""

    code: str
    message: str
    fatal: bool = True


@dataclass(frozen=True)
class QuickStopReport:
    """How many drives did not answer an emergency quick stop."""

    silent_drives: int
