"""The fci plant profile (plant.hardware = "fci"): the FCI's command path and the F/T
sensor's latency and filter, as laws (vaicam.plant.fci, vaicam.plant.sensor)."""

import math

import numpy as np
import pytest

from vaicam.config import PlantConfig, default_config, override
from vaicam.plant.fci import FCI_P, FCI_S, fci_command
from vaicam.plant.plant import Plant
from vaicam.plant.sensor import PL_P, PL_S, ft_sensor


def _fci_plant(**kw) -> Plant:
    return Plant(PlantConfig(hardware="fci", **kw))


def test_libfrankas_filter_gain_and_the_one_tick_delay():
    plant = _fci_plant()
    fp = plant.pp[PL_P.fci:PL_P.fci + FCI_P.N]
    dt = plant.dt
    g = dt / (dt + 1.0 / (2.0 * math.pi * 100.0))      # lowpass_filter.cpp, 100 Hz
    assert fp[FCI_P.gain] == pytest.approx(g, rel=1e-15) and fp[FCI_P.delay] == 1.0
    fs = np.zeros(FCI_S.N)
    ctrl = np.full(7, 2.0)                              # the torque holding the arm
    tau = np.full(7, 3.0)                               # a step of 1 Nm from period 0 on
    applied = []
    for _ in range(4):
        assert fci_command(fp, fs, tau, ctrl, 0.0) == 0
        applied.append(ctrl[0])
    y1 = g * 3.0 + (1 - g) * 2.0
    y2 = g * 3.0 + (1 - g) * y1
    assert applied[0] == 2.0                            # period 0 still the old command
    assert applied[1:3] == [pytest.approx(y1), pytest.approx(y2)]


def test_a_lost_cycle_keeps_the_last_command_and_too_many_stop_the_robot():
    plant = _fci_plant(fci_lost_cycles_abort=3, fci_torque_cutoff_hz=1000.0)
    fp = plant.pp[PL_P.fci:PL_P.fci + FCI_P.N]
    assert fp[FCI_P.gain] == 1.0                        # kMaxCutoffFrequency: no filter
    fs = np.zeros(FCI_S.N)
    ctrl = np.zeros(7)
    fci_command(fp, fs, np.full(7, 1.0), ctrl, 0.0)     # sent; applied next period
    assert ctrl[0] == 0.0
    assert fci_command(fp, fs, np.full(7, 5.0), ctrl, 0.0) == 0 and ctrl[0] == 1.0
    assert fci_command(fp, fs, np.full(7, 7.0), ctrl, 1.0) == 0 and ctrl[0] == 1.0  # lost
    assert fci_command(fp, fs, np.full(7, 8.0), ctrl, 1.0) == 0 and ctrl[0] == 1.0
    assert fci_command(fp, fs, np.full(7, 9.0), ctrl, 1.0) == 1                      # 3 in a row
    assert fs[FCI_S.lost] == 3.0


def test_lost_cycles_are_seeded_about_two_percent_and_leave_the_noise_alone():
    ideal, fci = Plant(PlantConfig(), seed=5), _fci_plant()
    fci.reset(ideal.data.qpos[:7].copy(), seed=5)
    ideal.reset(ideal.data.qpos[:7].copy(), seed=5)
    lost = fci.lost_block(200_000)
    assert 0.018 < lost.mean() < 0.022 and set(np.unique(lost)) == {0.0, 1.0}
    assert np.array_equal(ideal.noise_block(1000), fci.noise_block(1000))
    assert not ideal.lost_block(100).any()
    fci.reset(ideal.data.qpos[:7].copy(), seed=5)
    assert np.array_equal(fci.lost_block(200_000), lost)


def test_the_ft_sensor_averages_two_samples_one_period_late():
    plant = _fci_plant()
    p, s = plant.pp, np.zeros(PL_S.N)
    assert p[PL_P.ft_taps] == 2.0 and p[PL_P.ft_lat] == 1.0
    out = [ft_sensor(p, s, f) for f in (1.0, 1.0, 5.0, 5.0, 5.0, 5.0)]
    assert out == [1.0, 1.0, 1.0, 3.0, 5.0, 5.0]        # the step: 1 late, then half, then all
    # the moving average of 2 taps at 1 kHz: -3 dB at 250 Hz (Bota's 252 Hz FIR)
    w = 2 * math.pi * 250.0 * plant.dt
    assert abs((1 + np.exp(-1j * w)) / 2) == pytest.approx(1 / math.sqrt(2), rel=1e-9)


def test_latency_rounds_up_to_whole_periods_and_is_bounded():
    assert _fci_plant(ft_sensor_latency_s=0.000288).pp[PL_P.ft_lat] == 1.0    # RDT's 288 us
    assert _fci_plant(ft_sensor_latency_s=0.0).pp[PL_P.ft_lat] == 0.0
    assert _fci_plant(ft_sensor_latency_s=0.0021).pp[PL_P.ft_lat] == 3.0
    assert Plant(PlantConfig(ft_sensor_latency_s=0.003)).pp[PL_P.ft_taps] == 0.0  # ideal: off


def test_fci_episode_runs_records_its_lost_cycles_and_ideal_ones_do_not():
    from vaicam.rollout.episode import run_episode

    base = override(default_config(), {"episode": {"speed_mps": 0.2, "length_m": 0.1},
                                       "dfc": {"settle_s": 0.1}})
    m = run_episode(override(base, "plant", hardware="fci")).metrics
    assert m["status"] == "completed" and 0 < m["lost_cycles"] < 0.05 * m["steps"]
    assert "lost_cycles" not in run_episode(base).metrics
