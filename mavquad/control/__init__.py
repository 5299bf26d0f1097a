"""The controllers: LQR and MPC on the error from the flat reference, and their config."""
