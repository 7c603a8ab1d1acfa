# T2H at the robot site: every service its own container, all clients of one Zenoh router, all
# built from the one image (deploy/Dockerfile), the command picking the role.
#   make compose-up                                                    # simulated, one machine (below)
#   docker compose -f deploy/compose.yaml -f deploy/compose.sim.yaml --profile operator up -d
#   docker compose -f deploy/compose.yaml -f deploy/compose.hardware.yaml up -d     # DIGITs + a Panda
# `podman-compose` takes the same arguments (deploy/compose.sh picks whichever engine is present).
# Profile "operator": the Quest bridge, when the headset is at this site. Without it this is the
# robot site of a remote operator (deploy/compose.wan.yaml at the operator's site).
# First make the certificates and passwords: t2h certs --out deploy/certs --robot-host <this host>.
# Plain TCP (7447) stays on compose's private network and the host's loopback; other machines
# (a remote operator site, a viewer) reach the router only over mutual TLS on ${ZENOH_TLS_PORT}.
# Every session logs in (user robot for the services, operator for the bridge), and the router's
# access control (zenoh-robot.json5) decides who may publish what. Ports, ids and names: deploy/.env.
# Only what both Docker Compose and podman-compose implement is used here (docs/deployment.md).
# See docs/deployment.md.
name: t2h

x-robot-env: &robot-env
  T2H_ROBOT: ${T2H_ROBOT:-panda}
  T2H_ZENOH__CONNECT: '["tcp/router:7447"]'
  T2H_ZENOH__USER: robot
  T2H_ZENOH__PASSWORD_FILE: /etc/t2h/certs/robot.password
  # rewritten every second while the service runs and reaches the router: the healthcheck reads its age
  # (and says which start of the container wrote it: never healthy on a predecessor's file)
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
  environment: *robot-env
  # each container gets only the secret it logs in with (never the CA key)
  volumes:
    - ./certs/robot.password:/etc/t2h/certs/robot.password:ro
  # a healthcheck costs a few processes and ~2 ms of CPU (deploy/healthcheck.sh): no Zenoh session
  healthcheck: &health
    test: ["CMD", "t2h-healthcheck"]
    interval: 5s
    timeout: 3s
    retries: 3
    start_period: 30s
  depends_on:
    router:
      condition: service_healthy

services:
  router:
    <<: *service
    command: ["router", "--set", 'router.listen=["tcp/0.0.0.0:7447","tls/0.0.0.0:7448"]',
              "--set", 'router.config_file="/etc/t2h/zenoh-robot.json5"']
    # 7447: loopback only (containers on the host network: the Quest bridge, the franky commander); 7448: TLS, the outside
    ports: ["127.0.0.1:${ZENOH_PORT:-7447}:7447", "${ZENOH_TLS_HOST:-0.0.0.0}:${ZENOH_TLS_PORT:-7448}:7448"]
    volumes:
      - ./zenoh-robot.json5:/etc/t2h/zenoh-robot.json5:ro
      - ./certs/ca.pem:/etc/t2h/certs/ca.pem:ro
      - ./certs/robot-site.pem:/etc/t2h/certs/robot-site.pem:ro
      - ./certs/robot-site-key.pem:/etc/t2h/certs/robot-site-key.pem:ro
      - ./certs/robot-site-users.txt:/etc/t2h/certs/robot-site-users.txt:ro
      - ./certs/robot.password:/etc/t2h/certs/robot.password:ro
    depends_on: {}
    # the router's file says its Zenoh runtime answers (its listeners were bound when it started)
    healthcheck: {<<: *health, start_period: 10s}

  sensor:
    <<: *service
    command: ["sensor"]

  haptics:
    <<: *service
    command: ["haptics"]
    volumes:
      - ./certs/robot.password:/etc/t2h/certs/robot.password:ro
      # $XDG_STATE_HOME (the image's /var/lib/t2h/state): the calibration kept across restarts
      - haptics-state:/var/lib/t2h/state

  autonomy:
    <<: *service
    command: ["autonomy"]

  commander:
    <<: *service
    command: ["commander"]

  # The operator's page (t2h console): E-stop, calibrate, autonomy, the live view. It logs in as a
  # robot-site client (a person at the robot: the same E-stop and calibrate rights as the services,
  # and the raw tactile images). It binds to every interface of its container, and the host
  # publishes it on loopback only (CONSOLE_HOST): the page has no login.
  console:
    <<: *service
    command: ["console", "--set", 'console.host="0.0.0.0"', "--set", "console.allow_lan=true"]
    ports: ["${CONSOLE_HOST:-127.0.0.1}:${CONSOLE_PORT:-8090}:8090"]

  # On the host's network: the bridge admits a headset by its address (loopback, `allow`, pairing:
  # docs/quest.md), which a published port would replace with the engine's gateway. It listens on
  # the host's QUEST_HOST:QUEST_PORT itself (loopback unless asked otherwise: QUEST_HOST=0.0.0.0 lets
  # a headset on the Wi-Fi ask to be paired) and reaches the router on the host's loopback.
  quest-bridge:
    <<: *service
    profiles: [operator]
    network_mode: host
    command: ["quest-bridge", "--set", 'quest_bridge.host="${QUEST_HOST:-127.0.0.1}"',
              "--set", "quest_bridge.port=${QUEST_PORT:-10000}"]
    # the bridge speaks for the operator (the headset is at this site)
    environment:
      <<: *robot-env
      T2H_ZENOH__CONNECT: '["tcp/127.0.0.1:${ZENOH_PORT:-7447}"]'
      T2H_ZENOH__USER: operator
      T2H_ZENOH__PASSWORD_FILE: /etc/t2h/certs/operator.password
    volumes:
      - ./certs/operator.password:/etc/t2h/certs/operator.password:ro
      # the paired headsets, kept across restarts and re-creations
      - quest-bridge-state:/var/lib/t2h/state

volumes:
  haptics-state:
  quest-bridge-state:
