"""The fuzz campaign's messages, made from the schemas: valid seeds of every input message,
mutated (wrong types, extreme and non-finite numbers, huge arrays, deep nesting, unknown
fields, other versions, missing fields), byte-level mutations of valid encodings (bit flips,
cuts, insertions) and random bytes, each as MessagePack, JSON or with no encoding header. A
payload that is a valid message on a key that can move the device is left out: every
message sent must be refused."""

from __future__ import annotations

import json
import math

import msgpack
import numpy as np

from schemas.messages import (
    JSON,
    MSGPACK,
    Estop,
    MoveJp,
    PlanRequestMsg,
    ResetRequest,
    SchemaError,
    ServoJf,
    StateCommand,
    decode,
)

MOTION_KEYS = ("reset", "state_command", "move_jp", "servo_jf")
STILL_DEG = 0.2  # the encoder feed may not move by more than this (it is quantised at 0.088 deg)
# Sending rate. Unpaced (about 10 000/s from one client) the flood saturates this 2-core
# machine and the simulated drives miss their Modbus deadlines; that is the flooding test's
# subject, not the decoders'.
RATE_PER_S = 2000.0


def _seeds(q: list[float]) -> dict[str, tuple[type, list[dict]]]:
    """Valid example payloads (as plain dicts) of every input message, per key name."""
    home = [-0.785, 0.208, -1.778]
    return {
        "reset": (
            ResetRequest,
            [
                {"v": 1, "request_id": "fz1"},
                {"v": 1, "request_id": "fz2", "target": q, "strategy": "synchronized", "metric": "length"},
            ],
        ),
        "estop": (Estop, [{"v": 1, "reason": "fuzz"}, {"v": 1}]),
        "state_command": (StateCommand, [{"v": 1, "command": c} for c in ("enable", "disable", "stop", "torque_mode")]),
        "move_jp": (
            MoveJp,
            [{"v": 1, "move_id": "fzm", "waypoints": [q, home], "strategy": "paper", "tolerance": 0.005}],
        ),
        "servo_jf": (ServoJf, [{"v": 1, "effort": [0.1, -0.1, 0.0]}]),
        "plan": (
            PlanRequestMsg,
            [
                {"v": 1, "q0": q},
                {"v": 1, "q0": q, "qf": home, "planner": "rrtconnect", "metric": "time", "timeout": 0.5, "seed": 3},
            ],
        ),
    }


def _junk(rng: np.random.Generator, depth: int = 0):
    """One hostile value: wrong types, extremes, non-finite numbers, huge or deep containers."""
    k = int(rng.integers(16))
    if k == 0:
        return None
    if k == 1:
        return bool(rng.integers(2))
    if k == 2:
        return int(rng.choice([0, -1, 2**31, -(2**63), 2**64 - 1, 10**30 if depth else 7]))
    if k == 3:
        return float(rng.choice([math.nan, math.inf, -math.inf, -0.0, 1e308, -1e-308, 1e6 + 1]))
    if k == 4:
        return "x" * int(rng.choice([0, 1, 65, 10_000]))
    if k == 5:
        return "é\u0000\ud7ff/**$?#" * int(rng.integers(1, 5))
    if k == 6:
        return [float(x) for x in rng.normal(0, 10, int(rng.choice([0, 2, 4, 1000])))]
    if k == 7:
        return [[0.0, 0.0, 0.0]] * int(rng.choice([1, 257, 5000]))  # beyond max_length 256
    if k == 8 and depth < 3:
        return {str(_junk(rng, depth + 1))[:20]: _junk(rng, depth + 1) for _ in range(int(rng.integers(1, 4)))}
    if k == 9:
        nested: object = 0.0
        for _ in range(int(rng.choice([10, 100, 500]))):
            nested = [nested]
        return nested
    if k == 10:
        return b"\x00\xff" * int(rng.integers(1, 50))
    if k == 11:
        return [math.nan, math.inf, -math.inf]
    if k == 12:
        return [1e9, -1e9, 3.0]
    if k == 13:
        return {"v": 1}
    if k == 14:
        return rng.normal(0, 4, 3).tolist()  # plausible joints, maybe outside the joint box
    return -1


def _structured(rng: np.random.Generator, seed: dict) -> object:
    """A schema-shaped mutation of a valid message."""
    msg = dict(seed)
    op = int(rng.integers(7))
    if op == 0 and msg:  # a field of the wrong kind
        msg[str(rng.choice(list(msg)))] = _junk(rng)
    elif op == 1:  # an unknown field
        msg["unknown_" + str(int(rng.integers(100)))] = _junk(rng)
    elif op == 2 and msg:  # a field missing
        msg.pop(str(rng.choice(list(msg))))
    elif op == 3:  # another version
        msg["v"] = int(rng.choice([0, 2, 99, -1, 2**40]))
    elif op == 4:  # not a map at all
        return _junk(rng)
    elif op == 5:  # every field hostile
        msg = {k: _junk(rng) for k in msg}
    else:  # the message inside containers
        for _ in range(int(rng.integers(1, 50))):
            msg = {"m": msg} if rng.integers(2) else [msg]
    return msg


def _bytes_of(rng: np.random.Generator, value: object) -> tuple[bytes, str | None]:
    """Encode as MessagePack or JSON (or fail to: then MessagePack of its repr), and pick the
    header: the right one, none (a generic client), or a wrong one."""
    as_json = bool(rng.integers(2))
    try:
        data = json.dumps(value, allow_nan=True).encode() if as_json else msgpack.packb(value, use_bin_type=True)
    except (TypeError, ValueError, OverflowError):
        data, as_json = msgpack.packb(repr(value)[:2000]), False
    header = [JSON if as_json else MSGPACK, None, "text/plain", "application/cbor"][
        int(rng.choice(4, p=[0.6, 0.3, 0.05, 0.05]))
    ]
    return data, header


def _bytewise(rng: np.random.Generator, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 6))):
        op = int(rng.integers(4))
        if op == 0 and b:
            i = int(rng.integers(len(b)))
            b[i] ^= 1 << int(rng.integers(8))
        elif op == 1 and b:
            del b[int(rng.integers(len(b))) :]
        elif op == 2:
            i = int(rng.integers(len(b) + 1))
            b[i:i] = rng.bytes(int(rng.integers(1, 16)))
        elif b:
            i = int(rng.integers(len(b)))
            b[i:i] = b[i : i + int(rng.integers(1, 32))] * int(rng.integers(1, 8))
    return bytes(b)


def messages(n: int, seed: int, q: list[float]) -> list[tuple[str, bytes, str | None]]:
    """n (key name, payload, encoding header) triples; valid motion commands left out."""
    rng = np.random.default_rng(seed)
    seeds = _seeds(q)
    names = list(seeds)
    out: list[tuple[str, bytes, str | None]] = []
    attempts = 0
    while len(out) < n and attempts < 20 * n:
        attempts += 1
        name = names[int(rng.integers(len(names)))]
        kind, valid = seeds[name]
        base = valid[int(rng.integers(len(valid)))]
        how = float(rng.random())
        if how < 0.6:
            data, header = _bytes_of(rng, _structured(rng, base))
        elif how < 0.9:
            data, header = _bytes_of(rng, base)
            data = _bytewise(rng, data)
        else:
            data, header = rng.bytes(int(rng.integers(0, 2000))), [None, MSGPACK, JSON][int(rng.integers(3))]
        if name in MOTION_KEYS:
            try:
                decode(data, kind, header or "zenoh/bytes")
                continue  # a valid command: legitimate, not sent
            except SchemaError:
                pass
        out.append((name, data, header))
    return out
