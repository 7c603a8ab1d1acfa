# The OPERATOR SITE of remote teleoperation, on its own (not an overlay):
#   docker compose -f deploy/compose.wan.yaml up
# The Quest bridge and this site's router; the router dials the robot site's router over mutual
# TLS (REMOTE_ROUTER in deploy/.env, the robot site's TLS port) with the operator's certificate and
# password, and listens only on compose's private network (no Zenoh port is published here, nothing
# to open in this site's firewall but the headset's port). The robot site runs compose.yaml.
# Files from `t2h certs` this site needs: ca.pem, operator.pem, operator-key.pem,
# operator-site-users.txt, operator.password (docs/deployment.md).
name: t2h-operator

x-operator-env: &operator-env
  T2H_ROBOT: ${T2H_ROBOT:-panda}
  T2H_ZENOH__CONNECT: '["tcp/router:7447"]'
  T2H_ZENOH__USER: operator
  T2H_ZENOH__PASSWORD_FILE: /etc/t2h/certs/operator.password

x-service: &service
  image: t2h:latest
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  restart: unless-stopped
  stop_signal: SIGTERM
  stop_grace_period: 10s
  environment: *operator-env

services:
  router:
    <<: *service
    command: ["router", "--set", 'router.listen=["tcp/0.0.0.0:7447"]',
              "--set", 'router.connect=["${REMOTE_ROUTER}"]',
              "--set", 'router.config_file="/etc/t2h/zenoh-operator.json5"',
              "--set", "router.user=operator", "--set", 'router.password_file="/etc/t2h/certs/operator.password"']
    volumes:
      - ./zenoh-operator.json5:/etc/t2h/zenoh-operator.json5:ro
      - ./certs/ca.pem:/etc/t2h/certs/ca.pem:ro
      - ./certs/operator.pem:/etc/t2h/certs/operator.pem:ro
      - ./certs/operator-key.pem:/etc/t2h/certs/operator-key.pem:ro
      - ./certs/operator-site-users.txt:/etc/t2h/certs/operator-site-users.txt:ro
      - ./certs/operator.password:/etc/t2h/certs/operator.password:ro
    healthcheck:
      test: ["CMD", "t2h", "health", "--router", "--set", 'zenoh.connect=["tcp/127.0.0.1:7447"]', "--timeout", "1"]
      interval: 5s
      timeout: 5s
      retries: 10
      start_period: 3s

  quest-bridge:
    <<: *service
    command: ["quest-bridge"]
    ports: ["${QUEST_PORT:-10000}:10000"]
    environment: {<<: *operator-env, T2H_SERVICE: quest_bridge}
    volumes:
      - ./certs/operator.password:/etc/t2h/certs/operator.password:ro
    healthcheck:
      test: ["CMD-SHELL", "t2h health $$T2H_SERVICE --timeout 2"]
      interval: 10s
      timeout: 8s
      retries: 3
      start_period: 10s
    depends_on:
      router:
        condition: service_healthy
