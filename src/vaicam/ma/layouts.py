"""State layouts of the model approximator (eq. ma_state) and the predictor contract.

The MA maps ``(s_k, z_cmd_k)`` to ``delta_s = s_{k+1} - s_k`` (eqs. delta_s,
MA_transition_function). ``z_cmd_k`` is the z setpoint actually commanded at step
k (``x_f`` during DFC-only data collection, ``x_f + r`` under ORACLE/VAICAM).

- SMA (ORACLE, static data):  s = (z, zdot, f_z)
- DMA (VAICAM, moving data):  s = (z, zdot, v, f_z),  v = sqrt(xdot^2 + ydot^2)
- DMA-P (the paper's future work iv, surfaces that change along the path):
  s = (z, zdot, v, y, f_z), y = the tip's position along the path (world y, the
  test line's direction; episode column ``y_m``). ``y`` is an input only: its
  one-step change is learned like the other state entries.

Markov variants (issue 13, beside the paper's layouts): the next force is
``K (z_s - z_cmd(k)) + d(k)`` with a term ``d(k)`` that needs the previous
command, so ``(s, z_cmd)`` is not a Markov input in this plant; and after
z-scoring the absolute setpoint and its increment are near-collinear, so the
increment must be an explicit input. These layouts take it (and, with ``_hist``,
a one-step history) as inputs:

- ``dma_inc``:  s = (z, zdot, v, f_z),                     action dz_cmd
- ``dma_hist``: s = (z, zdot, v, dz_cmd_prev, df_prev, f_z), action dz_cmd
- ``dma_hist_noz``: ``dma_hist`` without the absolute height z
- ``sma_hist``: s = (z, zdot, dz_cmd_prev, df_prev, f_z),    action dz_cmd

with ``dz_cmd(k) = z_cmd(k) - z_cmd(k-1)`` (the increment of the command actually
applied), ``dz_cmd_prev(k) = dz_cmd(k-1)`` and ``df_prev(k) = f_z(k) - f_z(k-1)``
(the measured force). These are *derived* columns (:data:`DERIVED_COLUMNS`): the
transitions compute them from consecutive rows of one episode
(:mod:`vaicam.ma.transitions`), the controller from its own previous command and
reading (:class:`~vaicam.control.force_controller.ForceTrackingController`). The
history entries are state entries: their one-step change is a target like the
others (``dz_cmd_prev(k+1) - dz_cmd_prev(k) = dz_cmd(k) - dz_cmd(k-1)``, known;
``df_prev(k+1) - df_prev(k)``), so the checkpoint, ONNX and supervisor formats
keep their shapes ``n_state + 1 -> n_state``.

Candidates: a predictor of an increment layout is still called with *absolute*
candidate setpoints; it forms ``dz = z_cmd - reference_m`` itself, where
``reference_m`` is the command applied at k-1, set by the controller every period
(:attr:`StateLayout.increment`).

Column names refer to the episode schema (``vaicam.data.episodes``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from vaicam.errors import CheckpointError


@dataclass(frozen=True)
class StateLayout:
    name: str
    state_columns: tuple[str, ...]
    action_column: str = "z_cmd_m"
    #: Data protocols a model of this layout is meant to be trained on (``vaicam train``
    #: refuses others unless told to): SMA on static data, DMA on moving data. The first
    #: is the one the study collects for it.
    training_protocols: tuple[str, ...] = ()
    #: The data variant a study trains this layout on whatever its own (None: the
    #: study's; the Markov layouts of issue 13: ``mixed``).
    data_variant: str | None = None

    @property
    def protocol(self) -> str:
        """The data protocol a study collects for this layout."""
        return self.training_protocols[0]

    @property
    def n_state(self) -> int:
        return len(self.state_columns)

    @property
    def force_index(self) -> int:
        """Index of f_z in the state (always the last entry)."""
        return self.state_columns.index("f_z_n")

    @property
    def increment(self) -> bool:
        """The action input is the command increment ``dz_cmd`` (not the absolute z_cmd)."""
        return self.action_column == "dz_cmd_m"

    @property
    def lag(self) -> int:
        """Rows before k a transition at k needs (0: none; 1: dz_cmd; 2: the history)."""
        cols = (*self.state_columns, self.action_column)
        return max((DERIVED_COLUMNS[c][1] for c in cols if c in DERIVED_COLUMNS), default=0)

    @property
    def source_columns(self) -> tuple[str, ...]:
        """The episode columns the layout's inputs are built from (each once)."""
        cols = []
        for c in (*self.state_columns, self.action_column):
            cols.append(DERIVED_COLUMNS[c][0] if c in DERIVED_COLUMNS else c)
        return tuple(dict.fromkeys(cols))


