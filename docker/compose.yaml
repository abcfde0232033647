# The qspm stack as containers on the simulated device (docker/README.md):
#   docker/build.sh && docker-compose -f docker/compose.yaml up -d
#   QSPM_CONNECT=tcp/127.0.0.1:7447 .venv/bin/qspm reset
# Every process is a container of the one qspm image; the services are Zenoh clients of the
# router, the only container with a published port. Two networks: `fabric` carries Zenoh,
# `devicebus` stands for the cables between the device and the machine that drives it (the
# encoder line and the Modbus line), so cutting a service off the fabric leaves its device
# link up, as it would be with real cables. Real hardware instead of the simulated device:
# add docker/compose.hardware.yaml. More planners: --scale planner=3.
# Variables: QSPM_IMAGE, QSPM_ROUTER_PORT, QSPM_SIM_START, QSPM_DEV.
version: "3.8"

x-service: &service
  image: ${QSPM_IMAGE:-qspm:latest}
  restart: unless-stopped          # a crashed service comes back; resets resume after it
  depends_on: [router]
  networks: [fabric]
  stop_grace_period: 10s           # the motor service disables the drives on SIGTERM
  environment:
    QSPM_CONNECT: tcp/router:7447
    QSPM_DEV: ${QSPM_DEV:-qspm1}
    QSPM_ENCODER_PORT: socket://sim:5001
    QSPM_MODBUS_PORT: socket://sim:5002

services:
  router:
    image: ${QSPM_IMAGE:-qspm:latest}
    restart: unless-stopped
    command: ["qspm-router", "-c", "/etc/qspm/zenohd.json5"]
    volumes: ["./zenohd.json5:/etc/qspm/zenohd.json5:ro"]
    ports: ["${QSPM_ROUTER_PORT:-7447}:7447"]
    networks: [fabric]

  sim:
    <<: *service
    depends_on: []
    networks: [devicebus]
    # The device starts at the paper's Table 1 trial 1 (a reset has somewhere to go).
    command: qspm --quiet sim --tcp-host 0.0.0.0 --encoder-tcp 5001 --modbus-tcp 5002 --ports /tmp/ports.json --start ${QSPM_SIM_START:--71.4 16.1 -74.4}

  encoder:
    <<: *service
    networks: [fabric, devicebus]
    command: ["qspm-encoder-service"]

  motor:
    <<: *service
    networks: [fabric, devicebus]
    command: ["qspm-motor-service"]

  planner:
    <<: *service
    command: ["qspm-planner-service"]

  orchestrator:
    <<: *service
    command: ["qspm-orchestrator-service"]

  recorder:
    <<: *service
    command: ["qspm-recorder", "--out", "/var/lib/qspm/recordings/session.mcap"]
    volumes: ["recordings:/var/lib/qspm/recordings"]

networks:
  fabric: {}
  devicebus:
    internal: true                 # the device's lines reach nothing else

volumes:
  recordings: {}
