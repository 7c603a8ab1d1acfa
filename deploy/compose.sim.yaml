# Overlay: simulated DIGITs, kinematic robot, and the simulated object between the fingers
# (the gripper starts open around ${SIM_OBJECT}, so a Quest operator feels the grasp at once).
services:
  sensor:
    command: ["sensor", "--set", "sensor.default.driver=sim"]
  commander:
    command: ["commander", "--set", "commander.backend=kinematic"]
  world:
    image: t2h:latest
    restart: unless-stopped
    stop_signal: SIGTERM
    command: ["world", "--set", 'world.object="${SIM_OBJECT:-plum}"', "--set", 'world.scene="grasp"']
    environment:
      T2H_ROBOT: ${T2H_ROBOT:-panda}
      T2H_ZENOH__CONNECT: '["tcp/router:7447"]'
      T2H_ZENOH__USER: robot
      T2H_ZENOH__PASSWORD_FILE: /etc/t2h/certs/robot.password
      T2H_SERVICE: world
    volumes:
      - ./certs/robot.password:/etc/t2h/certs/robot.password:ro
    healthcheck:
      test: ["CMD-SHELL", "t2h health $$T2H_SERVICE --timeout 2"]
      interval: 10s
      timeout: 8s
      retries: 3
    depends_on:
      router:
        condition: service_healthy
