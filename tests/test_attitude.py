"""Attitude compensation (eq. 5-8, all corners), sky-hook per corner (eq. 4), mixed rule (3.4).

The expected tables are transcribed by hand from docs/full-vehicle.md ("Attitude
tables per corner"), which derives them from section 3.3: a damper that the body
angles compress gets I_max while it keeps compressing (v < 0), an extended one while
it keeps extending (v >= 0). For the left front they are eq. (5)-(8) as printed.
"""

from __future__ import annotations

import itertools

import jax.numpy as jnp
import numpy as np
import pytest

from workbench.attitude import (
    AttitudeCompensation,
    CornerSkyHook,
    MixedController,
    attitude_active,
    attitude_demand,
    corner_compressed,
    mixed_current,
)
from workbench.full_vehicle import SUV_DEFAULT, FullVehicleObs
from workbench.validate import ParameterError

# Geometry chosen so that the arc-length equalities are exact in binary floating point:
# front |l_f theta| = |b_f/2 phi| for |theta| = |phi|; rear |l_r theta| = |b_r/2 phi|
# for |phi| = 3 |theta|.
LF_, LR_, BF_, BR_ = 1.0, 1.5, 2.0, 1.0
A = jnp.array([LF_, LF_, -LR_, -LR_])
B = jnp.array([BF_ / 2, -BF_ / 2, BR_ / 2, -BR_ / 2])


def expected_state(corner: str, th: float, ph: float) -> str:
    """'C' (compressed) or 'E' (extended), hand transcription of the per-corner tables."""
    front = corner in ("LF", "RF")
    pitch = abs((LF_ if front else LR_) * th)
    roll = abs((BF_ / 2 if front else BR_ / 2) * ph)
    if corner == "LF":  # eq. (5)-(8) as printed
        if th < 0 and ph < 0:
            return "C"
        if th >= 0 and ph >= 0:
            return "E"
        if th < 0 and ph >= 0:
            return "C" if pitch >= roll else "E"
        return "E" if pitch >= roll else "C"  # th >= 0, ph < 0
    if corner == "RF":
        if th < 0 and ph > 0:
            return "C"
        if th >= 0 and ph <= 0:
            return "E"
        if th < 0 and ph <= 0:
            return "C" if pitch >= roll else "E"
        return "E" if pitch >= roll else "C"  # th >= 0, ph > 0
    if corner == "LR":
        if th > 0 and ph < 0:
            return "C"
        if th <= 0 and ph >= 0:
            return "E"
        if th > 0 and ph >= 0:
            return "C" if pitch >= roll else "E"
        return "E" if pitch >= roll else "C"  # th <= 0, ph < 0
    # RR
    if th > 0 and ph > 0:
        return "C"
    if th <= 0 and ph <= 0:
        return "E"
    if th > 0 and ph <= 0:
        return "C" if pitch >= roll else "E"
    return "E" if pitch >= roll else "C"  # th <= 0, ph > 0


def expected_on(state: str, v: float) -> bool:
    return v < 0 if state == "C" else v >= 0


U = 2.0**-7  # angle unit [rad]
# theta, phi magnitudes: pitch-dominant, roll-dominant and both equality cases
MAGNITUDES = [(2 * U, U / 2), (U / 2, 2 * U), (U, U), (U, 3 * U), (0.0, U), (U, 0.0)]
CASES = [
    (s_th * m_th, s_ph * m_ph)
    for (m_th, m_ph), s_th, s_ph in itertools.product(MAGNITUDES, (-1, 1), (-1, 1))
]


@pytest.mark.parametrize("corner_index", range(4))
def test_attitude_rule_every_corner_and_sign_case(corner_index):
    corner = ("LF", "RF", "LR", "RR")[corner_index]
    seen = set()
    for th, ph in CASES:
        state = expected_state(corner, th, ph)
        got_c = bool(corner_compressed(th, ph, A, B)[corner_index])
        assert got_c == (state == "C"), (corner, th, ph)
        for v in (-1e-3, 0.0, 1e-3):
            on = attitude_demand(th, ph, jnp.full(4, v), A, B)[corner_index]
            assert bool(on) == expected_on(state, v), (corner, th, ph, v)
        seen.add((np.sign(th), np.sign(ph), state))
    # every sign quadrant (including zero) produced both states somewhere
    assert {s for *_, s in seen} == {"C", "E"}


def test_left_front_literal_equations():
    """Eq. (5)-(8) for the left front corner (index 0), including the equality branches."""
    lf = lambda th, ph, v: bool(attitude_demand(th, ph, jnp.full(4, v), A, B)[0])  # noqa: E731
    # eq. (5): theta < 0, phi < 0
    assert lf(-U, -U, -1e-3) and not lf(-U, -U, 0.0) and not lf(-U, -U, 1e-3)
    # eq. (6): theta >= 0, phi >= 0 (zeros included)
    assert not lf(U, U, -1e-3) and lf(U, U, 0.0) and lf(0.0, 0.0, 1e-3)
    # eq. (7): theta < 0, phi >= 0; |l_f theta| >= |b_f/2 phi| (equality) -> like eq. (5)
    assert lf(-U, U, -1e-3) and not lf(-U, U, 0.0)
    # eq. (7) second branch, principle reading: extended -> I_max while extending
    assert lf(-U / 2, 2 * U, 1e-3) and not lf(-U / 2, 2 * U, -1e-3) and lf(-U / 2, 2 * U, 0.0)
    # eq. (8): theta >= 0, phi < 0; equality -> like eq. (6); roll-dominant -> like eq. (5)
    assert lf(U, -U, 0.0) and not lf(U, -U, -1e-3)
    assert lf(U / 2, -2 * U, -1e-3) and not lf(U / 2, -2 * U, 0.0)


def test_eq7_printed_reading_changes_only_its_branch():
    v = jnp.array([-1e-3, 0.0, 1e-3, 0.0])
    for th, ph in CASES:
        a = attitude_demand(th, ph, v, A, B, eq7="principle")
        b = attitude_demand(th, ph, v, A, B, eq7="printed")
        p, r = np.asarray(A * th), np.asarray(B * ph)
        branch = (p < 0) & (r >= 0) & (np.abs(p) < np.abs(r))
        np.testing.assert_array_equal(np.asarray(a)[~branch], np.asarray(b)[~branch])
        # printed: "v > 0 -> 0, v = 0 -> I_max" read as v <= 0 -> I_max
        np.testing.assert_array_equal(np.asarray(b)[branch], np.asarray(v <= 0)[branch])
    with pytest.raises(ParameterError, match="eq7"):
        attitude_demand(U, U, v, A, B, eq7="other")


def test_trigger_threshold_is_strict():
    th_thr, ph_thr = 0.01, 0.02
    assert not bool(attitude_active(0.01, 0.02, th_thr, ph_thr))  # exactly at both
    assert bool(attitude_active(0.0101, 0.0, th_thr, ph_thr))
    assert bool(attitude_active(0.0, -0.0201, th_thr, ph_thr))
    assert not bool(attitude_active(-0.005, 0.015, th_thr, ph_thr))


def _obs(v_s, v_u, th, ph):
    z = jnp.zeros(4)
    return FullVehicleObs(
        jnp.asarray(v_s), jnp.asarray(v_u), z, jnp.asarray(th), jnp.asarray(ph), jnp.asarray(0.0)
    )


def test_attitude_controller_threshold_and_corners():
    ctrl = AttitudeCompensation.for_vehicle(
        SUV_DEFAULT, theta_threshold=0.01, phi_threshold=0.01, i_min=0.2, i_max=2.5
    )
    v = [0.1, -0.1, 0.2, -0.2]
    _, u = ctrl.step((), _obs(v, [0.0] * 4, 0.005, -0.009), None)  # below both thresholds
    np.testing.assert_array_equal(np.asarray(u), 0.2)
    # theta = phi = -0.02: LF compressed, RR extended, RF/LR depend on the arc lengths
    # (l_f = 1.317 > b_f/2 = 0.799: RF pitch-dominant -> compressed; l_r = 1.477 >
    # b_r/2 = 0.799: LR pitch-dominant -> extended).
    _, u = ctrl.step((), _obs(v, [0.0] * 4, -0.02, -0.02), None)
    # LF compressed, v = +0.1 -> I_min; RF compressed, v = -0.1 -> I_max;
    # LR extended, v = +0.2 -> I_max; RR extended, v = -0.2 -> I_min.
    np.testing.assert_array_equal(np.asarray(u), [0.2, 2.5, 2.5, 0.2])


def test_mixed_rule_four_cases_and_inactive():
    on, off = jnp.array(True), jnp.array(False)
    i_min, i_max, rho, mu = 0.0, 3.0, 0.7, 0.1
    assert float(mixed_current(on, on, True, i_min, i_max, rho, mu)) == 3.0  # rule (1)
    assert float(mixed_current(off, off, True, i_min, i_max, rho, mu)) == 0.0  # rule (2)
    np.testing.assert_allclose(float(mixed_current(on, off, True, i_min, i_max, rho, mu)), 2.1)
    np.testing.assert_allclose(float(mixed_current(off, on, True, i_min, i_max, rho, mu)), 0.3)
    # attitude rule not triggered -> vertical (sky-hook) current
    assert float(mixed_current(off, on, False, i_min, i_max, rho, mu)) == 0.0
    assert float(mixed_current(on, off, False, i_min, i_max, rho, mu)) == 3.0


def test_corner_skyhook_is_eq4():
    rng = np.random.default_rng(3)
    for _ in range(20):
        v_s, v_u = rng.normal(size=4), rng.normal(size=4)
        _, u = CornerSkyHook(i_min=0.5, i_max=2.0).step((), _obs(v_s, v_u, 0.0, 0.0), None)
        expected = np.where(v_s * (v_s - v_u) >= 0, 2.0, 0.5)
        np.testing.assert_array_equal(np.asarray(u), expected)


def test_mixed_with_rho1_mu0_equals_skyhook_and_imax0_is_passive():
    rng = np.random.default_rng(4)
    sky = CornerSkyHook()
    mixed = MixedController.for_vehicle(SUV_DEFAULT, rho=1.0, mu=0.0)
    passive = MixedController.for_vehicle(SUV_DEFAULT, i_max=0.0)
    for _ in range(50):
        obs = _obs(rng.normal(size=4), rng.normal(size=4), *rng.normal(scale=0.02, size=2))
        np.testing.assert_array_equal(
            np.asarray(mixed.step((), obs, None)[1]), np.asarray(sky.step((), obs, None)[1])
        )
        np.testing.assert_array_equal(np.asarray(passive.step((), obs, None)[1]), 0.0)


def test_combined_differs_from_skyhook_when_rules_disagree():
    ctrl = MixedController.for_vehicle(SUV_DEFAULT)  # rho 0.7, mu 0.1
    # LF: v_s > 0 and v_rel > 0 -> sky-hook I_max; body theta, phi < 0 compresses LF and
    # v_rel > 0 moves it back -> attitude I_min -> rho I_max.
    obs = _obs([0.2, 0.2, 0.2, 0.2], [0.1, 0.1, 0.1, 0.1], -0.02, -0.02)
    _, u = ctrl.step((), obs, None)
    np.testing.assert_allclose(float(u[0]), 0.7 * 3.0)


def test_invalid_controller_parameters():
    with pytest.raises(ParameterError, match="rho"):
        MixedController.for_vehicle(SUV_DEFAULT, rho=1.2)
    with pytest.raises(ParameterError, match="mu"):
        MixedController.for_vehicle(SUV_DEFAULT, mu=-0.1)
    with pytest.raises(ParameterError, match="theta_threshold"):
        MixedController.for_vehicle(SUV_DEFAULT, theta_threshold=-1.0)
    with pytest.raises(ParameterError, match="i_min"):
        CornerSkyHook(i_min=2.0, i_max=1.0)
    with pytest.raises(ParameterError, match="eq7"):
        MixedController.for_vehicle(SUV_DEFAULT, eq7="literal")
