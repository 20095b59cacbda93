"""The command path of a Panda through libfranka's FCI, as a plant-side law
(``plant.hardware = "fci"``; docs/design.md section 23).

What happens to the controller's joint torque between its computation and MuJoCo's
``ctrl`` (the controller does not know about any of it):

* *one tick later*: the torque computed from the state of period k is applied from the
  next 1 kHz tick on (``fci_command_delay_periods = 1``, libfranka's control loop);
* *libfranka's low-pass*: ``lowpassFilter`` of ``lowpass_filter.h``, first order,
  ``gain = dt / (dt + 1 / (2 pi f_c))``, ``y = gain tau + (1 - gain) y_last`` with
  ``y_last`` the last command the robot received, 100 Hz by default
  (``kDefaultCutoffFrequency``; ``fci_torque_cutoff_hz``, 1000 Hz = off);
* *lost cycles*: in a lost period the command does not reach the robot, which keeps
  applying the last one it received (~2 % of the periods of a Panda,
  ``fci_lost_cycle_rate``, drawn per episode from its seed); ``fci_lost_cycles_abort``
  lost in a row stop the robot (``communication_constraints_violation``): the law
  returns 1 and the episode ends.

The 1000 Nm/s torque-rate limit (libfranka's ``kMaxTorqueRate``) is the controller's
own safety filter (``safety.tau_rate_max_nm_per_step``), applied before this path.
Assumption: the whole torque, gravity compensation included, takes this path (libfranka
adds the robot's own gravity torque unfiltered on the robot side; at these speeds the
gravity torque changes by far less than the filter could delay).
"""

from __future__ import annotations

from vaicam.jit import law, slots

#: Parameters: on (1) or off (0), the low-pass gain (1: off), the delay (0 or 1 period),
#: lost periods in a row that abort.
FCI_P = slots("FCI_P", "on gain delay abort_n")
#: State: the command the robot holds (its ``tau_J_d``), the one in flight, the lost
#: periods in a row, initialised (1 after the first period), the lost periods so far.
FCI_S = slots("FCI_S", "held:7 pend:7 run init lost")


@law
def fci_command(p, s, tau, ctrl, lost):
    """This period's applied torque into ``ctrl`` (7,) from the controller's ``tau`` (7,);
    ``lost`` (1.0 / 0.0): this period's command does not reach the robot. Returns 1 when
    the lost periods in a row reach the abort count (the robot stops), else 0. The first
    call starts from ``ctrl`` as it is (the torque holding the arm at rest)."""
    held = s[FCI_S.held:FCI_S.held + 7]
    pend = s[FCI_S.pend:FCI_S.pend + 7]
    if s[FCI_S.init] == 0.0:
        for i in range(7):
            held[i] = ctrl[i]
            pend[i] = ctrl[i]
        s[FCI_S.init] = 1.0
    g = p[FCI_P.gain]
    delayed = p[FCI_P.delay] != 0.0
    if delayed:
        if lost != 0.0:       # last period's command never arrived: the robot keeps its own
            s[FCI_S.run] += 1.0
            s[FCI_S.lost] += 1.0
        else:
            s[FCI_S.run] = 0.0
            for i in range(7):
                held[i] = pend[i]
    for i in range(7):        # libfranka's filter on the client, against the robot's last
        pend[i] = tau[i] if g >= 1.0 else g * tau[i] + (1.0 - g) * held[i]
    if not delayed:
        if lost != 0.0:
            s[FCI_S.run] += 1.0
            s[FCI_S.lost] += 1.0
        else:
            s[FCI_S.run] = 0.0
            for i in range(7):
                held[i] = pend[i]
    for i in range(7):
        ctrl[i] = held[i]
    return 1 if s[FCI_S.run] >= p[FCI_P.abort_n] else 0
