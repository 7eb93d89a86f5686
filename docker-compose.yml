# docker compose up: the AgentVLN system. zenohd (the eclipse/zenoh image) is the router; every
# AgentVLN service is one process of the same image, running the same `agentvln ...` command that
# `agentvln up` and the tests run as local processes.
#
#   export AGENTVLN_GATEWAY_TOKEN=$(python3 -c 'import secrets; print(secrets.token_urlsafe(24))')
#   docker compose up -d            # profile "sim" (the simulator body) comes from .env
#   open http://127.0.0.1:8080/     # dashboard; POST /v1/tasks with the token
#   agentvln skills list --connect tcp/127.0.0.1:7447
#   docker compose down -v          # containers, network and the gateway's volume
#
# No image registry (air-gapped, CI): docker-compose.offline.yml runs the router from this image;
# docs/deployment.md builds the base image from Debian's packages. tests/deploy/test_compose.py
# runs this file that way under a real engine. Variables: AGENTVLN_IMAGE, AGENTVLN_GATEWAY_PUBLISH,
# AGENTVLN_ROUTER_PUBLISH, AGENTVLN_MEMLOCK, AGENTVLN_BODY, AGENTVLN_BRAIN_BACKEND (docs/deployment.md).
#
# Healthchecks: `python3 -m agentvln.shared.probe <service>/<skill>` (a describe query through the
# router, ~0.15 s of CPU; `agentvln skills describe` answers the same at ~1 s) and the gateway's /healthz.
#
# Wiring is explicit: every process connects to tcp/router:7447 (no multicast scouting, which
# Docker bridge networks drop). Zenoh shared memory needs one /dev/shm, so every service joins
# the router's IPC namespace. The body is a profile:
#   sim   (default, .env)  the simulator
#   robot                  a real robot: the RealSense + ROS 2 body and zenoh-bridge-ros2dds to the
#                          robot's ROS graph (Unitree Go2 + D455 by default; docs/deploy-go2.md):
#       COMPOSE_PROFILES=robot AGENTVLN_BODY=robot docker compose up -d

# Every container runs unprivileged: the project image as its user agentvln (uid 10001), zenohd as
# that same uid (its shared-memory segments are then the services' own), no capabilities, and no
# setuid escalation.
x-unprivileged: &unprivileged
  cap_drop: [ALL]
  security_opt: ["no-new-privileges:true"]

x-agentvln: &agentvln
  <<: *unprivileged
  image: ${AGENTVLN_IMAGE:-agentvln:latest}
  build: .
  restart: unless-stopped
  ipc: "service:router"
  # Zenoh mlock()s its shared-memory pools (16 MiB each, ~33 MiB a process); Docker's default 8 MiB
  # limit is below one pool. -1 is no limit. A host whose dockerd may not raise limits (a sandboxed
  # engine: "error setting rlimit type 8") sets AGENTVLN_MEMLOCK to its own limit in bytes, and the
  # services then run without zenoh shared memory (docs/deployment.md).
  ulimits: &memlock
    memlock:
      soft: ${AGENTVLN_MEMLOCK:--1}
      hard: ${AGENTVLN_MEMLOCK:--1}
  environment: &env
    AGENTVLN_ZENOH_CONNECT: tcp/router:7447
    AGENTVLN_ROBOT: ${AGENTVLN_ROBOT:-robot0}
    AGENTVLN_LOG_LEVEL: ${AGENTVLN_LOG_LEVEL:-INFO}
    AGENTVLN_BRAIN_BODY: ${AGENTVLN_BODY:-sim}
    AGENTVLN_PLANNER_BODY: ${AGENTVLN_BODY:-sim}
    AGENTVLN_PERCEPTION_BODY: ${AGENTVLN_BODY:-sim}
    AGENTVLN_GATEWAY_BODY: ${AGENTVLN_BODY:-sim}
  depends_on:
    - router

