"""MAVLink: the link and its transports, signing, commands, and what we receive of a vehicle."""
