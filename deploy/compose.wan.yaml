# Overlay for remote teleoperation: this file runs the OPERATOR site (Quest bridge + its router);
# the robot site runs compose.yaml (+ hardware) with its router listening on tls/0.0.0.0:7448.
# The two routers link over TLS with mutual certificates (deploy/certs/, see docs/deployment.md);
# only the operator's router dials out, so the robot site needs one open port.
services:
  router:
    command: ["router", "--set", 'router.listen=["tcp/0.0.0.0:7447"]',
              "--set", 'router.connect=["${REMOTE_ROUTER}"]',
              "--set", 'router.config_file="/etc/t2h/zenoh-wan.json5"']
    volumes:
      - ./zenoh-wan.json5:/etc/t2h/zenoh-wan.json5:ro
      - ./certs:/etc/t2h/certs:ro
  sensor: {profiles: [robot-site]}
  haptics: {profiles: [robot-site]}
  autonomy: {profiles: [robot-site]}
  commander: {profiles: [robot-site]}
