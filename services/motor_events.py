"""What the motor controller is told besides the commands on the bus keys: a write the bus
refused (drivers.bus_ops), a message that failed its schema, the stops the motor
service's stop thread made (StopArbiter), and the orchestrator leaving."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Refused:
    """A message that failed its schema, or one dropped on a full queue: remembered as the
    last error, nothing else."""

    code: str
    message: str


@dataclass(frozen=True)
class WatchdogStop:
    """The encoder watchdog quick-stopped the drives (between two control cycles): the
    controller faults, so its state says what the drives are doing."""

    message: str


@dataclass(frozen=True)
class TubeStop:
    """The move monitor quick-stopped the drives (a reading farther from the predicted curve
    than the limit, or a drive at its torque limit too long): the controller hands the device
    back (with hand_back) or faults. `stops` is the bus's quick-stop count after that stop:
    a hand-back releases the stop latch up to it only, never past a later e-stop's.
    `deviation` is the reading's distance from the curve that tripped it (rad)."""

    message: str
    stops: int = 0
    code: str = "TUBE_EXCEEDED"
    deviation: float = 0.0


@dataclass(frozen=True)
class OrchestratorLost:
    """The orchestrator's liveliness token went: said in the state's notice."""


@dataclass(frozen=True)
class CompileMove:
    """A move_jp the controller took (its state allowed it): to be compiled and certified off
    the control thread, from the measured state `q` at the time it was taken."""

    msg: object  # schemas.messages.MoveJp
    q: object  # np.ndarray, rad


@dataclass(frozen=True)
class MoveCompiled:
    """The compile of a move taken earlier: its certified move or the refusal
    (motion.compile.CertifiedMove | MoveRefused), from the state `q` it was compiled from, and
    how long it took."""

    move_id: str
    outcome: object
    q: object
    seconds: float
