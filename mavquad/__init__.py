"""mavquad: offboard MPC/LQR quadcopter control over MAVLink, with its own SITL."""

__version__ = "0.1.0"
