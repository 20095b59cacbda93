"""The plant's own stability limit (vaicam.experiments.stability): the largest DFC
integral gain that decays on static contact, measured by bisection, against the gain
margin of the loop integrator + delay + filters computed from the same parameters.

Recorded values: a change to the plant or the loop that moves a measured or an
analytic limit fails here (update the recorded numbers and docs/design.md section 23
together, and say why in the commit)."""

import pytest

from vaicam.config import default_config, override
from vaicam.experiments import stability as S

#: (measured ki_max, discrete bound, continuous bound) [m/(N s)], 6 bisection steps.
RECORDED = {"ideal": (1.255, 1.1769, 0.9243), "fci": (0.2534, 0.2701, 0.2079)}


@pytest.fixture(scope="module")
def report():
    return S.stability_report(("ideal", "fci"), steps=6)


@pytest.mark.parametrize("hardware", ["ideal", "fci"])
def test_measured_limit_agrees_with_the_sampled_bound_within_25_percent(report, hardware):
    r = report[hardware]
    assert 0.75 <= r["measured_over_discrete"] <= 1.25, S.to_markdown(report)


def test_the_continuous_bound_holds_where_the_crossover_is_far_below_nyquist(report):
    # fci: phase crossover ~50-60 Hz, the continuous integrator-plus-delay model applies
    assert 0.75 <= report["fci"]["measured_over_continuous"] <= 1.25
    # ideal: crossover at the Nyquist rate (500 Hz), where a sampled integrator has half
    # a period of lead over 1/s: the continuous formula underestimates the limit
    assert report["ideal"]["analytic"]["discrete"]["crossover_hz"] == pytest.approx(500.0)
    assert report["ideal"]["measured_over_continuous"] > 1.25


@pytest.mark.parametrize("hardware", ["ideal", "fci"])
def test_limits_are_the_recorded_ones(report, hardware):
    measured, discrete, continuous = RECORDED[hardware]
    r = report[hardware]
    assert r["measured"]["ki_max_mpns"] == pytest.approx(measured, rel=2e-3)
    assert r["analytic"]["discrete"]["ki_max_mpns"] == pytest.approx(discrete, rel=1e-3)
    assert r["analytic"]["continuous"]["ki_max_mpns"] == pytest.approx(continuous, rel=1e-3)


def test_the_fci_delays_lower_the_limit_and_the_bracket_is_honest(report):
    assert report["fci"]["analytic"]["delay_periods"] == 3
    assert report["ideal"]["analytic"]["delay_periods"] == 1
    for hw in ("ideal", "fci"):
        trials = report[hw]["measured"]["trials"]
        lo, hi = report[hw]["measured"]["bracket"]
        assert any(t["ki_mpns"] == lo and not t["growing"] for t in trials)
        assert any(t["ki_mpns"] == hi and t["growing"] for t in trials)


def test_the_ideal_sampled_bound_is_two_over_k_dt():
    m = S.loop_model(default_config())
    ki, f = S.discrete_limit(m)
    assert ki == pytest.approx(2.0 / (m.k_npm * m.dt), rel=1e-6) and f == pytest.approx(500.0)


def test_more_latency_lowers_both_bounds():
    base = override(default_config(), "plant", hardware="fci")
    slow = override(base, "plant", ft_sensor_latency_s=0.003)
    a, b = S.analytic_limits(base), S.analytic_limits(slow)
    assert b["delay_periods"] == a["delay_periods"] + 2
    for form in ("discrete", "continuous"):
        assert b[form]["ki_max_mpns"] < 0.8 * a[form]["ki_max_mpns"]


def test_the_paper_dfc_is_a_first_order_loop_with_bandwidth_k_ki_over_2_pi():
    # far below every delay's corner, the DFC loop is k ki / (s + k ki): -3 dB at k ki / 2 pi
    from vaicam.experiments.bandwidth import bandwidth

    r = bandwidth(default_config(), "dfc", steps=3)
    assert r["bandwidth_hz"] == pytest.approx(r["integrator_hz"], rel=0.05)
