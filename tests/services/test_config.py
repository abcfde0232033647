"""One configuration path for every process: file < environment < flags, errors naming fields."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from drivers.config import ConfigError as DeviceConfigError
from drivers.config import default_device_path, parse_device
from planner.geometry import default_geometry_path
from services.config import ConfigError, default_config_path, env_for_children, load_config

STACK = default_config_path().read_text()


def test_precedence_file_then_environment_then_flags(tmp_path):
    f = tmp_path / "stack.toml"
    f.write_text(STACK.replace('name = "qspm1"', 'name = "labdev"'))
    cfg = load_config(f, env={})
    assert cfg.dev == "labdev" and cfg.zenoh.connect == ("tls/127.0.0.1:7447",) and cfg.source == str(f)
    assert cfg.zenoh.tls and cfg.security.principal == "operator-local"  # TLS by default
    env = {
        "QSPM_DEV": "envdev",
        "QSPM_CONNECT": "tcp/127.0.0.1:1,tcp/127.0.0.1:2",
        "QSPM_DEVICE": "/x/dev.toml",
        "QSPM_CERTS": "/lab/certs",
        "QSPM_PRINCIPAL": "operator-alice",
    }
    cfg = load_config(f, env=env)
    assert cfg.dev == "envdev" and cfg.zenoh.connect == ("tcp/127.0.0.1:1", "tcp/127.0.0.1:2") and not cfg.zenoh.tls
    assert cfg.device_file == "/x/dev.toml"
    assert cfg.security.certs == "/lab/certs" and cfg.security.principal == "operator-alice"
    cfg = load_config(
        f, env=env, flags={"device.name": "flagdev", "zenoh.connect": ["tcp/127.0.0.1:3"], "zenoh.mode": None}
    )
    assert cfg.dev == "flagdev" and cfg.zenoh.connect == ("tcp/127.0.0.1:3",) and cfg.zenoh.mode == "client"
    # A child process given env_for_children loads exactly the same configuration.
    assert load_config(env=env_for_children(cfg)) == cfg


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (("watchdog_s = 0.12", 'watchdog_s = "soon"'), "motors.watchdog_s"),
        (("watchdog_s = 0.12", "watchdog_s = -1"), "motors.watchdog_s"),
        (('mode = "client"', 'mode = "satellite"'), "zenoh.mode"),
        (('connect = ["tls/127.0.0.1:7447"]', "connect = []"), "zenoh.connect"),
        (('principal = "operator-local"', 'principal = "operator/all"'), "security.principal"),
        (('name = "qspm1"', 'name = "qspm/1"'), "device.name"),
        (("[zenoh]", "[zenoh\n"), "<file>"),
    ],
)
def test_bad_stack_values_name_their_field(tmp_path, edit, field):
    f = tmp_path / "stack.toml"
    f.write_text(STACK.replace(*edit))
    with pytest.raises(ConfigError) as err:
        load_config(f, env={})
    assert err.value.field == field and f"'{field}'" in str(err.value)


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (("baudrate = 57600", 'baudrate = "fast"'), "motors.baudrate"),
        (("slave_ids = [1, 2, 3]", "slave_ids = [1, 1, 3]"), "motors.slave_ids"),
        (('parity = "N"', 'parity = "X"'), "motors.parity"),
        (("rate_hz = 200", "rate_hz = -5"), "encoders.rate_hz"),
    ],
)
def test_bad_device_values_name_their_field(edit, field):
    text = default_device_path().read_text()
    assert edit[0] in text, edit
    with pytest.raises(DeviceConfigError) as err:
        parse_device(text.replace(*edit))
    assert err.value.field == field and str(err.value).startswith(f"device config field '{field}'")


@pytest.mark.timeout(180)
def test_every_service_loads_the_device_and_geometry_qspm_up_was_given(tmp_path):
    """`qspm --geometry G up --device D`: every service reads G and D (once, the encoder and
    motor services loaded the built-in device whatever --device said)."""
    from qspm.harness import Running

    geometry = tmp_path / "geometry.toml"
    shutil.copy(default_geometry_path(), geometry)  # same content: the cached A3 applies
    device = tmp_path / "device.toml"
    shutil.copy(default_device_path(), device)
    stack = Running(17466, cli_args=["--geometry", str(geometry)], up_args=["--device", str(device)])
    with stack:
        logs = Path(stack.info["logs"])
    for name in ("encoder", "motor", "planner", "orchestrator", "recorder"):
        events = [json.loads(line) for line in (logs / f"{name}.log").read_text().splitlines() if line.startswith("{")]
        start = next(e for e in events if e["event"] == "start")
        assert start["device"] == str(device) and start["geometry"] == str(geometry), (name, start)
        assert [e["event"] for e in events][-1] == "stopped", name


@pytest.mark.timeout(60)
@pytest.mark.parametrize("module", ["services.encoder_service", "services.orchestrator_service"])
def test_a_service_with_a_bad_config_says_which_field_and_exits(tmp_path, module):
    import subprocess
    import sys

    f = tmp_path / "stack.toml"
    f.write_text(STACK.replace("lease_ms = 1000", "lease_ms = -5"))
    proc = subprocess.run(
        [sys.executable, "-m", module, "--config", str(f), "--connect", "tcp/127.0.0.1:9"],
        capture_output=True,
        text=True,
        timeout=50,
    )
    assert proc.returncode == 2
    last = json.loads(proc.stderr.strip().splitlines()[-1])
    assert last["event"] == "config_error" and "'zenoh.lease_ms'" in last["error"]


def test_every_service_takes_the_zenoh_example_flags():
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-m", "services.planner_service", "--help"], capture_output=True, text=True, timeout=50
    ).stdout
    for flag in ("--connect", "--mode", "--zenoh-config", "--listen", "--config", "--dev", "--device", "--geometry"):
        assert flag in out, flag
