"""One colour, line style, marker and label per controller, for every figure and table.

Every figure of vaicam draws a controller with the style of its row in
:mod:`vaicam.registry` (:data:`BUILTIN`), so DFC (paper) is the same grey line in
Experiment II, Experiment III and the fault campaign. Plug-in controllers get the
colours of :data:`PLUGIN_COLORS`, none of them a built-in's, in the order they are
given (:func:`styles`); past the last one the colours repeat with another line style,
so two controllers never share colour *and* line style in one figure.

Labels: the built-ins' names of the tables (:data:`LABELS`), a plug-in's own
``label`` attribute where it was resolved, else its class name; a mapping stored
with a run's results (``labels`` in control.json / extensions.json) overrides both,
so a report written later from the JSON reads the same.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class Style:
    """How one controller is drawn (matplotlib ``color``, ``linestyle``, ``marker``)."""

    color: str
    linestyle: str = "-"
    marker: str = "o"

    def kw(self, markers: bool = True) -> dict[str, str]:
        """Keyword arguments of ``Axes.plot`` / ``errorbar``."""
        out = {"color": self.color, "linestyle": self.linestyle}
        if markers:
            out["marker"] = self.marker
        return out


#: The built-in controllers (registry rows) and the two model approximators.
BUILTIN: Mapping[str, Style] = {
    "dfc": Style("#7f7f7f", "-", "o"),              # grey
    "dfc_tuned": Style("#2ca02c", "-", "s"),        # green
    "oracle": Style("#ff7f0e", "-", "^"),           # orange
    "vaicam": Style("#1f77b4", "-", "o"),           # blue
    "oracle_safe": Style("#fdae6b", "--", "^"),     # light orange, dashed
    "vaicam_safe": Style("#6baed6", "--", "o"),     # light blue, dashed
    "vaicam_plus": Style("#17becf", "--", "v"),     # cyan
    "vaicam_p": Style("#bcbd22", "--", "<"),        # olive
    "vaicam_m": Style("#8c564b", "-", ">"),         # brown
    "vaicam_m_plus": Style("#c49c94", "--", "v"),   # light brown
    "vaicam_m_tuned": Style("#006d2c", "-.", "s"),  # dark green
    "vaicam_m_plus_tuned": Style("#74c476", "-.", "v"),  # light green
    "dfc_adaptive": Style("#2f4b7c", "-", "D"),     # slate blue
    "vaicam_m_adaptive": Style("#ffbb78", "-", "P"),  # light orange
    "perfect": Style("#000000", ":", "x"),          # black, dotted
    "hybrid": Style("#e377c2", "-.", "d"),          # pink
    "sma": Style("#ff7f0e", "-", "^"),
    "dma": Style("#1f77b4", "-", "o"),
}
#: Plug-in colours, in order: none is a built-in's.
PLUGIN_COLORS = ("#d62728", "#9467bd", "#e6ab02", "#1b9e77", "#e7298a", "#393b79",
                 "#a6761d", "#66a61e")
PLUGIN_MARKERS = ("D", "P", "X", "*", "h", "p", "8", "H")
_REPEAT_STYLES = ("-", "--", "-.", ":")

#: The table names of the built-ins.
LABELS: Mapping[str, str] = {
    "dfc": "DFC (paper)", "dfc_tuned": "DFC tuned", "oracle": "ORACLE", "vaicam": "VAICAM",
    "oracle_safe": "ORACLE (supervised)", "vaicam_safe": "VAICAM (supervised)",
    "vaicam_plus": "VAICAM+", "vaicam_p": "VAICAM-P", "vaicam_m": "VAICAM-M",
    "vaicam_m_plus": "VAICAM-M+", "vaicam_m_tuned": "VAICAM-M tuned",
    "vaicam_m_plus_tuned": "VAICAM-M+ tuned", "dfc_adaptive": "DFC adaptive",
    "vaicam_m_adaptive": "VAICAM-M adaptive", "perfect": "perfect", "hybrid": "hybrid",
    "sma": "SMA", "dma": "DMA",
}


def styles(names: Sequence[str]) -> dict[str, Style]:
    """The style of each of ``names``: a built-in's own, plug-ins in order of appearance."""
    out: dict[str, Style] = {}
    i = 0
    for name in names:
        if name in out:
            continue
        if name in BUILTIN:
            out[name] = BUILTIN[name]
            continue
        color = PLUGIN_COLORS[i % len(PLUGIN_COLORS)]
        ls = _REPEAT_STYLES[(i // len(PLUGIN_COLORS)) % len(_REPEAT_STYLES)]
        out[name] = Style(color, ls, PLUGIN_MARKERS[i % len(PLUGIN_MARKERS)])
        i += 1
    return out


def label_of_controller(name: str, labels: Mapping[str, str] | None = None) -> str:
    """The name of ``name`` in tables and figures (see the module docstring)."""
    if labels and name in labels:
        return labels[name]
    if name in LABELS:
        return LABELS[name]
    from vaicam.registry import label_of

    own = label_of(name)
    if own and own != name:
        return own
    return name.rpartition(":")[2] or name if ":" in name else name


def labels_of(names: Sequence[str], labels: Mapping[str, str] | None = None) -> dict[str, str]:
    """``{name: label}`` of ``names``, made unique (a repeated label gets its name)."""
    out = {n: label_of_controller(n, labels) for n in names}
    seen: dict[str, int] = {}
    for lab in out.values():
        seen[lab] = seen.get(lab, 0) + 1
    return {n: (lab if seen[lab] == 1 or n == lab else f"{lab} ({n})") for n, lab in out.items()}
