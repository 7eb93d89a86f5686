# The secure Zenoh profile (docs/security.md, "Zenoh: who may speak"): every link mutual TLS to the
# router, and the router's access control lets each process declare, reply and put only on its own
# keys. Each container reads its own identity's config and certificate from the profile folder:
#
#   agentvln secure init ./secure --host <the robot's name or address>    # once (docs/deployment.md)
#   sudo chown -R 10001:10001 ./secure       # the containers' user must read its key (0600)
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml up -d
#   AGENTVLN_ZENOH_CONFIG_FILE=./secure/cli.json5 agentvln skills list    # host CLIs: the cli identity
#
# Certificate paths in the configs are relative: zenohd and the ROS bridge read them from their
# working directory (the mounted folder), AgentVLN's processes beside the config file.
x-profile: &profile
  - ${AGENTVLN_SECURE_DIR:-./secure}:/etc/agentvln/zenoh:ro

services:
  router:
    command: ["-c", "/etc/agentvln/zenoh/router.json5"]  # listens on tls/0.0.0.0:7447, TLS only
    working_dir: /etc/agentvln/zenoh
    environment:  # read by `agentvln router` where docker-compose.offline.yml runs it (command below)
      AGENTVLN_ZENOH_CONFIG_FILE: /etc/agentvln/zenoh/router.json5
    volumes: *profile

  sim:
    environment: {AGENTVLN_ZENOH_CONFIG_FILE: /etc/agentvln/zenoh/sim.json5, AGENTVLN_ZENOH_CONNECT: tls/router:7447}
    volumes: *profile

  robot:
    environment: {AGENTVLN_ZENOH_CONFIG_FILE: /etc/agentvln/zenoh/robot.json5, AGENTVLN_ZENOH_CONNECT: tls/router:7447}
    volumes: *profile

  # on the host network: the router's published port (the router's certificate names localhost)
  ros-bridge:
    command: ["-c", "/etc/agentvln/zenoh/ros-bridge.json5", "-d", "${ROS_DOMAIN_ID:-0}"]
    working_dir: /etc/agentvln/zenoh
    volumes: *profile

  perception:
    environment: {AGENTVLN_ZENOH_CONFIG_FILE: /etc/agentvln/zenoh/perception.json5, AGENTVLN_ZENOH_CONNECT: tls/router:7447}
    volumes: *profile

  planner:
    environment: {AGENTVLN_ZENOH_CONFIG_FILE: /etc/agentvln/zenoh/planner.json5, AGENTVLN_ZENOH_CONNECT: tls/router:7447}
    volumes: *profile

  brain:
    environment: {AGENTVLN_ZENOH_CONFIG_FILE: /etc/agentvln/zenoh/brain.json5, AGENTVLN_ZENOH_CONNECT: tls/router:7447}
    volumes: *profile

  gateway:
    environment: {AGENTVLN_ZENOH_CONFIG_FILE: /etc/agentvln/zenoh/gateway.json5, AGENTVLN_ZENOH_CONNECT: tls/router:7447}
    volumes: *profile

  demo:
    environment: {AGENTVLN_ZENOH_CONFIG_FILE: /etc/agentvln/zenoh/demo.json5, AGENTVLN_ZENOH_CONNECT: tls/router:7447}
    volumes: *profile
