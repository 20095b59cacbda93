"""The surface suite of issue 23 (vaicam.surfaces): families drawn from seeds, split into
training and unseen surfaces by the seed alone, and realised by the plant's profile."""

import math

import numpy as np
import pytest

from vaicam.config import PlantConfig
from vaicam.errors import ConfigError
from vaicam.plant.plant import Plant
from vaicam.plant.surface_profile import compile_surface
from vaicam.surfaces import (
    FAMILIES,
    SUITE,
    SUITE_SEEDS,
    SUITE_TRAIN_SEEDS,
    SUITE_TRAINING,
    SUITE_UNSEEN,
    SUITE_UNSEEN_SEEDS,
    SURFACE_NAMES,
    SURFACES,
    HeightProfile,
    StiffnessRamp,
    draw_surface,
    get_surface,
)


def test_the_suite_is_split_by_seed_and_every_member_is_in_the_catalogue():
    assert set(SUITE) <= set(SURFACES) and set(SUITE) <= set(SURFACE_NAMES)
    assert not set(SUITE_TRAINING) & set(SUITE_UNSEEN)
    assert not set(SUITE_TRAIN_SEEDS) & set(SUITE_UNSEEN_SEEDS)
    assert SUITE_TRAINING[0] == "default" and {"soft", "pad_mu"} <= set(SUITE_UNSEEN)
    assert len(FAMILIES) >= 3
    for fam in FAMILIES:
        for k in SUITE_SEEDS:
            name = f"{fam}_{k}"
            assert (name in SUITE_TRAINING) == (k in SUITE_TRAIN_SEEDS)
            assert (name in SUITE_UNSEEN) == (k in SUITE_UNSEEN_SEEDS)
            assert get_surface(name) == draw_surface(fam, k)       # drawn from its seed
    # different seeds draw different members
    assert draw_surface("ramp", 0) != draw_surface("ramp", 1)
    with pytest.raises(ConfigError, match="unknown surface family"):
        draw_surface("marble", 0)


@pytest.mark.parametrize("seed", range(8))
def test_family_draws_stay_in_their_declared_ranges(seed):
    ramp = draw_surface("ramp", seed).stiffness_ramp
    soft, stiff = sorted((ramp.k_start_npm, ramp.k_end_npm))
    assert 3e3 <= soft <= 3e4 and 3e5 <= stiff <= 5.2e6
    assert -0.5 <= ramp.y_start_m <= -0.1 and ramp.y_end_m <= 0.6
    assert 0.3 <= ramp.y_end_m - ramp.y_start_m + 1e-12 or ramp.y_end_m == 0.6
    patch = draw_surface("patch", seed)
    mus = [patch.base.mu] + [p.material.mu for p in patch.patches]
    assert 3 <= len(mus) <= 6 and all(0.1 <= m <= 0.6 for m in mus)
    assert patch.native_stiffness
    h = draw_surface("wavy", seed).height
    assert abs(h.slope) <= 5e-3 and 1e-4 <= h.amp_m <= 5e-4 and 0.1 <= h.wavelength_m <= 0.4


def test_the_profile_realises_a_stiffness_ramp_log_linearly():
    s = get_surface("ramp_1")
    r = s.stiffness_ramp
    prof = compile_surface(s, 0.2)
    assert prof.stiffness_varies
    mid = 0.5 * (r.y_start_m + r.y_end_m)
    k_mid, b_mid = prof.spring_at(mid)
    assert k_mid == pytest.approx(math.sqrt(r.k_start_npm * r.k_end_npm), rel=1e-3)
    assert b_mid == pytest.approx(r.damping_ratio * math.sqrt(k_mid), rel=1e-3)
    # sampled exactly (the ramp is its own transition), constant beyond it
    for y in (-0.6, r.y_start_m + 0.1, 0.6):
        assert prof.spring_at(y)[0] == pytest.approx(r.material_at(y).stiffness_npm, rel=1e-3)
    plant = Plant(PlantConfig(surface="ramp_1"))
    assert plant.contact_stiffness_npm(mid) == pytest.approx(k_mid)
    with pytest.raises(ConfigError):
        StiffnessRamp(0.1, 0.0, 1e4, 1e5, 1.0)


def test_the_profile_samples_the_patchwork_mu_and_the_height():
    s = get_surface("patch_0")
    prof = compile_surface(s, 0.2)
    assert prof.mu_varies and not prof.stiffness_varies and not prof.height_varies
    for p in s.patches:
        mid = 0.5 * (max(p.y_min_m, -0.8) + min(p.y_max_m, 0.8))
        if p.y_max_m - p.y_min_m > 0.06:      # the interior of a band is exact
            assert prof.mu_at(mid) == pytest.approx(p.material.mu, abs=1e-12)
    w = get_surface("wavy_0")
    prof = compile_surface(w, 0.2)
    assert prof.height_varies and not prof.mu_varies
    ys = np.linspace(-0.6, 0.6, 97)
    got = np.array([prof.height_at(y) for y in ys])
    want = np.array([w.height.height_at(y) for y in ys])
    assert np.max(np.abs(got - want)) < 1e-6          # 1 mm grid, linear interpolation
    assert compile_surface(get_surface("default"), 0.2).height_at(0.3) == 0.0
    with pytest.raises(ConfigError):
        HeightProfile(amp_m=0.01)


def test_the_plant_moves_the_table_under_the_tip_on_a_wavy_surface():
    w = get_surface("wavy_0")
    plant = Plant(PlantConfig(surface="wavy_0"))
    assert plant.y_varies
    z0 = plant._table_z0
    for y in (-0.4, 0.0, 0.35):
        plant.table_at(y)
        got = float(plant.model.geom_pos[plant.table_geom][2]) - z0
        assert got == pytest.approx(w.height.height_at(y), abs=1e-6)
    # on top of plant.table_waviness_* (issue 21): the two heights add
    both = Plant(PlantConfig(surface="wavy_0", table_waviness_amp_m=0.001,
                             table_waviness_wavelength_m=0.5))
    both.table_at(0.1)
    got = float(both.model.geom_pos[both.table_geom][2]) - both._table_z0
    want = w.height.height_at(0.1) + 0.001 * math.sin(2 * math.pi * 0.1 / 0.5)
    assert got == pytest.approx(want, abs=1e-6)
    flat = Plant(PlantConfig())
    assert not flat.y_varies