services:
  router:
    <<: *unprivileged
    image: eclipse/zenoh:1.10.2
    user: "10001:10001"  # the image's default is root; zenohd needs no privilege (port 7447, /dev/shm)
    restart: unless-stopped
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    # for sites without an image registry: docker-compose.offline.yml runs `agentvln router` instead
    ports:
      - "${AGENTVLN_ROUTER_PUBLISH:-127.0.0.1:7447}:7447"
    ipc: shareable
    ulimits: *memlock
    shm_size: "1g"  # zenoh's pools: 16 MiB a process

  sim:
    <<: *agentvln
    profiles: ["sim"]
    command: ["serve", "sim"]
    environment:
      <<: *env
      AGENTVLN_SIM_SCENE: ${AGENTVLN_SIM_SCENE:-apt1-000000}
      MUJOCO_GL: ${MUJOCO_GL:-egl}
    volumes:
      - ./episodes:/opt/agentvln/episodes:ro
    healthcheck:
      test: ["CMD", "python3", "-m", "agentvln.shared.probe", "sim/observe"]
      interval: 10s
      timeout: 15s
      retries: 6
      start_period: 30s

  robot:
    <<: *agentvln
    profiles: ["robot"]
    command: ["serve", "robot"]
    environment:
      <<: *env
      AGENTVLN_ROBOT_CAMERA: ${AGENTVLN_ROBOT_CAMERA:-realsense}
      AGENTVLN_ROBOT_ROS_NAMESPACE: ${AGENTVLN_ROBOT_ROS_NAMESPACE:-}
      AGENTVLN_ROBOT_ODOM_TOPIC: ${AGENTVLN_ROBOT_ODOM_TOPIC:-/rtabmap/odom}
      AGENTVLN_ROBOT_CMD_VEL_TOPIC: ${AGENTVLN_ROBOT_CMD_VEL_TOPIC:-/cmd_vel}
    # the D455 over USB (video4linux and the USB bus); nothing else of the host
    devices:
      - /dev/bus/usb:/dev/bus/usb
    device_cgroup_rules:
      - "c 81:* rmw"
      - "c 189:* rmw"
    # stop on shutdown: SIGTERM makes the body send zero velocity before it exits
    stop_signal: SIGTERM
    stop_grace_period: 5s
    healthcheck:
      test: ["CMD", "python3", "-m", "agentvln.shared.probe", "robot/observe"]
      interval: 10s
      timeout: 15s
      retries: 6
      start_period: 20s

  # The robot's ROS 2 graph as Zenoh keys (/cmd_vel -> cmd_vel): DDS needs the host network, so the
  # bridge reaches the router through its published port.
  ros-bridge:
    image: ${ZENOH_BRIDGE_ROS2DDS_IMAGE:-eclipse/zenoh-bridge-ros2dds:1.7.1}
    profiles: ["robot"]
    restart: unless-stopped
    network_mode: host
    command: ["-m", "client", "-e", "tcp/127.0.0.1:7447", "--no-multicast-scouting",
              "-d", "${ROS_DOMAIN_ID:-0}"]
    depends_on:
      - router

  perception:
    <<: *agentvln
    command: ["serve", "perception"]
    environment:
      <<: *env
      # camera height, intrinsics and robot radius come from the body (body/info), not from here.
      # A detector that does not read the simulator (learned, owlv2) reads its folder from ./models:
      # name it in a docker-compose.override.yml (docs/deployment.md, "volumes")
    volumes:
      - ./models:/opt/agentvln/models:ro
    healthcheck:
      test: ["CMD", "python3", "-m", "agentvln.shared.probe", "perception/perceive"]
      interval: 10s
      timeout: 15s
      retries: 6
      start_period: 20s

  planner:
    <<: *agentvln
    command: ["serve", "planner"]
    healthcheck:
      test: ["CMD", "python3", "-m", "agentvln.shared.probe", "planner/navigate"]
      interval: 10s
      timeout: 15s
      retries: 6
      start_period: 20s

  brain:
    <<: *agentvln
    command: ["serve", "brain"]
    environment:
      <<: *env
      AGENTVLN_BRAIN_BACKEND: ${AGENTVLN_BRAIN_BACKEND:-rules}
      AGENTVLN_BRAIN_OPENAI_BASE_URL: ${AGENTVLN_BRAIN_OPENAI_BASE_URL:-http://host.docker.internal:8000/v1}
    volumes:
      - ./models:/opt/agentvln/models:ro
    healthcheck:
      test: ["CMD", "python3", "-m", "agentvln.shared.probe", "brain/submit"]
      interval: 10s
      timeout: 15s
      retries: 6
      start_period: 20s

  gateway:
    <<: *agentvln
    command: ["serve", "gateway"]
    environment:
      <<: *env
      AGENTVLN_GATEWAY_HOST: 0.0.0.0
      AGENTVLN_GATEWAY_PORT: "8080"
      AGENTVLN_GATEWAY_DATA_DIR: /data
      AGENTVLN_GATEWAY_TOKEN: ${AGENTVLN_GATEWAY_TOKEN:?set AGENTVLN_GATEWAY_TOKEN (a long random string; see README)}
    ports:
      - "${AGENTVLN_GATEWAY_PUBLISH:-127.0.0.1:8080}:8080"
    volumes:
      - agentvln-data:/data
    healthcheck:
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/healthz', timeout=3)"]
      interval: 10s
      timeout: 15s
      retries: 6
      start_period: 10s
    depends_on:
      router:
        condition: service_started
      brain:
        condition: service_healthy

  demo:
    <<: *agentvln
    profiles: ["demo"]
    command: ["serve", "examples/demo_service.py:SERVICE"]

volumes:
  agentvln-data:  # the gateway's SQLite task records and decision frames
