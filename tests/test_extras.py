"""Optional extras: a missing one is a one-line MissingExtraError naming the install command."""

import subprocess
import sys

import pytest

from vaicam.errors import MissingExtraError
from vaicam.extras import require


def test_require_names_the_extra():
    with pytest.raises(MissingExtraError) as exc:
        require("vaicam_no_such_module", "onnx", "ONNX export")
    msg = str(exc.value)
    assert msg.startswith("ONNX export needs the 'onnx' extra")
    assert "pip install 'vaicam[onnx]'" in msg and "\n" not in msg


def test_package_import_is_light():
    code = ("import sys, vaicam.ecosystem\n"
            "print(sorted(m for m in ('mujoco', 'torch', 'onnxruntime', 'imageio', 'mcap')"
            " if m in sys.modules))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "[]"


@pytest.mark.parametrize("blocked, stmt, extra", [
    ("gymnasium", "import vaicam.ecosystem.gym_env", "gym"),
    ("imageio", "from vaicam.ecosystem.render import render_episode as f; f('x', 'y.mp4')",
     "video"),
    ("mcap_ros2", "from vaicam.ecosystem.mcap_trace import export_trace as f; f('x', 'y')",
     "mcap"),
    ("onnxruntime", "from vaicam.ecosystem.onnx_export import onnx_latency_us as f; f('x')",
     "onnx"),
])
def test_missing_extra_message(blocked, stmt, extra):
    code = (f"import sys\nsys.modules[{blocked!r}] = None\n"
            "from vaicam.errors import MissingExtraError\n"
            f"try:\n    {stmt}\nexcept MissingExtraError as e:\n    print(e)\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    assert f"pip install 'vaicam[{extra}]'" in res.stdout
    assert len(res.stdout.strip().splitlines()) == 1


def test_doc_schema_table_matches_the_episode_schema():
    from pathlib import Path

    from vaicam.data.episodes import EPISODE_COLUMNS

    doc = (Path(__file__).resolve().parents[1] / "docs" / "use_with_your_robot.md").read_text()
    rows = [ln for ln in doc.splitlines() if ln.startswith("| `")]
    table = {}
    for ln in rows:
        cells = [c.strip() for c in ln.strip("|").split("|")]
        if len(cells) == 4:
            table.setdefault(cells[0].strip("`"), cells[1:])
    for name, spec in EPISODE_COLUMNS.items():
        assert table.get(name) == [str(spec.dtype), spec.unit or "-", spec.description], name
    assert list(table)[:len(EPISODE_COLUMNS)] == list(EPISODE_COLUMNS)
