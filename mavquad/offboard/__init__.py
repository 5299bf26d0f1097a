"""Flying a MAVLink vehicle: the supervisor (handshake, failsafes), the loops, outputs, logs."""
