"""The Arduino sketch: compiled for the UNO with Debian's arduino-mk, then run in simavr,
whose UART output must be valid protocol lines at 200 Hz of simulated time."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from drivers.encoder_protocol import FrameParser

SKETCH = Path(__file__).resolve().parents[2] / "drivers" / "firmware" / "qspm_encoders"
TOOLS = ("avr-gcc", "simavr", "make")


@pytest.fixture(scope="module")
def firmware_hex(tmp_path_factory):
    missing = [t for t in TOOLS if shutil.which(t) is None] + (
        [] if Path("/usr/share/arduino/Arduino.mk").exists() else ["arduino-mk"]
    )
    assert not missing, f"missing tools {missing}: run tools/system-deps.sh"
    out = tmp_path_factory.mktemp("fw")
    proc = subprocess.run(["make", "-s", f"OBJDIR={out}"], cwd=SKETCH, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    [hexfile] = list(out.glob("*.hex"))
    return out, hexfile


def test_sketch_builds_for_the_uno(firmware_hex):
    out, hexfile = firmware_hex
    [elf] = list(out.glob("*.elf"))
    size = subprocess.run(
        ["avr-size", "--mcu=atmega328p", "-C", str(elf)], capture_output=True, text=True, timeout=30
    ).stdout
    program = int(re.search(r"Program:\s+(\d+) bytes", size).group(1))
    data = int(re.search(r"Data:\s+(\d+) bytes", size).group(1))
    assert 0 < program < 32256 and 0 < data < 2048  # ATmega328P flash (less the bootloader) and SRAM
    assert hexfile.read_text().startswith(":")


def test_firmware_in_simavr_speaks_the_protocol(firmware_hex):
    _, hexfile = firmware_hex
    try:
        proc = subprocess.run(
            ["simavr", "-m", "atmega328p", "-f", "16000000", str(hexfile)], capture_output=True, timeout=3
        )
        raw = proc.stdout + proc.stderr
    except subprocess.TimeoutExpired as exc:  # simavr runs until killed; 3 s is plenty
        raw = (exc.stdout or b"") + (exc.stderr or b"")
    # simavr prints UART0 lines in colour, with '..' standing for the CR LF it received.
    text = re.sub(rb"\x1b\[[0-9;]*m", b"", raw)
    lines = [ln[:-2] + b"\r\n" for ln in text.split(b"\n") if ln.startswith(b"$QE") and ln.endswith(b"..")]
    parser = FrameParser()
    frames = parser.feed(b"".join(lines))
    assert len(frames) >= 50, text[:400]
    assert parser.stats.bad_frames == 0 and parser.stats.seq_gaps == 0
    assert [f.seq for f in frames] == list(range(frames[0].seq, frames[0].seq + len(frames)))
    periods = [b.t_us - a.t_us for a, b in zip(frames, frames[1:])]
    assert all(
        4900 <= p <= 5100 for p in periods
    )  # 200 Hz in simulated time (a fact of the firmware, not of this machine)
    assert all(c == (4095,) * 4 for c in (f.counts for f in frames))  # no encoders: pulled-up data lines read all ones
