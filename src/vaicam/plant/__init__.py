"""The simulated plant: the Panda model, MuJoCo stepping, the F/T sensor, contact, surfaces."""
