"""One control cycle, written once: the same episodes compiled or not, fused or staged,
and on every CPU (the recorded digests).

The laws (:mod:`vaicam.jit`) run compiled in this process; a subprocess runs the very
same functions uncompiled (``VAICAM_CYCLE=reference``). Models are drawn by numpy from a
seed (:func:`vaicam.ma.seeded.seeded_model`), so no digest depends on training.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import vaicam.jit as jit
from vaicam.experiments import digests as D
from vaicam.registry import CONTROLLERS
from vaicam.rollout.faults import FAULT_KINDS

RECORDED = Path(__file__).parent / "data" / "digests.json"
ROOT = Path(__file__).resolve().parents[1]


def _uncompiled(names: list[str]) -> dict:
    """The digests of ``names`` run uncompiled, in a fresh interpreter."""
    code = ("import json, sys\n"
            "from vaicam.experiments.digests import behaviour_digests\n"
            "from vaicam import jit\n"
            "assert not jit.COMPILED\n"
            "print(json.dumps(behaviour_digests('all', names=json.loads(sys.argv[1]))))\n")
    env = dict(os.environ, VAICAM_CYCLE="reference", PYTHONWARNINGS="ignore")
    out = subprocess.run([sys.executable, "-c", code, json.dumps(names)], env=env, cwd=ROOT,
                         capture_output=True, text=True, timeout=900, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


#: Every registry row nominal and faulted, every fault kind, every feature beside the paper.
ALL = D.cases("all")
#: Uncompiled runs are slow: every registry row (nominal) and every fault kind, and the
#: features that take their own code paths.
FAULTED = D.FAULTED_CONTROLLER
UNCOMPILED = sorted({*(f"{n}/nominal" for n in CONTROLLERS),
                     *(f"{FAULTED}/fault:{k}" for k in FAULT_KINDS),
                     "vaicam/encoder", "vaicam/pad_mu", "dfc/critical_damping",
                     "vaicam_plus/lookahead", "perfect/horizon", "dfc/exploration",
                     "oracle/setpoint_beta", f"{FAULTED}/chatter_fallback", "plugin/nominal",
                     "vaicam/fci", "dfc/fci_abort", "dfc/wavy",
                     "dfc_adaptive/ramp", "dfc_adaptive/adaptive_guard",
                     "dfc_adaptive/wavy_surface",
                     "vaicam_m_plus/markov_lookahead"})


def test_the_cases_cover_every_registry_row_and_fault_kind():
    assert {f"{n}/nominal" for n in CONTROLLERS} <= set(ALL)
    assert {f"{n}/faulted" for n in CONTROLLERS} <= set(ALL)
    assert {f"{FAULTED}/fault:{k}" for k in FAULT_KINDS} == {
        k for k in ALL if ":" in k and k.startswith(f"{FAULTED}/fault")}
    assert set(UNCOMPILED) <= set(ALL)


@pytest.fixture(scope="module")
def compiled():
    return D.behaviour_digests("all")


def test_compiled_runs_are_really_compiled():
    assert jit.COMPILED, "numba is a core dependency: the test suite runs the compiled laws"


def test_compiled_and_uncompiled_give_identical_episodes(compiled):
    got = _uncompiled(UNCOMPILED)
    assert sorted(got) == UNCOMPILED
    differ = [k for k in UNCOMPILED if got[k] != compiled[k]]
    assert not differ, f"compiled and uncompiled differ: {differ}"


def test_one_law_call_per_period_equals_the_laws_one_by_one(compiled):
    staged = D.behaviour_digests("all", loop="staged")
    differ = [k for k in ALL if staged[k] != compiled[k]]
    assert not differ, f"fused and staged differ: {differ}"


def test_the_cases_are_distinct_where_the_behaviour_is(compiled):
    # a case that changed nothing would test nothing: the learned controllers act, the
    # faults are seen, the features take their paths
    base = compiled["vaicam/nominal"]["columns"]
    safe = compiled[f"{FAULTED}/nominal"]["columns"]
    assert compiled["dfc/nominal"]["columns"] != base and safe != base
    assert compiled["vaicam_m_plus/markov_lookahead"]["columns"] != \
        compiled["vaicam_m_plus/nominal"]["columns"]
    for k in ("vaicam/encoder", "vaicam/pad_mu"):
        assert compiled[k]["columns"] != base, k
    assert compiled["vaicam_plus/lookahead"]["columns"] != compiled["vaicam_plus/nominal"][
        "columns"]
    assert compiled["vaicam_plus/supervisor_off"]["columns"] != compiled["vaicam_plus/nominal"][
        "columns"]
    for k in (f"{FAULTED}/chatter_fallback", *(f"{FAULTED}/fault:{f}" for f in FAULT_KINDS)):
        assert compiled[k]["columns"] != safe, k
    assert compiled["dfc/exploration"]["columns"] != compiled["dfc/nominal"]["columns"]
    assert compiled["dfc_adaptive/nominal"]["columns"] != compiled["dfc_tuned/nominal"]["columns"]
    assert compiled["vaicam_m_adaptive/nominal"]["columns"] != \
        compiled["dfc_adaptive/nominal"]["columns"]
    assert compiled["dfc_adaptive/wavy_surface"]["columns"] != \
        compiled["dfc_adaptive/nominal"]["columns"]
    assert compiled[f"{FAULTED}/fault:nan_model"]["metrics"]["fallback_steps"] > 0
    assert compiled[f"{FAULTED}/chatter_fallback"]["metrics"]["chatter_fallback_steps"] > 0
    assert compiled[f"{FAULTED}/nominal"]["metrics"]["faults_detected"].get("model_error")
    assert compiled["vaicam/fci"]["columns"] != base
    assert compiled["vaicam/fci"]["metrics"]["lost_cycles"] > 0
    assert compiled["dfc_tuned/fci_tuned"]["columns"] != compiled["dfc_tuned/nominal"]["columns"]
    assert compiled["dfc/fci_abort"]["metrics"]["status"] == "communication_constraints_violation"
    assert compiled["dfc/wavy"]["columns"] != compiled["dfc/nominal"]["columns"]


def test_recorded_digests_hold_on_this_cpu(compiled):
    """The digests of tests/data/digests.json were recorded on an AMD EPYC (Zen 2, AVX2);
    equal digests here mean the same bits on this CPU (Intel or AMD, AVX2 or AVX-512)."""
    from vaicam.provenance import cpu_model

    recorded = json.loads(RECORDED.read_text())
    assert set(D.cases("core")) <= set(recorded)
    differ = [k for k in recorded if compiled.get(k) != recorded[k]]
    assert not differ, (f"digests differ from {RECORDED.name} on {cpu_model()}: {differ} (a "
                        "changed law must regenerate the file: vaicam digests --out "
                        "tests/data/digests.json)")


def test_every_module_with_a_law_stamps_the_compiled_cache():
    """The cache of compiled laws is keyed by the sources of jit.LAW_MODULES: a law in
    a module not listed could run stale machine code after an edit."""
    import importlib
    import pkgutil

    import vaicam

    for info in pkgutil.walk_packages(vaicam.__path__, "vaicam."):
        if info.name.startswith(("vaicam.cli", "vaicam.ecosystem")):
            continue
        importlib.import_module(info.name)
    modules = {name.split(":")[0] for name in jit.LAWS}
    assert modules and modules <= set(jit.LAW_MODULES), modules - set(jit.LAW_MODULES)


def test_a_read_only_install_caches_in_the_users_cache_folder(monkeypatch, tmp_path):
    """Where the package's own folder is not writable, the compiled laws go to
    ~/.cache/vaicam/numba (or NUMBA_CACHE_DIR when set)."""
    if not jit.COMPILED:
        pytest.skip("uncompiled: nothing is cached")
    real_makedirs = os.makedirs

    def refuse_package(path, *a, **k):
        if str(path).startswith(jit._PKG_DIR):
            raise PermissionError(path)
        return real_makedirs(path, *a, **k)

    monkeypatch.setattr(os, "makedirs", refuse_package)
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    saved = list(jit._LOCATOR_DIR)
    jit._LOCATOR_DIR.clear()
    try:
        where = Path(jit._VaicamCacheLocator._choose())
    finally:
        jit._LOCATOR_DIR[:] = saved
    assert where.parent == tmp_path / "cache" / "vaicam" / "numba" and where.is_dir()
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "mine"))
    jit._LOCATOR_DIR.clear()
    try:
        where = Path(jit._VaicamCacheLocator._choose())
    finally:
        jit._LOCATOR_DIR[:] = saved
    assert where.parent == tmp_path / "mine"
