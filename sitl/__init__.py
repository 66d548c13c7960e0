"""Software-in-the-loop world: quadrotor SITL with a PX4-like MAVLink endpoint, network router,
batch simulator, launcher, metrics and figures."""
