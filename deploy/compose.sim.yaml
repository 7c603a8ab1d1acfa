# Overlay: simulated DIGITs, kinematic robot, and the simulated object between the fingers
# (the gripper starts open around ${SIM_OBJECT}, so a Quest operator feels the grasp at once).
#   docker compose -f deploy/compose.yaml -f deploy/compose.sim.yaml --profile operator up -d
# (what `make compose-up` starts). The world is one more role of the same image.
services:
  sensor:
    command: ["sensor", "--set", "sensor.default.driver=sim"]
  commander:
    # The kinematic robot starts where the grasp scene puts the gripper: open around ${SIM_OBJECT}
    # (what `t2h up --sim` does), from the scene itself, so that any object of the nine works.
    entrypoint: ["python3", "-c", "import json, os, sys; from t2h.services.sim import objects;
      from t2h.services.sim.scene import make_scene;
      s = make_scene('grasp').gripper_start(objects.get(sys.argv[1]));
      os.execvp('t2h', ['t2h', 'commander', '--set', 'commander.backend=kinematic',
      '--set', 'commander.kinematic.start_position_m=' + json.dumps(list(s.position_m)),
      '--set', 'commander.kinematic.start_orientation_xyzw=' + json.dumps(list(s.orientation_xyzw)),
      '--set', 'commander.kinematic.gripper_start_width_m=%.4f' % s.width_m, *sys.argv[2:]])"]
    command: ["${SIM_OBJECT:-plum}"]
  world:
    image: ${T2H_IMAGE:-t2h:latest}
    build:
      context: ..
      dockerfile: deploy/Dockerfile
      args:
        BASE: ${T2H_BASE_IMAGE:-docker.io/library/python:3.12-slim}
    restart: unless-stopped
    stop_signal: SIGTERM
    stop_grace_period: 10s
    command: ["world", "--set", 'world.object="${SIM_OBJECT:-plum}"', "--set", 'world.scene="grasp"']
    environment:
      T2H_ROBOT: ${T2H_ROBOT:-panda}
      T2H_ZENOH__CONNECT: '["tcp/router:7447"]'
      T2H_ZENOH__USER: robot
      T2H_ZENOH__PASSWORD_FILE: /etc/t2h/certs/robot.password
      T2H_HEALTH_FILE: /tmp/t2h-health
    volumes:
      - ./certs/robot.password:/etc/t2h/certs/robot.password:ro
    healthcheck:
      test: ["CMD", "t2h-healthcheck"]
      interval: 5s
      timeout: 3s
      retries: 3
      start_period: 30s
    depends_on:
      router:
        condition: service_healthy
