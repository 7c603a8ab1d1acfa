"""``t2h console``: the operator's web page (live tactile images, f/p plot, robot, autonomy, services; E-stop,
calibration and autonomy controls), fed from Zenoh and pushed to the browser over a WebSocket."""
