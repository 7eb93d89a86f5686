# docker compose up: the AgentVLN system. Each service is one process of the same image,
# running the same `agentvln ...` command the embedded default and the tests run locally.
#
# Zenoh shared memory needs one /dev/shm for all processes: every service joins the router's
# IPC namespace. Probe skills from the host with
#   agentvln skills list --connect tcp/127.0.0.1:7447
#
# The gateway joins this file as their issues land (see
# services/<name>/README.md). `--profile demo` adds the framework's demo skill service.

x-agentvln: &agentvln
  image: agentvln:latest
  build: .
  restart: unless-stopped
  ipc: "service:router"
  environment:
    AGENTVLN_ZENOH_CONNECT: tcp/router:7447
    AGENTVLN_ROBOT: ${AGENTVLN_ROBOT:-robot0}
    AGENTVLN_LOG_LEVEL: ${AGENTVLN_LOG_LEVEL:-INFO}
  depends_on:
    - router

services:
  router:
    image: agentvln:latest
    build: .
    restart: unless-stopped
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    ports:
      - "127.0.0.1:7447:7447"
    ipc: shareable
    shm_size: "512m"

  sim:
    <<: *agentvln
    command: ["serve", "sim"]
    environment:
      AGENTVLN_ZENOH_CONNECT: tcp/router:7447
      AGENTVLN_ROBOT: ${AGENTVLN_ROBOT:-robot0}
      AGENTVLN_LOG_LEVEL: ${AGENTVLN_LOG_LEVEL:-INFO}
      AGENTVLN_SIM_SCENE: ${AGENTVLN_SIM_SCENE:-apt1-000000}
      MUJOCO_GL: ${MUJOCO_GL:-egl}

  perception:
    <<: *agentvln
    command: ["serve", "perception"]

  planner:
    <<: *agentvln
    command: ["serve", "planner"]

  brain:
    <<: *agentvln
    command: ["serve", "brain"]

  demo:
    <<: *agentvln
    profiles: ["demo"]
    command: ["serve", "examples/demo_service.py:SERVICE"]
