"""The world behind the drivers: tubes, capsule physics, the magnetometer array, the simulated
arm and motor, and the simulation clock."""
