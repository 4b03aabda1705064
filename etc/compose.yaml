# Local multi-agent testing: swarmd daemons with simulated vehicles flying the thesis mission on
# one network. Three sets of the same three drones, one per transport and vehicle:
#
#   (no profile)     drone1 drone2 drone3             udp://, sim:// vehicles
#   profile zenoh    router, drone1-zenoh ...         zenoh:// clients of a Zenoh router
#   profile mavlink  drone1-mavlink ..., autopilot1..3  udp://, each drone flying a simulated
#                                                     PX4 (`swarmd sim-autopilot`) over MAVLink 2
#
# From the repository (name the services of one set: named services start whatever their
# profile):
#
#   mkdir -p runs/compose
#   SWARMD_UID=$(id -u) SWARMD_GID=$(id -g) SWARMD_START_AT=$(( $(date +%s) + 20 )) \
#       docker compose -f etc/compose.yaml up --build drone1 drone2 drone3
#   (or: ... up --build router drone1-zenoh drone2-zenoh drone3-zenoh
#    or: ... up --build drone1-mavlink drone2-mavlink drone3-mavlink autopilot1 autopilot2 autopilot3)
#
# Each daemon starts consensus at SWARMD_START_AT (unix time; 0 or unset: as soon as it has a
# pose), exits 0 after the mission, and leaves its MCAP file in runs/compose/ on the host
# (`swarmd log summary runs/compose/*.mcap`). The records folder is written as SWARMD_UID so the
# files are yours (default: the image's user, 10001). `docker compose -f etc/compose.yaml ps`
# shows each container's health (`swarmd ctl status` through the image's HEALTHCHECK). The
# router and the autopilots keep running until `docker compose -f etc/compose.yaml down`.
#
# Written in a plain subset of YAML (block maps and lists, JSON-style flow lists, no anchors):
# tests/unit/test_container_files.py parses it without a YAML library, checks every command
# against the swarmd CLI, and tests/integration/test_netns.py runs exactly these commands, with
# this environment and these addresses, one network namespace per service (for the router: a
# Python Zenoh session in router mode on the same config file; no zenohd is installed there).
# No container engine ran any of it (see the README).
name: swarmd

