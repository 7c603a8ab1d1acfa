# Overlay: two real DIGITs on this host (V4L2) and a real Panda / FR3 through franky-control.
#   docker compose -f deploy/compose.yaml -f deploy/compose.hardware.yaml [--profile operator] up -d
# DIGITs by serial number: deploy/99-t2h-digit.rules names each one /dev/digit-<serial> (install it
# once: docs/deployment.md); DIGIT_LEFT / DIGIT_RIGHT in deploy/.env say which serial is on which
# finger, and only those two devices are passed into the sensor's container.
# The robot's FCI address and the other hardware settings go in deploy/t2h.toml (docs/hardware.md).
services:
  sensor:
    command: ["sensor", "--set", "sensor.default.driver=digit",
              "--set", 'sensor.per_sensor.left.device="/dev/digit-${DIGIT_LEFT}"',
              "--set", 'sensor.per_sensor.right.device="/dev/digit-${DIGIT_RIGHT}"']
    devices:
      - /dev/digit-${DIGIT_LEFT}:/dev/digit-${DIGIT_LEFT}
      - /dev/digit-${DIGIT_RIGHT}:/dev/digit-${DIGIT_RIGHT}
    # the video group of the host (Debian/Ubuntu: 44), which the udev rule gives the devices to
    group_add: ["${VIDEO_GID:-44}"]
    volumes:
      - ./t2h.toml:/etc/t2h/t2h.toml:ro
      - ./certs/robot.password:/etc/t2h/certs/robot.password:ro
  haptics:
    volumes:
      - ./t2h.toml:/etc/t2h/t2h.toml:ro
      - ./certs/robot.password:/etc/t2h/certs/robot.password:ro
      - haptics-state:/var/lib/t2h/state
  commander:
    command: ["commander", "--set", "commander.backend=franky"]
    # libfranka's 1 kHz UDP loop wants the host network and real-time scheduling
    network_mode: host
    environment:
      T2H_ROBOT: ${T2H_ROBOT:-panda}
      # the router's plain port, published on the host's loopback only
      T2H_ZENOH__CONNECT: '["tcp/127.0.0.1:${ZENOH_PORT:-7447}"]'
      T2H_ZENOH__USER: robot
      T2H_ZENOH__PASSWORD_FILE: /etc/t2h/certs/robot.password
      T2H_HEALTH_FILE: /tmp/t2h-health
    cap_add: [SYS_NICE]
    ulimits:
      rtprio: 99
      memlock: -1
    volumes:
      - ./t2h.toml:/etc/t2h/t2h.toml:ro
      - ./certs/robot.password:/etc/t2h/certs/robot.password:ro
