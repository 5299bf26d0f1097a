"""The SITL's parameters, read-only, over MAVLink's parameter protocol.

What QGroundControl and MAVProxy fetch when they connect (PARAM_REQUEST_LIST), and what
`mavquad fly --output attitude` reads to fit its setpoints to the inner loops
(PARAM_REQUEST_READ).  The names are PX4's, since the loops are PX4's in shape: MC_*_P are the
attitude loop's P gains (1/s), COM_OF_LOSS_T the offboard failsafe timeout (s).  The values
describe the simulation and cannot be changed over the link: PARAM_SET is refused, counted,
and answered with the value as it stands, as the protocol asks.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

from mavquad.mavlink.autopilots import PX4_ATTITUDE_P
from sitl.autopilot import Gains


def parameter_table(gains: Gains, failsafe_timeout_s: float) -> dict[str, float]:
    """Name -> value, in the order they are listed."""
    attitude_p = dict(zip(PX4_ATTITUDE_P, gains.attitude_p, strict=True))  # roll, pitch, yaw
    return {**attitude_p, "COM_OF_LOSS_T": failsafe_timeout_s}


class Parameters:
    """The PARAM_VALUE answer of each parameter of one table (built once: values are fixed)."""

    def __init__(self, table: dict[str, float]) -> None:
        real32, count = mavlink2.MAV_PARAM_TYPE_REAL32, len(table)
        self.messages = {
            name: mavlink2.MAVLink_param_value_message(
                name.encode(), float(value), real32, count, index
            )
            for index, (name, value) in enumerate(table.items())
        }
        self._names = list(table)

    def lookup(self, param_id, param_index: int) -> str | None:
        """The name a PARAM_REQUEST_READ asks for (index -1: by id), None if there is none."""
        if param_index >= 0:
            return self._names[param_index] if param_index < len(self._names) else None
        return param_id if param_id in self.messages else None  # pymavlink decodes it to str
