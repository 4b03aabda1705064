# Local multi-agent testing: three swarmd daemons with simulated vehicles flying the thesis
# mission on one network, plus an optional Zenoh router (profile "zenoh"). From the repository:
#
#   mkdir -p runs/compose
#   SWARMD_UID=$(id -u) SWARMD_GID=$(id -g) SWARMD_START_AT=$(( $(date +%s) + 20 )) \
#       docker compose -f etc/compose.yaml up --build drone1 drone2 drone3
#
# Each daemon starts consensus at SWARMD_START_AT (unix time; 0 or unset: as soon as it has a
# pose), exits 0 after the mission, and leaves its MCAP file in runs/compose/ on the host
# (`swarmd log summary runs/compose/*.mcap`). The records folder is written as SWARMD_UID so the
# files are yours (default: the image's user, 10001). `docker compose -f etc/compose.yaml ps`
# shows each container's health (`swarmd ctl status` through the image's HEALTHCHECK).
#
# Written in a plain subset of YAML (block maps and lists, JSON-style flow lists, no anchors):
# tests/unit/test_container_files.py parses it without a YAML library, checks every command
# against the swarmd CLI, and tests/integration/test_netns.py runs exactly these commands, with
# this environment and these addresses, one network namespace per drone. No container engine
# ran any of it (see the README).
name: swarmd

services:
  router:
    image: eclipse/zenoh:1.1.0
    profiles: ["zenoh"]
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    networks:
      swarm:
        ipv4_address: 10.213.7.2

  drone1:
    build:
      context: ..
      dockerfile: Dockerfile
    image: swarmd:local
    command: ["run", "--config", "/config/compose/drone1.toml"]
    user: "${SWARMD_UID:-10001}:${SWARMD_GID:-10001}"
    environment:
      SWARMD_CONTROL_AUTOSTART_AT: "${SWARMD_START_AT:-0}"
    volumes:
      - "./:/config:ro"
      - "../runs/compose:/records"
    networks:
      swarm:
        ipv4_address: 10.213.7.11

  drone2:
    image: swarmd:local
    depends_on: ["drone1"]
    command: ["run", "--config", "/config/compose/drone2.toml"]
    user: "${SWARMD_UID:-10001}:${SWARMD_GID:-10001}"
    environment:
      SWARMD_CONTROL_AUTOSTART_AT: "${SWARMD_START_AT:-0}"
    volumes:
      - "./:/config:ro"
      - "../runs/compose:/records"
    networks:
      swarm:
        ipv4_address: 10.213.7.12

  drone3:
    image: swarmd:local
    depends_on: ["drone1"]
    command: ["run", "--config", "/config/compose/drone3.toml"]
    user: "${SWARMD_UID:-10001}:${SWARMD_GID:-10001}"
    environment:
      SWARMD_CONTROL_AUTOSTART_AT: "${SWARMD_START_AT:-0}"
    volumes:
      - "./:/config:ro"
      - "../runs/compose:/records"
    networks:
      swarm:
        ipv4_address: 10.213.7.13

networks:
  swarm:
    ipam:
      config:
        - subnet: 10.213.7.0/24
