"""Shared test harness: a bare impedance loop on the plant (no episode logic)."""

import numpy as np

from vaicam.config import default_config
from vaicam.control.impedance import CartesianImpedance
from vaicam.control.safety import SafetyLayer
from vaicam.experiments.episode import start_configuration
from vaicam.plant import panda_model as pm
from vaicam.plant.plant import Plant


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
