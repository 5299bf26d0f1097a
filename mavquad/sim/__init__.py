"""The in-process plant: rigid-body physics, wind, sensor noise, and the runner that flies it."""
