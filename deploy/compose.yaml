# T2H at the robot site: every service its own container, all clients of one Zenoh router.
#   docker compose -f deploy/compose.yaml -f deploy/compose.sim.yaml up        # simulated hardware
#   docker compose -f deploy/compose.yaml -f deploy/compose.hardware.yaml up   # DIGITs + a Panda
# First make the certificates and passwords: t2h certs --out deploy/certs --robot-host <this host>.
# Plain TCP (7447) stays on compose's private network and the host's loopback; other machines
# (a remote operator site, a viewer) reach the router only over mutual TLS on ${ZENOH_TLS_PORT}.
# Every session logs in (user robot for the services, operator for the bridge), and the router's
# access control (zenoh-robot.json5) decides who may publish what. Ports and ids: deploy/.env.
# See docs/deployment.md.
name: t2h

x-robot-env: &robot-env
  T2H_ROBOT: ${T2H_ROBOT:-panda}
  T2H_ZENOH__CONNECT: '["tcp/router:7447"]'
  T2H_ZENOH__USER: robot
  T2H_ZENOH__PASSWORD_FILE: /etc/t2h/certs/robot.password

x-service: &service
  image: t2h:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  restart: unless-stopped
  stop_signal: SIGTERM
  stop_grace_period: 10s
  environment: *robot-env
  # each container gets only the secret it logs in with (never the CA key)
  volumes:
    - ./certs/robot.password:/etc/t2h/certs/robot.password:ro
  depends_on:
    router:
      condition: service_healthy

services:
  router:
    <<: *service
    command: ["router", "--set", 'router.listen=["tcp/0.0.0.0:7447","tls/0.0.0.0:7448"]',
              "--set", 'router.config_file="/etc/t2h/zenoh-robot.json5"']
    # 7447: loopback only (containers on the host network, e.g. the franky commander); 7448: TLS, the outside
    ports: ["127.0.0.1:${ZENOH_PORT:-7447}:7447", "${ZENOH_TLS_PORT:-7448}:7448"]
    volumes:
      - ./zenoh-robot.json5:/etc/t2h/zenoh-robot.json5:ro
      - ./certs/ca.pem:/etc/t2h/certs/ca.pem:ro
      - ./certs/robot-site.pem:/etc/t2h/certs/robot-site.pem:ro
      - ./certs/robot-site-key.pem:/etc/t2h/certs/robot-site-key.pem:ro
      - ./certs/robot-site-users.txt:/etc/t2h/certs/robot-site-users.txt:ro
      - ./certs/robot.password:/etc/t2h/certs/robot.password:ro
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
    environment: {<<: *robot-env, T2H_SERVICE: sensor}

  haptics:
    <<: *service
    command: ["haptics"]
    healthcheck: *health
    environment: {<<: *robot-env, T2H_SERVICE: haptics}

  autonomy:
    <<: *service
    command: ["autonomy"]
    healthcheck: *health
    environment: {<<: *robot-env, T2H_SERVICE: autonomy}

  commander:
    <<: *service
    command: ["commander"]
    healthcheck: *health
    environment: {<<: *robot-env, T2H_SERVICE: commander}

  quest-bridge:
    <<: *service
    command: ["quest-bridge"]
    ports: ["${QUEST_PORT:-10000}:10000"]
    healthcheck: *health
    # the bridge speaks for the operator (the headset is on this site's Wi-Fi)
    environment:
      <<: *robot-env
      T2H_ZENOH__USER: operator
      T2H_ZENOH__PASSWORD_FILE: /etc/t2h/certs/operator.password
      T2H_SERVICE: quest_bridge
    volumes:
      - ./certs/operator.password:/etc/t2h/certs/operator.password:ro
