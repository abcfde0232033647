# Real hardware instead of the simulated device: the Arduino's USB serial port goes into
# the encoder container, the RS-485 adapter into the motor container, and the device file
# (calibration, drive ids, limits) into every service.
#   QSPM_ENCODER_TTY=/dev/ttyACM0 QSPM_MODBUS_TTY=/dev/ttyUSB0 QSPM_DEVICE_FILE=$PWD/device.toml \
#     docker-compose -f docker/compose.yaml -f docker/compose.hardware.yaml up -d
# A device path that does not exist stops `up` with docker's error naming it; nothing starts moving.
version: "3.8"

x-device: &device
  QSPM_DEVICE: /etc/qspm/device.toml

services:
  sim:
    profiles: ["simulated-device"]   # not started: the real device is attached
  encoder:
    devices: ["${QSPM_ENCODER_TTY:-/dev/ttyACM0}:/dev/ttyACM0"]
    volumes: ["${QSPM_DEVICE_FILE:?set QSPM_DEVICE_FILE to the device TOML}:/etc/qspm/device.toml:ro"]
    environment:
      <<: *device
      QSPM_ENCODER_PORT: /dev/ttyACM0
  motor:
    devices: ["${QSPM_MODBUS_TTY:-/dev/ttyUSB0}:/dev/ttyUSB0"]
    volumes: ["${QSPM_DEVICE_FILE:?set QSPM_DEVICE_FILE to the device TOML}:/etc/qspm/device.toml:ro"]
    environment:
      <<: *device
      QSPM_MODBUS_PORT: /dev/ttyUSB0
  planner:
    volumes: ["${QSPM_DEVICE_FILE:?set QSPM_DEVICE_FILE to the device TOML}:/etc/qspm/device.toml:ro"]
    environment: *device
  orchestrator:
    volumes: ["${QSPM_DEVICE_FILE:?set QSPM_DEVICE_FILE to the device TOML}:/etc/qspm/device.toml:ro"]
    environment: *device
  recorder:
    volumes:
      - "recordings:/var/lib/qspm/recordings"
      - "${QSPM_DEVICE_FILE:?set QSPM_DEVICE_FILE to the device TOML}:/etc/qspm/device.toml:ro"
    environment: *device
