"""The plant side of mavquad: physics, wind, sensors and the MAVLink vehicle."""
