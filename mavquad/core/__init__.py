"""The vehicle and its physics as the controller models them: vehicle files, frames, mixer,
rigid-body dynamics and the linear hover model."""
