"""Shared test harness: a bare impedance loop on the plant (no episode logic)."""

import numpy as np

from vaicam.config import default_config
from vaicam.control.impedance import CartesianImpedance
from vaicam.control.safety import SafetyLayer
from vaicam.plant import panda_model as pm
from vaicam.plant.plant import Plant
from vaicam.rollout.episode import start_configuration


def impedance_loop(pos_des_fn, steps, start=(0.45, 0.0, 0.30), cfg=None):
    """Run the impedance controller towards ``pos_des_fn(k)``; returns tip positions and Lambda_zz."""
    cfg = cfg or default_config()
    plant = Plant(cfg.plant)
    q0, rot = start_configuration(plant, *start)
    plant.reset(q0)
    imp = CartesianImpedance(cfg.impedance, pm.JOINT_DAMPING)
    imp.reset(q0)
    safety = SafetyLayer(cfg.safety)
    safety.reset(plant.data.qfrc_bias[:7])
    tau = np.zeros(7)
    xs = np.zeros((steps, 3))
    zero = np.zeros(6)
    st = plant.sense()
    lam = np.linalg.inv(st.jac @ np.linalg.solve(st.mass_matrix, st.jac.T))
    for k in range(steps):
        if k:
            st = plant.sense()
        xs[k] = st.tip_pos_m
        imp.torque(st.tip_pos_m, st.tip_rot, st.tip_twist, pos_des_fn(k), rot, zero, st.q, st.qd,
                   st.jac, st.mass_matrix, st.bias_nm, tau, st.minv_jac_t)
        safety.filter(tau, tau)
        plant.actuate(tau)
    return xs, lam


def simulate_short_dfc(root, flags, settle_s=0.3, controller="dfc"):
    """Run ``vaicam simulate --controller CONTROLLER`` (default dfc) on a short line with
    a short settle; returns the output folder (``root/run``)."""
    import json

    from vaicam import cli

    cfg = root / "config.json"
    cfg.write_text(json.dumps({"dfc": {"settle_s": settle_s}}))
    out = root / "run"
    assert cli.main(["simulate", "--controller", controller, *flags, "--config", str(cfg),
                     "--out", str(out)]) == 0
    return out


def train_tiny_dma(root, epochs=2, max_train_transitions=3000):
    """A DMA ensemble of the paper's architecture trained for seconds on quick data;
    returns its model folder (``root/model``)."""
    from vaicam.config import override
    from vaicam.ma.pipeline import train_model
    from vaicam.rollout.collect import collect

    collect("dma", "quick", root / "data", workers=1, progress=False)
    cfg = override(default_config(), "ensemble", epochs=epochs,
                   max_train_transitions=max_train_transitions)
    train_model(root / "data", "dma", root / "model", cfg=cfg, progress=False)
    return root / "model"


def replay_residuals(columns, optimizer, layout, handover_s=None):
    """Replay an episode's logged controller inputs through a fresh ``optimizer``.

    Over the contact steps (phases SETTLE and LINE) up to the first fallback or held
    reading, the optimizer is stepped with the logged state (the layout's columns),
    DFC output and force reference. Returns ``(logged, replayed)`` residuals: equal
    when the episode's controller assembled the model state, called the optimizer
    and applied its choice as documented. The supervisor hands the residual in over
    ``handover_s`` (default: the default config's) from the contact on, as ``w r*``
    with ``w`` rising from 0 to 1: those rows are checked to be ``|w r*| <= |r*|`` with
    the same sign and are left out of what is returned.
    """
    from vaicam.config import default_config
    from vaicam.control.phases import LINE, SETTLE

    if handover_s is None:
        handover_s = default_config().safety.supervisor.handover_s
    ramp = int(round(handover_s / default_config().plant.timestep_s))

    c = columns
    rows = np.flatnonzero((c["phase"] == SETTLE) | (c["phase"] == LINE))
    bad = np.flatnonzero(c["fallback"][rows] | c["sensor_hold"][rows])
    rows = rows[:bad[0]] if bad.size else rows
    optimizer.reset()
    state = np.zeros(layout.n_state)
    replayed = np.empty(rows.size)
    for i, k in enumerate(rows):
        for j, name in enumerate(layout.state_columns):
            state[j] = c[name][k]
        replayed[i] = optimizer.step(state, c["x_f_m"][k], c["f_ref_n"][k])
    logged = c["residual_m"][rows]
    w_r, r = logged[:ramp], replayed[:ramp]
    assert np.all(np.abs(w_r) <= np.abs(r) + 1e-15) and np.all(w_r * r >= 0.0)
    return logged[ramp:], replayed[ramp:]
