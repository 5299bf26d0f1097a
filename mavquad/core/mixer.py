"""The mixer: rotor thrusts <-> body wrench, and the one normalization of thrust and torque.

Wrench = (T, τx, τy, τz): total thrust T (N, along body -z) and body FRD torques (N·m).
Rotor thrusts f_i (N) map to it linearly, `wrench = M f` (the paper's eq. 15 with
f_i = C_T ω_i²).  Rotor order and spin:

- ``plus`` (paper): 1 front, 2 right, 3 back, 4 left; rotors 1, 3 spin counter-clockwise seen
  from above and push the body clockwise (+τz in FRD), rotors 2, 4 the opposite.
- ``x`` (PX4 quad-x): 1 front-right, 2 back-left (CCW), 3 front-left, 4 back-right (CW).

Normalized actuator controls (MAVLink SET_ACTUATOR_CONTROL_TARGET group 0, and
SET_ATTITUDE_TARGET's thrust): thrust_norm = T / (4 f_max) in 0..1 and
torque_norm_axis = τ_axis / τ_scale_axis in -1..1, where τ_scale_axis is the torque reached with
half the rotors of that axis at f_max and the other half at zero, ½ f_max Σ_i |M[axis, i]|.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavquad.core.vehicle import Vehicle

# (angle of the rotor arm from body +x toward +y in degrees, spin: +1 = its drag pushes +τz)
_LAYOUTS = {
    "plus": ((0.0, 1), (90.0, -1), (180.0, 1), (270.0, -1)),
    "x": ((45.0, 1), (225.0, 1), (315.0, -1), (135.0, -1)),
}


def mixer_matrix(vehicle: Vehicle) -> np.ndarray:
    """M (4x4) with wrench = M @ rotor_thrusts_n."""
    torque_per_thrust_m = vehicle.k_torque / vehicle.k_thrust
    columns = []
    for angle_deg, spin in _LAYOUTS[vehicle.frame]:
        x = vehicle.arm_length_m * math.cos(math.radians(angle_deg))
        y = vehicle.arm_length_m * math.sin(math.radians(angle_deg))
        # thrust (0, 0, -f) at (x, y, 0): r × F = (-y f, x f, 0)
        columns.append((1.0, -y, x, spin * torque_per_thrust_m))
    return np.array(columns).T


@dataclass(frozen=True)
class Mixer:
    """Allocation between rotor thrusts and wrench for one vehicle, with its limits."""

    matrix: np.ndarray
    inverse: np.ndarray
    thrust_min_n: float
    thrust_max_n: float
    torque_scale_nm: np.ndarray

    @classmethod
    def for_vehicle(cls, vehicle: Vehicle) -> Mixer:
        matrix = mixer_matrix(vehicle)
        f_max = vehicle.motor_thrust_max_n
        return cls(
            matrix=matrix,
            inverse=np.linalg.inv(matrix),
            thrust_min_n=vehicle.motor_thrust_min_n,
            thrust_max_n=f_max,
            torque_scale_nm=0.5 * f_max * np.abs(matrix[1:]).sum(axis=1),
        )

    def wrench(self, rotor_thrusts_n: np.ndarray) -> np.ndarray:
        return self.matrix @ rotor_thrusts_n

    def rotor_thrusts(self, wrench: np.ndarray) -> np.ndarray:
        """Unclipped rotor thrusts that produce a wrench exactly."""
        return self.inverse @ wrench

    def saturate(self, wrench: np.ndarray) -> tuple[np.ndarray, bool]:
        """Rotor thrusts within limits for a wrench, and whether the demand did not fit.

        Collective thrust and roll/pitch come first: when the demand does not fit, the yaw
        torque is scaled down to what the rotors have left beside them (none if they are out of
        room already), as PX4's and ArduPilot's mixers give up yaw first; what still does not
        fit is clipped.
        """
        thrusts = self.inverse @ wrench
        if self._fits(thrusts):
            return thrusts.clip(self.thrust_min_n, self.thrust_max_n), False
        without_yaw = self.inverse[:, :3] @ wrench[:3]
        per_yaw = self.inverse[:, 3] * wrench[3]
        with np.errstate(divide="ignore", invalid="ignore"):
            room = np.where(per_yaw > 0.0, self.thrust_max_n, self.thrust_min_n) - without_yaw
            share = room / per_yaw
        scale = float(np.clip(np.min(share, where=per_yaw != 0.0, initial=1.0), 0.0, 1.0))
        thrusts = without_yaw + scale * per_yaw
        return thrusts.clip(self.thrust_min_n, self.thrust_max_n), True

    def _fits(self, thrusts: np.ndarray) -> bool:
        """Within limits up to 0.1 % of full thrust: a QP solved to tolerance counts as inside."""
        eps = 1e-3 * self.thrust_max_n
        return (
            float(thrusts.min()) >= self.thrust_min_n - eps
            and float(thrusts.max()) <= self.thrust_max_n + eps
        )

    def normalize(self, wrench: np.ndarray) -> np.ndarray:
        """Wrench -> (roll, pitch, yaw torque in -1..1, thrust in 0..1), unclipped."""
        return np.array(
            [
                wrench[1] / self.torque_scale_nm[0],
                wrench[2] / self.torque_scale_nm[1],
                wrench[3] / self.torque_scale_nm[2],
                wrench[0] / (4.0 * self.thrust_max_n),
            ]
        )

    def denormalize(self, controls: np.ndarray) -> np.ndarray:
        """(roll, pitch, yaw, thrust) normalized controls -> wrench; inverse of normalize."""
        return np.array(
            [
                controls[3] * 4.0 * self.thrust_max_n,
                controls[0] * self.torque_scale_nm[0],
                controls[1] * self.torque_scale_nm[1],
                controls[2] * self.torque_scale_nm[2],
            ]
        )
