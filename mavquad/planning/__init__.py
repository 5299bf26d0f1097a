"""What to fly: trajectories, their flat references (full state and wrench), the paper's step."""
