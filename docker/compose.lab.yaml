# A second ("lab") router on its own network, peered with the device's router: clients on
# the lab side reach the device only through it.
#   docker-compose -f docker/compose.yaml -f docker/compose.lab.yaml up -d
#   QSPM_CERTS=docker/certs QSPM_CONNECT=tls/127.0.0.1:7448 .venv/bin/qspm reset
version: "3.8"

services:
  lab-router:
    image: ${QSPM_IMAGE:-qspm:latest}
    restart: unless-stopped
    depends_on: [router]
    command: ["qspm-router", "-c", "/etc/qspm/lab-router.json5", "--certs", "/certs"]
    volumes:
      - {type: bind, source: ./lab-router.json5, target: /etc/qspm/lab-router.json5, read_only: true}
      - {type: bind, source: "${QSPM_CERTS_DIR:-./certs}/access_control.json5", target: /certs/access_control.json5, read_only: true}
      - {type: bind, source: "${QSPM_CERTS_DIR:-./certs}/ca.pem", target: /certs/ca.pem, read_only: true}
      - {type: bind, source: "${QSPM_CERTS_DIR:-./certs}/qspm-router.pem", target: /certs/qspm-router.pem, read_only: true}
      - {type: bind, source: "${QSPM_CERTS_DIR:-./certs}/qspm-router-key.pem", target: /certs/qspm-router-key.pem, read_only: true}
    ports: ["${QSPM_LAB_ROUTER_PORT:-7448}:7447"]
    networks: [fabric, lab]        # fabric: its link to the device's router; lab: its clients

networks:
  lab: {}
