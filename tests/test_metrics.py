"""Known-answer tests of the step-response and flight metrics."""

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mavquad.analysis.metrics import flight_metrics, steady_state_error_m, step_response

TAU_S = 0.5


def first_order(t: np.ndarray) -> np.ndarray:
    """Unit first-order step response with time constant TAU_S."""
    return 1.0 - np.exp(-t / TAU_S)


def second_order(t: np.ndarray, zeta: float, wn: float) -> np.ndarray:
    """Unit step response of an underdamped second-order system."""
    wd = wn * math.sqrt(1.0 - zeta**2)
    phase = math.acos(zeta)
    return 1.0 - np.exp(-zeta * wn * t) * np.sin(wd * t + phase) / math.sqrt(1.0 - zeta**2)


def make_log(n: int = 1001, duration_s: float = 10.0, **cols: np.ndarray) -> dict:
    """Hover log at the origin with zero reference; keyword columns override defaults."""
    t = np.linspace(0.0, duration_s, n)
    zeros = np.zeros(n)
    log = {name: zeros.copy() for name in ("x", "y", "z", "x_ref", "y_ref", "z_ref")}
    log.update(t=t, roll=zeros.copy(), pitch=zeros.copy(), yaw=zeros.copy())
    log.update(cols)
    return log


def assert_plain_json(value) -> None:
    """Fail unless value is built only from plain Python scalars, dicts and None."""
    if isinstance(value, dict):
        for v in value.values():
            assert_plain_json(v)
    else:
        assert value is None or type(value) in (float, int, bool), type(value)


T = np.linspace(0.0, 10.0 * TAU_S, 20001)


def test_first_order_step_matches_analytic_times():
    res = step_response(T, first_order(T), 0.0, 1.0)
    assert res["rise_s"] == pytest.approx(TAU_S * math.log(9.0), abs=1e-5)
    assert res["settle_s"] == pytest.approx(TAU_S * math.log(50.0), abs=1e-5)
    assert res["overshoot_pct"] == 0.0


def test_rise_time_interpolates_between_coarse_samples():
    t = np.array([0.0, 3.0, 6.0, 9.0, 12.0])
    y = np.minimum(t / 10.0, 1.0)
    assert step_response(t, y, 0.0, 1.0)["rise_s"] == pytest.approx(8.0)


def test_second_order_overshoot_and_settle():
    zeta, wn = 0.3, 2.0
    t = np.linspace(0.0, 20.0, 40001)
    y = second_order(t, zeta, wn)
    res = step_response(t, y, 0.0, 1.0)
    expected_os = 100.0 * math.exp(-zeta * math.pi / math.sqrt(1.0 - zeta**2))
    assert res["overshoot_pct"] == pytest.approx(expected_os, rel=1e-4)
    # Settled at settle_s (all later samples in band), not just before it, and inside the
    # bound given by the decay envelope crossing 2 %.
    settle = res["settle_s"]
    envelope_bound = math.log(50.0 / math.sqrt(1.0 - zeta**2)) / (zeta * wn)
    assert 0.0 < settle <= envelope_bound
    assert np.all(np.abs(y[t > settle + 1e-6] - 1.0) <= 0.02)
    before = np.abs(second_order(np.array([settle - 1e-3]), zeta, wn) - 1.0)
    assert before[0] > 0.02


def test_negative_step_equals_positive_step():
    # NED climb: z goes from 0 to -1.
    pos = step_response(T, first_order(T), 0.0, 1.0)
    neg = step_response(T, -first_order(T), 0.0, -1.0)
    assert neg == pytest.approx(pos)
    zeta, wn = 0.5, 3.0
    t = np.linspace(0.0, 10.0, 20001)
    neg_os = step_response(t, 2.0 - 3.0 * second_order(t, zeta, wn), 2.0, -1.0)
    assert neg_os["overshoot_pct"] == pytest.approx(16.3033, abs=1e-3)


def test_overshoot_ignores_excursion_against_step_direction():
    t = np.linspace(0.0, 5.0, 501)
    y = first_order(t) - 0.3 * np.exp(-((t - 0.2) ** 2) / 0.01)  # undershoot dip only
    assert step_response(t, y, 0.0, 1.0)["overshoot_pct"] == 0.0


