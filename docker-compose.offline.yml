# For sites that cannot pull images (air-gapped robots, CI here): the router is this project's own
# image running `agentvln router` (a Zenoh router in the same zenoh release as zenohd 1.10) instead
# of eclipse/zenoh. Build the image first (docs/deployment.md: base image from Debian's packages),
# then:
#
#   docker compose -f docker-compose.yml -f docker-compose.offline.yml up -d
services:
  router:
    image: ${AGENTVLN_IMAGE:-agentvln:latest}
    command: ["router", "--listen", "tcp/0.0.0.0:7447"]
    healthcheck:
      test: ["CMD", "python3", "-c", "import socket; socket.create_connection(('127.0.0.1', 7447), 3).close()"]
      interval: 5s
      timeout: 5s
      retries: 12
      start_period: 5s
