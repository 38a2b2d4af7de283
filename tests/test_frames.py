"""Frame conversions and the simulator link's wire format."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot.wire import frames
from autopilot.wire.mavlink import mavlink2, new_mav
from autopilot.wire.sim_link import StateAssembler, decode_actuator, encode_actuator, encode_state


@pytest.mark.parametrize("psi", [-3.0, -math.pi / 6, 0.0, 0.3, 2.5])
def test_pitch_round_trips_through_the_quaternion(psi: float) -> None:
    assert frames.pitch_from_quaternion(frames.quaternion_from_pitch(psi)) == pytest.approx(psi, abs=1e-12)


def test_positive_pitch_puts_the_nose_up_in_ned() -> None:
    # Rotate body x = (1, 0, 0) by the quaternion: for nose up the NED down component is negative.
    w, _, y, _ = frames.quaternion_from_pitch(0.4)
    body_x_in_ned = (1 - 2 * y * y, 0.0, -2 * w * y)
    assert body_x_in_ned[2] < 0
    assert body_x_in_ned[0] == pytest.approx(math.cos(0.4))


def test_planar_up_is_ned_minus_down() -> None:
    assert frames.ned_from_planar_position(2.0, 3.0) == (2.0, 0.0, -3.0)
    assert frames.planar_position_from_ned(2.0, -3.0) == (2.0, 3.0)
    assert frames.ned_from_planar_velocity(-1.0, 0.5) == (-1.0, 0.0, -0.5)
    assert frames.planar_velocity_from_ned(-1.0, -0.5) == (-1.0, 0.5)


def test_global_position_moves_north_with_planar_x() -> None:
    home = frames.Home(lat_deg=10.0, lon_deg=20.0, alt_m=100.0)
    lat, lon, alt = frames.global_from_planar(1000.0, 5.0, home)
    assert lat - 10.0 == pytest.approx(math.degrees(1000.0 / frames.EARTH_RADIUS_M))
    assert lon == 20.0 and alt == 105.0


def _wire(msgs: list, mav) -> list:
    """Pack and parse again, as the socket would."""
    parser = new_mav(255, 0)
    out = []
    for m in msgs:
        out.extend(parser.parse_buffer(m.pack(mav)) or [])
    return out


def test_state_unit_survives_the_wire_with_float_precision() -> None:
    mav = new_mav(1, 51)
    x = np.array([4.123456, -7.654321, 0.2345, -0.1234, 0.001234, -2.345678, 0.5, -0.75])
    assembler = StateAssembler()
    odom, load = _wire(encode_state(mav, 1_234_567, x), mav)
    assert assembler.add(odom) is None  # half a unit is not a unit
    unit = assembler.add(load)
    assert unit is not None and unit.time_usec == 1_234_567
    np.testing.assert_allclose(unit.state, x, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("latency_s", [None, 0.0, 0.1234])
def test_actuation_latency_or_its_absence_crosses_the_wire(latency_s: float | None) -> None:
    mav = new_mav(1, 51)
    odom, load = _wire(encode_state(mav, 10, np.zeros(8), latency_s), mav)
    assert load.z == (-1.0 if latency_s is None else pytest.approx(latency_s))  # NO_COMMAND on the wire
    assembler = StateAssembler()
    assembler.add(odom)
    unit = assembler.add(load)
    assert unit is not None
    assert unit.actuation_latency_s == (None if latency_s is None else pytest.approx(latency_s))


def test_halves_of_different_instants_do_not_join() -> None:
    mav = new_mav(1, 51)
    a = _wire(encode_state(mav, 100, np.zeros(8)), mav)
    b = _wire(encode_state(mav, 200, np.ones(8) * 0.1), mav)
    assembler = StateAssembler()
    assert assembler.add(a[0]) is None
    assert assembler.add(b[1]) is None
    unit = assembler.add(b[0])
    assert unit is not None and unit.time_usec == 200


def test_non_finite_state_half_is_rejected_and_counted() -> None:
    mav = new_mav(1, 51)
    odom, load = encode_state(mav, 5, np.zeros(8))
    load.x = math.nan
    assembler = StateAssembler()
    assembler.add(odom)
    assert assembler.add(load) is None
    assert assembler.rejected == {"non_finite": 1}


@pytest.mark.parametrize(("index", "value"), [
    (0, 1e38), (1, -2e3), (4, 150.0), (5, -101.0), (6, 1e6), (3, 2e3), (7, -500.0)])
def test_implausible_state_half_is_rejected_without_losing_the_genuine_one(index: int, value: float) -> None:
    mav = new_mav(1, 51)
    good_odom, good_load = _wire(encode_state(mav, 7, np.full(8, 0.1)), mav)
    bad = np.full(8, 0.1)
    bad[index] = value
    bad_odom, bad_load = _wire(encode_state(mav, 99, bad), mav)
    hostile = bad_load if index in (3, 7) else bad_odom  # theta and theta_dot travel in DEBUG_VECT
    assembler = StateAssembler()
    assert assembler.add(good_odom) is None
    assert assembler.add(hostile) is None
    assert assembler.rejected == {"implausible": 1}
    unit = assembler.add(good_load)  # the pending genuine half was not displaced
    assert unit is not None and unit.time_usec == 7
    np.testing.assert_allclose(unit.state, np.full(8, 0.1), rtol=1e-6)


def test_a_fast_but_possible_state_is_accepted() -> None:
    mav = new_mav(1, 51)
    x = np.array([-900.0, 950.0, 3.0, -40.0, 60.0, -70.0, -90.0, 95.0])  # speed 92 m/s: under 100
    odom, load = _wire(encode_state(mav, 3, x), mav)
    assembler = StateAssembler()
    assembler.add(odom)
    unit = assembler.add(load)
    assert unit is not None and assembler.rejected == {}
    np.testing.assert_allclose(unit.state[[0, 1, 3, 4, 5, 6, 7]], x[[0, 1, 3, 4, 5, 6, 7]], rtol=1e-6)


def test_actuator_round_trip_and_refusal_of_nan() -> None:
    mav = new_mav(1, 1)
    (msg,) = _wire([encode_actuator(mav, 42, np.array([5.3955, -25.0]), 20.0, lockstep=True)], mav)
    u, reason = decode_actuator(msg, 20.0)
    assert reason == "ok" and msg.time_usec == 42 and msg.flags & mavlink2.HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP
    np.testing.assert_allclose(u, [5.3955, -20.0], rtol=1e-6)  # saturated at the limit
    with pytest.raises(ValueError):
        encode_actuator(mav, 42, np.array([math.nan, 0.0]), 20.0)
    msg.controls[1] = math.inf
    assert decode_actuator(msg, 20.0) == (None, "non_finite")
