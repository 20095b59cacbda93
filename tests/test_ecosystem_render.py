"""Rollout video of a saved episode (offscreen MuJoCo + force plot)."""

import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("imageio", reason="needs the 'video' extra: pip install 'vaicam[video]'")
pytest.importorskip("imageio_ffmpeg",
                    reason="needs the 'video' extra: pip install 'vaicam[video]'")

from helpers import simulate_short_dfc  # noqa: E402

SHORT = ["--speed", "0.2", "--length", "0.1", "--seed", "1", "--no-progress"]


def _fresh_env():
    """Environment of a fresh interpreter that chooses its own OpenGL backend."""
    return {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}


def _vaicam(*args, timeout=240):
    return subprocess.run([sys.executable, "-m", "vaicam.cli", *args],
                          env=_fresh_env(), capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    return simulate_short_dfc(tmp_path_factory.mktemp("render"), SHORT)


def _skip_without_gl(res):
    if res.returncode != 0 and "offscreen rendering" in res.stderr:
        pytest.skip(f"no offscreen OpenGL here: {res.stderr.strip().splitlines()[-1]}")


def test_render_mp4(episode, tmp_path):
    import imageio.v2 as iio

    out = tmp_path / "clip.mp4"
    res = _vaicam("render", "--episode", str(episode), "--out", str(out), "--start", "0.2",
                  "--duration", "1.0", "--width", "320", "--height", "240")
    _skip_without_gl(res)
    assert res.returncode == 0, res.stderr
    assert "rendered" in res.stdout
    reader = iio.get_reader(out)
    meta = reader.get_meta_data()
    frames = [f for f in reader]
    reader.close()
    assert meta["fps"] == 30.0 and meta["codec"] == "h264"
    assert len(frames) == 31  # 1 s at 30 fps, both ends
    assert frames[0].shape == (240, 320 + 480, 3)  # 3D view + force plot
    left, right = frames[15][:, :320], frames[15][:, 320:]
    assert left.std() > 5 and right.std() > 5
    # The cursor moves: the plot halves of the first and last frames differ.
    assert np.abs(frames[0][:, 320:].astype(int) - frames[-1][:, 320:].astype(int)).sum() > 0


def test_render_gif(episode, tmp_path):
    from PIL import Image

    out = tmp_path / "clip.gif"
    res = _vaicam("render", "--episode", str(episode), "--out", str(out), "--gif",
                  "--duration", "0.4", "--quality", "fast")
    _skip_without_gl(res)
    assert res.returncode == 0, res.stderr
    with Image.open(out) as im:
        assert im.n_frames == 7  # 0.4 s at 15 fps
        assert im.size == (320 + 240, 240)  # GIF: half resolution


def test_render_errors(episode, tmp_path):
    res = _vaicam("render", "--episode", str(tmp_path / "missing"), "--out",
                  str(tmp_path / "x.mp4"))
    assert res.returncode == 2 and "no episode at" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1
    res = _vaicam("render", "--episode", str(episode), "--out", str(tmp_path / "x.mp4"),
                  "--start", "50")
    assert res.returncode == 2 and "empty clip" in res.stderr


def test_no_opengl_backend_is_one_clear_line():
    code = ("import vaicam.ecosystem.render as r\n"
            "r._probe = lambda backend: 'libEGL.so.1: cannot open shared object file'\n"
            "from vaicam.errors import VaicamError\n"
            "try:\n"
            "    r.select_gl_backend()\n"
            "except VaicamError as e:\n"
            "    print(e)\n")
    res = subprocess.run([sys.executable, "-c", code], env=_fresh_env(), capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    msg = res.stdout.strip()
    assert len(msg.splitlines()) == 1
    assert "EGL or OSMesa" in msg and "egl:" in msg and "osmesa:" in msg