#: Derived columns: name -> (episode column, rows of history it needs). At row k:
#: ``dz_cmd_m = z_cmd(k) - z_cmd(k-1)``, ``dz_cmd_prev_m = z_cmd(k-1) - z_cmd(k-2)``,
#: ``df_prev_n = f_z(k) - f_z(k-1)``.
DERIVED_COLUMNS: dict[str, tuple[str, int]] = {
    "dz_cmd_m": ("z_cmd_m", 1), "dz_cmd_prev_m": ("z_cmd_m", 2), "df_prev_n": ("f_z_n", 1)}


def derived_column(name: str, source: np.ndarray) -> np.ndarray:
    """A derived column over one episode (float64); rows without enough history are NaN.

    ``source`` is the episode column of :data:`DERIVED_COLUMNS` ``[name][0]``, in row
    order of *one* episode: no value is ever taken across an episode boundary.
    """
    x = np.asarray(source, dtype=np.float64)
    out = np.full(x.shape, np.nan)
    if name in ("dz_cmd_m", "df_prev_n"):
        out[1:] = x[1:] - x[:-1]
    elif name == "dz_cmd_prev_m":
        out[2:] = x[1:-1] - x[:-2]
    else:
        raise KeyError(name)
    return out


SMA = StateLayout("sma", ("z_m", "zdot_mps", "f_z_n"), training_protocols=("sma",))
DMA = StateLayout("dma", ("z_m", "zdot_mps", "v_tan_mps", "f_z_n"),
                  training_protocols=("dma", "dma_surf", "dma_suite"))
DMAP = StateLayout("dmap", ("z_m", "zdot_mps", "v_tan_mps", "y_m", "f_z_n"),
                   training_protocols=("dma_surf", "dma"))
# Markov variants (issue 13): the command increment and a one-step history as inputs.
DMA_INC = StateLayout("dma_inc", ("z_m", "zdot_mps", "v_tan_mps", "f_z_n"), "dz_cmd_m",
                      training_protocols=("dma", "dma_surf"), data_variant="mixed")
DMA_HIST = StateLayout("dma_hist", ("z_m", "zdot_mps", "v_tan_mps", "dz_cmd_prev_m",
                                    "df_prev_n", "f_z_n"), "dz_cmd_m",
                       training_protocols=("dma", "dma_surf", "dma_suite"),
                       data_variant="mixed")
DMA_HIST_NOZ = StateLayout("dma_hist_noz", ("zdot_mps", "v_tan_mps", "dz_cmd_prev_m",
                                            "df_prev_n", "f_z_n"), "dz_cmd_m",
                           training_protocols=("dma", "dma_surf"), data_variant="mixed")
SMA_HIST = StateLayout("sma_hist", ("z_m", "zdot_mps", "dz_cmd_prev_m", "df_prev_n", "f_z_n"),
                       "dz_cmd_m", training_protocols=("sma",), data_variant="mixed")
LAYOUTS: dict[str, StateLayout] = {lay.name: lay for lay in (
    SMA, DMA, DMAP, DMA_INC, DMA_HIST, DMA_HIST_NOZ, SMA_HIST)}
#: The layouts of the paper (and DMA-P) and the Markov variants of issue 13.
MARKOV_LAYOUTS = ("dma_inc", "dma_hist", "dma_hist_noz", "sma_hist")

def get_layout(name: str) -> StateLayout:
    try:
        return LAYOUTS[name]
    except KeyError:
        raise CheckpointError(
            f"unknown state layout {name!r}; valid layouts: {', '.join(LAYOUTS)}") from None


class ForcePredictor(Protocol):
    """What the residual optimizer needs from a model (the ensemble or an analytic stand-in)."""

    layout: StateLayout

    def predict_force(self, state: np.ndarray, z_cmd: np.ndarray,
                      out_mean: np.ndarray, out_spread: np.ndarray) -> None:
        """Predict the next-step normal force for every candidate setpoint.

        Args:
            state: (n_state,) current state in ``layout.state_columns`` order (SI units).
            z_cmd: (K,) candidate z setpoints [m].
            out_mean: (>=K,) receives f_hat = f_z + mean over members of delta f_z [N].
            out_spread: (>=K,) receives the members' standard deviation of f_hat [N].

        An increment layout (``layout.increment``) also reads the attribute
        ``reference_m``: the command applied in the previous period [m]; the model's
        action input is ``z_cmd - reference_m``.

        Hot path: implementations must not allocate per call (preallocate for a max K).
        """
        ...