def test_sustained_oscillation_never_settles():
    t = np.linspace(0.0, 10.0, 1001)
    y = 1.0 + 0.5 * np.cos(t)  # ends at 1 + 0.5 cos(10), outside the band
    assert step_response(t, y, 0.0, 1.0)["settle_s"] is None


def test_response_stalling_short_of_target_has_no_rise_or_settle():
    y = 0.85 * first_order(T)
    res = step_response(T, y, 0.0, 1.0)
    assert res["rise_s"] is None
    assert res["settle_s"] is None
    assert res["overshoot_pct"] == 0.0


def test_already_settled_signal_settles_at_zero():
    t = np.linspace(0.0, 1.0, 11)
    assert step_response(t, np.full(11, 1.01), 0.0, 1.0)["settle_s"] == 0.0


def test_zero_step_gives_all_none():
    assert step_response(T, first_order(T), 1.0, 1.0) == {
        "rise_s": None,
        "settle_s": None,
        "overshoot_pct": None,
    }


@settings(max_examples=50, deadline=None)
@given(
    gain=st.floats(0.05, 50.0).flatmap(lambda g: st.sampled_from([g, -g])),
    offset=st.floats(-100.0, 100.0),
)
def test_step_metrics_invariant_under_affine_rescaling(gain, offset):
    ref = step_response(T, first_order(T), 0.0, 1.0)
    res = step_response(T, offset + gain * first_order(T), offset, offset + gain)
    assert res == pytest.approx(ref, abs=1e-6)


def test_constant_offset_rmse_and_max_error():
    n = 1001
    log = make_log(n, x=np.full(n, 0.3), y=np.full(n, -0.4))
    m = flight_metrics(log)
    assert m["rmse_m"] == pytest.approx(0.5)
    assert m["rmse_axis_m"] == pytest.approx({"x": 0.3, "y": 0.4, "z": 0.0})
    assert m["max_error_m"] == pytest.approx(0.5)
    assert m["duration_s"] == pytest.approx(10.0)


