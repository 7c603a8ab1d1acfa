# The OPERATOR SITE, on its own (not an overlay): a remote operator over a WAN, or an operator PC
# on the lab's LAN next to an edge box that runs the robot site (deploy/compose.yaml).
#   docker compose -f deploy/compose.wan.yaml up -d          (podman-compose: the same arguments)
# The Quest bridge and this site's router; the router dials the robot site's router over mutual
# TLS (REMOTE_ROUTER in deploy/.env, the robot site's TLS port) with the operator's certificate and
# password, and listens on compose's private network and the host's loopback (ZENOH_PORT: for the
# bridge, which runs on the host's network; nothing to open in this site's firewall but the
# headset's port). The robot site runs compose.yaml.
# Files from `t2h certs` this site needs: ca.pem, operator.pem, operator-key.pem,
# operator-site-users.txt, operator.password (docs/deployment.md).
name: t2h-operator

x-operator-env: &operator-env
  T2H_ROBOT: ${T2H_ROBOT:-panda}
  T2H_ZENOH__CONNECT: '["tcp/router:7447"]'
  T2H_ZENOH__USER: operator
  T2H_ZENOH__PASSWORD_FILE: /etc/t2h/certs/operator.password
  T2H_HEALTH_FILE: /tmp/t2h-health

x-service: &service
  image: ${T2H_IMAGE:-t2h:latest}
  build:
    context: ..
    dockerfile: deploy/Dockerfile
    args:
      BASE: ${T2H_BASE_IMAGE:-docker.io/library/python:3.12-slim}
  restart: unless-stopped
  stop_signal: SIGTERM
  stop_grace_period: 10s
  environment: *operator-env
  healthcheck: &health
    test: ["CMD", "t2h-healthcheck"]
    interval: 5s
    timeout: 3s
    retries: 3
    start_period: 30s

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
    # plain TCP on the host's loopback only (the bridge); every session logs in, access control applies
    ports: ["127.0.0.1:${ZENOH_PORT:-7447}:7447"]
    # healthy while this router runs, whether or not the robot site answers (the WAN may be down:
    # the bridge then sends no vibration and the commander's watchdog stops the arm)
    healthcheck: {<<: *health, start_period: 10s}

  # On the host's network, as at the robot site (deploy/compose.yaml): the headset's own address
  # decides whether it may connect (loopback, `allow`, pairing).
  quest-bridge:
    <<: *service
    network_mode: host
    command: ["quest-bridge", "--set", 'quest_bridge.host="${QUEST_HOST:-127.0.0.1}"',
              "--set", "quest_bridge.port=${QUEST_PORT:-10000}"]
    environment:
      <<: *operator-env
      T2H_ZENOH__CONNECT: '["tcp/127.0.0.1:${ZENOH_PORT:-7447}"]'
    volumes:
      - ./certs/operator.password:/etc/t2h/certs/operator.password:ro
      - quest-bridge-state:/var/lib/t2h/state
    depends_on:
      router:
        condition: service_healthy

volumes:
  quest-bridge-state:
