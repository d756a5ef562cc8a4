"""Prescribed kinematics: the paper's rest-to-rest profile (NOTES §4) and spline smoothing."""

from __future__ import annotations

import numpy as np
import pytest

from spinestab.conventions import to_clinical, to_clinical_deg
from spinestab.mechanics.motion import Motion, from_samples, point_to_point

pytestmark = pytest.mark.usefixtures("strict_fp")

THETA_F = np.deg2rad(60.0)
T = 1.0
TARGET = np.array([-THETA_F, 0.5 * THETA_F, -0.25 * THETA_F])  # three coordinates at once
# Closed-form samples: round-off only.
ATOL_EXACT = 1e-12
# Peaks located on a 10 kHz grid, which contains t = T/4 and T/2 exactly.
RATE = 10000.0
# Numerical differentiation of the samples by np.gradient (2nd-order central differences,
# h = 1e-4 s): truncation h^2/6 |q'''| <= 1e-8/6 * (2 pi)^2 * 1.05 ~ 7e-8, and
# h^2/6 |q''''| ~ 3e-7 for qdd.
ATOL_GRADIENT_QD = 1e-6  # rad/s
ATOL_GRADIENT_QDD = 3e-6  # rad/s^2
# Smoothing spline (penalty chosen by GCV) on noiseless 200 Hz samples of a 0.5 Hz
# sinusoid of amplitude <= 0.5 rad. The penalty and the natural end conditions bend the fit
# near the ends (observed 3e-5 rad, 2e-3 rad/s there), so the values are checked everywhere
# with a loose bound and, with bounds ~5x the observed 1e-6 rad, 3e-6 rad/s and 1e-4
# rad/s^2 error, on the central 80 % of the record.
ATOL_SPLINE_Q_ALL = 1e-4  # rad
ATOL_SPLINE_Q = 5e-6  # rad
ATOL_SPLINE_QD = 2e-5  # rad/s
ATOL_SPLINE_QDD = 5e-4  # rad/s^2


@pytest.fixture
def p2p():
    return point_to_point(np.zeros(3), TARGET, duration=T, rate_hz=RATE)


def test_point_to_point_is_rest_to_rest(p2p):
    np.testing.assert_allclose(p2p.q[0], 0.0, atol=ATOL_EXACT)
    np.testing.assert_allclose(p2p.q[-1], TARGET, atol=ATOL_EXACT)
    for arr in (p2p.qd, p2p.qdd):
        np.testing.assert_allclose(arr[[0, -1]], 0.0, atol=ATOL_EXACT)
    assert p2p.time[0] == 0.0 and p2p.time[-1] == pytest.approx(T, abs=ATOL_EXACT)


def test_point_to_point_peaks(p2p):
    """Peak rate 2 theta_f / T at T/2, peak acceleration 2 pi theta_f / T^2 at T/4 (and its
    negative at 3T/4): 120 deg/s and 377 deg/s^2 for 60 deg in 1 s."""
    qd0, qdd0 = p2p.qd[:, 0], p2p.qdd[:, 0]  # coordinate 0 moves by -theta_f
    rate, accel = to_clinical(p2p.qd)[:, 0], to_clinical(p2p.qdd)[:, 0]  # flexion +
    i = np.argmax(np.abs(qd0))
    assert p2p.time[i] == pytest.approx(T / 2, abs=ATOL_EXACT)
    assert rate[i] == pytest.approx(2 * THETA_F / T, abs=ATOL_EXACT)
    assert to_clinical_deg(p2p.qd)[i, 0] == pytest.approx(120.0, abs=1e-9)
    i = np.argmin(qdd0)
    assert p2p.time[i] == pytest.approx(T / 4, abs=ATOL_EXACT)
    assert accel[i] == pytest.approx(2 * np.pi * THETA_F / T**2, abs=ATOL_EXACT)
    assert to_clinical_deg(p2p.qdd)[i, 0] == pytest.approx(377.0, abs=0.5)
    i = np.argmax(qdd0)
    assert p2p.time[i] == pytest.approx(3 * T / 4, abs=ATOL_EXACT)
    # Every coordinate follows the same profile scaled by its excursion.
    np.testing.assert_allclose(p2p.q * TARGET[0], p2p.q[:, :1] * TARGET, atol=ATOL_EXACT)


def test_point_to_point_derivatives_are_consistent(p2p):
    h = 1.0 / RATE
    qd_num = np.gradient(p2p.q, h, axis=0, edge_order=2)
    qdd_num = np.gradient(p2p.qd, h, axis=0, edge_order=2)
    np.testing.assert_allclose(p2p.qd[1:-1], qd_num[1:-1], rtol=0, atol=ATOL_GRADIENT_QD)
    np.testing.assert_allclose(p2p.qdd[1:-1], qdd_num[1:-1], rtol=0, atol=ATOL_GRADIENT_QDD)


def test_point_to_point_holds_still_outside_the_movement():
    m = point_to_point(
        [0.1, 0.0, 0.0],
        [0.4, 0.0, 0.0],
        duration=0.5,
        rate_hz=100.0,
        hold_before=0.2,
        hold_after=0.3,
    )
    assert m.n_frames == 101
    before, after = m.time < 0.2 - 1e-9, m.time > 0.7 + 1e-9
    np.testing.assert_allclose(m.q[before, 0], 0.1, atol=ATOL_EXACT)
    np.testing.assert_allclose(m.q[after, 0], 0.4, atol=ATOL_EXACT)
    np.testing.assert_allclose(m.qd[before | after], 0.0, atol=ATOL_EXACT)
    np.testing.assert_allclose(m.qdd[before | after], 0.0, atol=ATOL_EXACT)


@pytest.mark.parametrize(
    "duration, rate_hz, n_expected",
    [
        (0.5, 3.0, 2),
        (1.0, 2.5, 3),
        (0.29, 100.0, 30),
        (1.2, 1000.0, 1201),
        (1.0, 1000.0, 1001),
    ],
)
def test_point_to_point_samples_stay_within_the_span(duration, rate_hz, n_expected):
    # Regression: the sample count was round(span * rate) + 1, so 0.5 s at 3 Hz was sampled
    # at 0, 1/3 and 2/3 s, past the end of the requested span.
    m = point_to_point(np.zeros(3), TARGET, duration=duration, rate_hz=rate_hz)
    assert m.n_frames == n_expected
    assert m.time[-1] <= duration + 1e-12
    assert duration - m.time[-1] < 1.0 / rate_hz


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(duration=0.0, rate_hz=100.0), "duration"),
        (dict(duration=1.0, rate_hz=-5.0), "rate_hz"),
        (dict(duration=1.0, rate_hz=100.0, hold_before=-0.1), "hold_before"),
        (dict(duration=1.0, rate_hz=100.0, hold_after=np.nan), "hold_after"),
    ],
)
def test_point_to_point_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        point_to_point(np.zeros(3), TARGET, **kwargs)


# ------------------------------------------------------------------ from_samples


def sinusoid(t):
    w = 2 * np.pi * 0.5
    amp = np.array([0.5, -0.2, 0.3])
    return (
        amp * np.sin(w * t[:, None]),
        amp * w * np.cos(w * t[:, None]),
        -amp * w**2 * np.sin(w * t[:, None]),
    )


def test_from_samples_recovers_a_sinusoid_and_its_derivatives():
    t = np.linspace(0.0, 2.0, 401)
    q, qd, qdd = sinusoid(t)
    m = from_samples(t, q)
    np.testing.assert_allclose(m.time, t, atol=ATOL_EXACT)
    inner = (t > 0.2) & (t < 1.8)
    np.testing.assert_allclose(m.q, q, rtol=0, atol=ATOL_SPLINE_Q_ALL)
    np.testing.assert_allclose(m.q[inner], q[inner], rtol=0, atol=ATOL_SPLINE_Q)
    np.testing.assert_allclose(m.qd[inner], qd[inner], rtol=0, atol=ATOL_SPLINE_QD)
    np.testing.assert_allclose(m.qdd[inner], qdd[inner], rtol=0, atol=ATOL_SPLINE_QDD)


def test_from_samples_resamples_at_the_requested_rate():
    t = np.linspace(0.0, 2.0, 201)
    m = from_samples(t, sinusoid(t)[0], rate_hz=50.0)
    np.testing.assert_allclose(np.diff(m.time), 0.02, atol=ATOL_EXACT)
    assert m.time[0] == 0.0 and m.time[-1] == pytest.approx(2.0, abs=ATOL_EXACT)
    inner = (m.time > 0.2) & (m.time < 1.8)
    np.testing.assert_allclose(m.qd[inner], sinusoid(m.time)[1][inner], atol=ATOL_SPLINE_QD)


def test_from_samples_smooths_noise():
    """Heavy smoothing of noisy samples lands closer to the true signal than the samples."""
    rng = np.random.default_rng(7)
    t = np.linspace(0.0, 2.0, 401)
    q = sinusoid(t)[0]
    noisy = q + rng.normal(scale=0.01, size=q.shape)
    m = from_samples(t, noisy)
    assert np.sqrt(np.mean((m.q - q) ** 2)) < 0.5 * np.sqrt(np.mean((noisy - q) ** 2))


@pytest.mark.parametrize(
    "time, q, match",
    [
        (np.array([0.0, 0.1, 0.1, 0.3, 0.4, 0.5]), np.zeros((6, 3)), "increase strictly"),
        (np.array([0.0, 0.2, 0.1, 0.3, 0.4, 0.5]), np.zeros((6, 3)), "increase strictly"),
        (
            np.linspace(0, 1, 6),
            np.where(np.arange(18).reshape(6, 3) == 7, np.nan, 0.0),
            "sample 2 is not finite",
        ),
        (np.array([0.0, np.nan, 0.2, 0.3, 0.4, 0.5]), np.zeros((6, 3)), "sample 1 is not finite"),
        (np.linspace(0, 1, 4), np.zeros((4, 3)), "at least 5 samples"),
        (np.linspace(0, 1, 6), np.zeros((6, 2)), "shape"),
    ],
)
def test_from_samples_rejects_bad_series(time, q, match):
    with pytest.raises(ValueError, match=match):
        from_samples(time, q)


def test_samples_in_the_wrong_time_unit_are_named():
    """Times in microseconds read as seconds: a recording shorter than one output sample,
    or steps so small that the spline fit is ill-posed (scipy's words alone named nothing)."""
    t = np.arange(200) * 1e-8
    q = np.column_stack([np.sin(t * 1e6), 0 * t, 0 * t])
    with pytest.raises(
        ValueError, match=r"span 1\.99e-06 s, less than one sample interval at 100 Hz"
    ):
        from_samples(t, q, rate_hz=100.0)
    with pytest.raises(
        ValueError, match="time steps are 1e-08 to 1e-08 s: are the times in seconds"
    ):
        from_samples(t, q, rate_hz=1e9)
    # Exactly one interval, to the rounding of the times (1.2 - 1.1 is 0.0999999999999999):
    # two samples, not an error.
    m = from_samples(np.linspace(1.1, 1.2, 6), np.zeros((6, 3)), rate_hz=10.0)
    np.testing.assert_allclose(m.time, [1.1, 1.2])


def test_from_samples_rejects_negative_smoothing():
    t = np.linspace(0, 1, 10)
    with pytest.raises(ValueError, match="smoothing"):
        from_samples(t, np.zeros((10, 3)), smoothing=-1.0)


@pytest.mark.parametrize("rate_hz", [0.0, -5.0, np.nan, np.inf])
def test_from_samples_rejects_bad_rate(rate_hz):
    # Regression: from_samples did not check rate_hz, so 0 or a negative rate returned a
    # Motion with no frames (0 Hz also warned of 0/0), and NaN failed deep inside with
    # "cannot convert float NaN to integer".
    t = np.linspace(0, 1, 10)
    with pytest.raises(ValueError, match="rate_hz must be > 0"):
        from_samples(t, np.zeros((10, 3)), rate_hz=rate_hz)


def test_motion_is_read_only_and_checks_shapes():
    m = point_to_point(np.zeros(3), TARGET, duration=T, rate_hz=10.0)
    with pytest.raises(ValueError, match="read-only"):
        m.q[0, 0] = 1.0
    with pytest.raises(ValueError, match="qd must have shape"):
        Motion(time=np.arange(3.0), q=np.zeros((3, 3)), qd=np.zeros((2, 3)), qdd=np.zeros((3, 3)))
