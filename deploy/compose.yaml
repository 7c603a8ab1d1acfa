# T2H on one lab machine: every service its own container, all clients of one Zenoh router.
#   docker compose -f deploy/compose.yaml -f deploy/compose.sim.yaml up        # simulated hardware
#   docker compose -f deploy/compose.yaml -f deploy/compose.hardware.yaml up   # DIGITs + a Panda
# Ports and ids come from deploy/.env. See docs/deployment.md.
name: t2h

x-service: &service
  image: t2h:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  restart: unless-stopped
  stop_signal: SIGTERM
  stop_grace_period: 10s
  environment:
    T2H_ROBOT: ${T2H_ROBOT:-panda}
    T2H_ZENOH__CONNECT: '["tcp/router:7447"]'
  depends_on:
    router:
      condition: service_healthy

services:
  router:
    <<: *service
    command: ["router", "--set", 'router.listen=["tcp/0.0.0.0:7447"]']
    ports: ["${ZENOH_PORT:-7447}:7447"]
    depends_on: {}
    healthcheck:
      # the router has no liveliness token of its own: a client session that opens proves it is up
      test: ["CMD", "t2h", "health", "--router", "--set", 'zenoh.connect=["tcp/127.0.0.1:7447"]', "--timeout", "1"]
      interval: 5s
      timeout: 5s
      retries: 10
      start_period: 3s

  sensor:
    <<: *service
    command: ["sensor"]
    healthcheck: &health
      test: ["CMD-SHELL", "t2h health $$T2H_SERVICE --timeout 2"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 10s
    environment: &env
      T2H_ROBOT: ${T2H_ROBOT:-panda}
      T2H_ZENOH__CONNECT: '["tcp/router:7447"]'
      T2H_SERVICE: sensor

  haptics:
    <<: *service
    command: ["haptics"]
    healthcheck: *health
    environment: {<<: *env, T2H_SERVICE: haptics}

  autonomy:
    <<: *service
    command: ["autonomy"]
    healthcheck: *health
    environment: {<<: *env, T2H_SERVICE: autonomy}

  commander:
    <<: *service
    command: ["commander"]
    healthcheck: *health
    environment: {<<: *env, T2H_SERVICE: commander}

  quest-bridge:
    <<: *service
    command: ["quest-bridge"]
    ports: ["${QUEST_PORT:-10000}:10000"]
    healthcheck: *health
    environment: {<<: *env, T2H_SERVICE: quest_bridge}
