"""State estimation: the Kalman filter with an external-force state, and delay compensation."""