def test_rmse_is_root_mean_square_not_mean_error():
    n = 1000
    log = make_log(n, y=np.tile([0.0, 1.0], n // 2))
    m = flight_metrics(log)
    assert m["rmse_m"] == pytest.approx(math.sqrt(0.5))
    assert m["rmse_axis_m"]["y"] == pytest.approx(math.sqrt(0.5))
    assert m["max_error_m"] == pytest.approx(1.0)


def test_rmse_after_excludes_initial_transient():
    log = make_log()
    log["z"] = np.where(log["t"] < 2.0, 5.0, 0.2)
    assert flight_metrics(log)["rmse_m"] > 1.0
    late = flight_metrics(log, rmse_after_s=2.0)
    assert late["rmse_m"] == pytest.approx(0.2)
    assert late["max_error_m"] == pytest.approx(0.2)


def test_tilt_from_roll_and_pitch():
    n = 101
    log = make_log(n, roll=np.full(n, 0.3), pitch=np.linspace(0.0, 0.4, n))
    expected = math.degrees(math.acos(math.cos(0.3) * math.cos(0.4)))
    m = flight_metrics(log, vehicle_tilt_limit_deg=expected - 1.0)
    assert m["max_tilt_deg"] == pytest.approx(expected)
    assert m["tilt_limit_exceeded"] is True
    assert (
        flight_metrics(log, vehicle_tilt_limit_deg=expected + 1.0)["tilt_limit_exceeded"] is False
    )
    assert flight_metrics(log)["tilt_limit_exceeded"] is None


def test_counts_energy_and_solve_time_stats():
    n = 100
    flags = np.zeros(n)
    flags[[3, 10, 50]] = 1
    motors = {f"m{i}": np.full(n, 0.5) for i in range(1, 5)}
    log = make_log(
        n,
        duration_s=9.9,
        saturated=flags,
        fallback=(np.arange(n) < 7).astype(float),
        solve_ms=np.arange(1.0, n + 1.0),
        **motors,
    )
    m = flight_metrics(log)
    assert m["motor_saturation_ticks"] == 3
    assert m["fallback_ticks"] == 7
    assert m["control_energy"] == pytest.approx(4 * 0.25 * 9.9)
    assert m["solve_ms"] == pytest.approx({"p50": 50.5, "p99": 99.01, "max": 100.0})


def test_missing_optional_columns_give_none():
    log = make_log()
    for col in ("x_ref", "y_ref", "z_ref"):
        del log[col]
    m = flight_metrics(log, step_axes=("z",))
    assert m["rmse_m"] is None
    assert m["rmse_axis_m"] == {"x": None, "y": None, "z": None}
    assert m["solve_ms"] == {"p50": None, "p99": None, "max": None}
    assert m["motor_saturation_ticks"] is None
    assert m["fallback_ticks"] is None
    assert m["control_energy"] is None
    assert m["step"]["z"] == {"rise_s": None, "settle_s": None, "overshoot_pct": None}
    assert steady_state_error_m(log, 1.0) is None


def test_step_axes_use_reference_endpoints_and_onset():
    n = 12001
    t = np.linspace(0.0, 12.0, n)
    onset_s = 2.0
    after = np.clip(t - onset_s, 0.0, None)
    z_ref = np.where(t >= onset_s, -1.0, 0.0)  # NED climb of 1 m at t = 2 s
    log = make_log(n, duration_s=12.0, z=-first_order(after), z_ref=z_ref)
    m = flight_metrics(log, step_axes=("x", "z"))
    assert m["step"]["z"]["rise_s"] == pytest.approx(TAU_S * math.log(9.0), abs=1e-3)
    assert m["step"]["z"]["settle_s"] == pytest.approx(TAU_S * math.log(50.0), abs=2e-3)
    assert m["step"]["z"]["overshoot_pct"] == 0.0
    assert m["step"]["x"]["rise_s"] is None  # x reference never moves
    assert_plain_json(m)
    json.dumps(m)


def test_steady_state_error_over_final_window():
    log = make_log()
    log["x"] = np.where(log["t"] < 5.0, 3.0, 0.2)
    assert steady_state_error_m(log, 4.0) == pytest.approx(0.2)
    assert steady_state_error_m(log, 10.0) > 1.0


def test_all_outputs_are_plain_python():
    n = 50
    log = make_log(n, solve_ms=np.ones(n), saturated=np.zeros(n), fallback=np.zeros(n))
    log.update({f"m{i}": np.full(n, 0.4) for i in range(1, 5)})
    m = flight_metrics(log, vehicle_tilt_limit_deg=35.0, step_axes=("x", "y", "z"))
    assert_plain_json(m)
    json.dumps(m)
    assert type(steady_state_error_m(log, 1.0)) is float


def test_full_thrust_ticks_count_commands_at_the_limit_clipped_or_planned():
    """A plan that asks a rotor for exactly its full thrust is not clipped (saturated = 0) but
    is at its limit: the two counts differ, as the MPC's raw step shows (0 clipped, 31 at it)."""
    n = 5
    shares = {f"m{i}": np.full(n, 0.5) for i in range(1, 5)}
    shares["m1"] = np.array([0.5, 1.0, 0.9995, 0.2, 0.998])
    shares["m3"] = np.array([0.5, 0.5, 0.5, 1.0, 0.5])
    log = make_log(n, saturated=np.array([0, 1, 0, 0, 0]), **shares)
    m = flight_metrics(log)
    assert m["full_thrust_ticks"] == 3 and m["motor_saturation_ticks"] == 1
    assert flight_metrics(make_log(n))["full_thrust_ticks"] is None  # no rotor columns


def landing_log(ground_z_ned: float = 0.2) -> dict:
    """A 1 m descent to a reference 0.15 m below the ground at ground_z_ned; the vehicle
    tracks it 10 mm behind and then sits on the ground while the reference goes on down."""
    t = np.linspace(0.0, 10.0, 1001)
    z_ref = ground_z_ned - 1.0 + np.minimum(t / 5.0, 1.0) * 1.15  # down to 0.15 m below
    z = np.minimum(z_ref - 0.01, ground_z_ned)  # 10 mm behind, stopped by the ground
    return make_log(t=t, z=z, z_ref=z_ref)


def test_a_reference_below_the_ground_is_left_out_of_the_tracking_errors():
    """Pressed onto the ground the error is the ground's: with the ground given, max error is
    the 10 mm of tracking, not the 0.15 m of the reference under the ground."""
    log = landing_log()
    assert flight_metrics(log)["max_error_m"] == pytest.approx(0.15, abs=1e-3)
    pressed = flight_metrics(log, ground_z_ned=0.2)
    assert pressed["max_error_m"] == pytest.approx(0.01, abs=1e-3)
    assert pressed["rmse_m"] == pytest.approx(0.01, abs=1e-3)
