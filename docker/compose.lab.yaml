# A second ("lab") router on its own network, peered with the device's router: clients on
# the lab side reach the device only through it.
#   docker-compose -f docker/compose.yaml -f docker/compose.lab.yaml up -d
#   QSPM_CONNECT=tcp/127.0.0.1:7448 .venv/bin/qspm reset
version: "3.8"

services:
  lab-router:
    image: ${QSPM_IMAGE:-qspm:latest}
    restart: unless-stopped
    depends_on: [router]
    command: ["qspm-router", "-c", "/etc/qspm/lab-router.json5"]
    volumes: ["./lab-router.json5:/etc/qspm/lab-router.json5:ro"]
    ports: ["${QSPM_LAB_ROUTER_PORT:-7448}:7447"]
    networks: [fabric, lab]        # fabric: its link to the device's router; lab: its clients

networks:
  lab: {}