services:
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

  # the Zenoh router of the zenoh:// drones (its config: etc/compose/router.json5)
  router:
    image: eclipse/zenoh:1.1.0
    profiles: ["zenoh"]
    command: ["-c", "/config/compose/router.json5"]
    volumes:
      - "./:/config:ro"
    networks:
      swarm:
        ipv4_address: 10.213.7.2

  drone1-zenoh:
    build:
      context: ..
      dockerfile: Dockerfile
    image: swarmd:local
    profiles: ["zenoh"]
    depends_on: ["router"]
    working_dir: /config
    command: ["run", "--config", "/config/compose/drone1-zenoh.toml"]
    user: "${SWARMD_UID:-10001}:${SWARMD_GID:-10001}"
    environment:
      SWARMD_CONTROL_AUTOSTART_AT: "${SWARMD_START_AT:-0}"
    volumes:
      - "./:/config:ro"
      - "../runs/compose:/records"
    networks:
      swarm:
        ipv4_address: 10.213.7.21

  drone2-zenoh:
    image: swarmd:local
    profiles: ["zenoh"]
    depends_on: ["router", "drone1-zenoh"]
    working_dir: /config
    command: ["run", "--config", "/config/compose/drone2-zenoh.toml"]
    user: "${SWARMD_UID:-10001}:${SWARMD_GID:-10001}"
    environment:
      SWARMD_CONTROL_AUTOSTART_AT: "${SWARMD_START_AT:-0}"
    volumes:
      - "./:/config:ro"
      - "../runs/compose:/records"
    networks:
      swarm:
        ipv4_address: 10.213.7.22

  drone3-zenoh:
    image: swarmd:local
    profiles: ["zenoh"]
    depends_on: ["router", "drone1-zenoh"]
    working_dir: /config
    command: ["run", "--config", "/config/compose/drone3-zenoh.toml"]
    user: "${SWARMD_UID:-10001}:${SWARMD_GID:-10001}"
    environment:
      SWARMD_CONTROL_AUTOSTART_AT: "${SWARMD_START_AT:-0}"
    volumes:
      - "./:/config:ro"
      - "../runs/compose:/records"
    networks:
      swarm:
        ipv4_address: 10.213.7.23

  # One simulated PX4 per drone, on the ground below the start of its trajectory (local NED,
  # yaw from north; "--start=" as a negative number is not an option), as `swarmd demo
  # --vehicle mavlink` places them (swarmd/sim/launcher.py). Each shares its drone's network
  # stack, as a flight controller sits on the companion computer's own link: the drone reaches
  # it on 127.0.0.1, and losing the swarm network does not cut the vehicle link.
  autopilot1:
    image: swarmd:local
    profiles: ["mavlink"]
    network_mode: "service:drone1-mavlink"
    command: ["sim-autopilot", "--flavour", "px4", "--listen", "udp://127.0.0.1:14580", "--start=2.25,-1.25,0.0", "--yaw", "1.5707963267948966"]
    user: "${SWARMD_UID:-10001}:${SWARMD_GID:-10001}"

  autopilot2:
    image: swarmd:local
    profiles: ["mavlink"]
    network_mode: "service:drone2-mavlink"
    command: ["sim-autopilot", "--flavour", "px4", "--listen", "udp://127.0.0.1:14580", "--start=2.25,1.25,0.0", "--yaw", "1.5707963267948966"]
    user: "${SWARMD_UID:-10001}:${SWARMD_GID:-10001}"

  autopilot3:
    image: swarmd:local
    profiles: ["mavlink"]
    network_mode: "service:drone3-mavlink"
    command: ["sim-autopilot", "--flavour", "px4", "--listen", "udp://127.0.0.1:14580", "--start=-0.25,-1.25,0.0", "--yaw", "1.5707963267948966"]
    user: "${SWARMD_UID:-10001}:${SWARMD_GID:-10001}"

  drone1-mavlink:
    build:
      context: ..
      dockerfile: Dockerfile
    image: swarmd:local
    profiles: ["mavlink"]
    command: ["run", "--config", "/config/compose/drone1-mavlink.toml"]
    user: "${SWARMD_UID:-10001}:${SWARMD_GID:-10001}"
    environment:
      SWARMD_CONTROL_AUTOSTART_AT: "${SWARMD_START_AT:-0}"
    volumes:
      - "./:/config:ro"
      - "../runs/compose:/records"
    networks:
      swarm:
        ipv4_address: 10.213.7.31

  drone2-mavlink:
    image: swarmd:local
    profiles: ["mavlink"]
    depends_on: ["drone1-mavlink"]
    command: ["run", "--config", "/config/compose/drone2-mavlink.toml"]
    user: "${SWARMD_UID:-10001}:${SWARMD_GID:-10001}"
    environment:
      SWARMD_CONTROL_AUTOSTART_AT: "${SWARMD_START_AT:-0}"
    volumes:
      - "./:/config:ro"
      - "../runs/compose:/records"
    networks:
      swarm:
        ipv4_address: 10.213.7.32

  drone3-mavlink:
    image: swarmd:local
    profiles: ["mavlink"]
    depends_on: ["drone1-mavlink"]
    command: ["run", "--config", "/config/compose/drone3-mavlink.toml"]
    user: "${SWARMD_UID:-10001}:${SWARMD_GID:-10001}"
    environment:
      SWARMD_CONTROL_AUTOSTART_AT: "${SWARMD_START_AT:-0}"
    volumes:
      - "./:/config:ro"
      - "../runs/compose:/records"
    networks:
      swarm:
        ipv4_address: 10.213.7.33

networks:
  swarm:
    ipam:
      config:
        - subnet: 10.213.7.0/24
