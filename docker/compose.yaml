# The two-service demo: the offboard server and one vehicle flying setup A with RIBE,
# on a private network of their own. From the repository root:
#
#   mkdir -p docker/out
#   docker compose -f docker/compose.yaml up --build --exit-code-from onboard
#
# The vehicle writes docker/out/ribe/metrics.json. docker/README.md has the details.
name: uwb-ibe

services:
  offboard:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        - PIP_EXTRA_INDEX_URL  # passed through from your shell when set (docker/README.md)
    # Listens on every interface of its container, and the only network it is on is the private
    # one below; no `ports:`, so nothing outside the compose network reaches it. The link is not
    # encrypted (CURVE, --curve-keys, is not wired in here yet): the server warns so at start-up.
    command: offboard serve --bind tcp://0.0.0.0:5555
    init: true  # forwards `docker compose stop` (SIGTERM) to the server, which then shuts down cleanly
    networks:
      - uwb-ibe
    healthcheck:
      # Healthy once the ROUTER socket accepts TCP connections.
      test: ["CMD", "python", "-c", "import socket; socket.create_connection(('127.0.0.1', 5555), timeout=2).close()"]
      interval: 5s
      timeout: 3s
      retries: 3
      start_period: 60s

  onboard:
    build:
      context: ..
      dockerfile: docker/Dockerfile
      args:
        - PIP_EXTRA_INDEX_URL
    command: >-
      onboard fly --setup A --framework ribe --iterations 10 --seed 0
      --server tcp://offboard:5555 --out /out/ribe --timeout 120
    depends_on:
      offboard:
        condition: service_healthy  # the server is bound before the vehicle says hello
    init: true
    # The image's user is uid/gid 1000; set UWB_IBE_UID / UWB_IBE_GID to your own ids (id -u, id -g)
    # so that the metrics written into the bind mount are yours.
    user: "${UWB_IBE_UID:-1000}:${UWB_IBE_GID:-1000}"
    volumes:
      - ./out:/out  # relative to this file: docker/out on the host
    networks:
      - uwb-ibe

networks:
  uwb-ibe:
    internal: true  # no route out of it: the services talk to each other and to nothing else
