# Overlay: two real DIGITs on this host (V4L2) and a real Panda / FR3 through franky-control.
# Build the image with franky: docker compose ... build --build-arg EXTRAS=franky
# Put the DIGIT serial numbers and the robot's FCI address in deploy/t2h.toml (see docs/hardware.md).
services:
  sensor:
    command: ["sensor", "--set", "sensor.default.driver=digit"]
    devices:
      - /dev/video0
      - /dev/video2
    volumes:
      - /run/udev:/run/udev:ro      # udev properties: find each DIGIT by its serial number
      - /sys:/sys:ro
      - ./t2h.toml:/etc/t2h/t2h.toml:ro
      - ./certs/robot.password:/etc/t2h/certs/robot.password:ro
  commander:
    build:
      args: {EXTRAS: franky}
    command: ["commander", "--set", "commander.backend=franky"]
    # libfranka's 1 kHz UDP loop wants the host network and real-time scheduling
    network_mode: host
    environment:
      T2H_ROBOT: ${T2H_ROBOT:-panda}
      # the router's plain port, published on the host's loopback only
      T2H_ZENOH__CONNECT: '["tcp/127.0.0.1:${ZENOH_PORT:-7447}"]'
      T2H_ZENOH__USER: robot
      T2H_ZENOH__PASSWORD_FILE: /etc/t2h/certs/robot.password
      T2H_SERVICE: commander
    cap_add: [SYS_NICE]
    ulimits:
      rtprio: 99
      memlock: -1
    volumes:
      - ./t2h.toml:/etc/t2h/t2h.toml:ro
      - ./certs/robot.password:/etc/t2h/certs/robot.password:ro
