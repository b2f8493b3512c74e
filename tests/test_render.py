"""Pictures: the render CLI writes a GIF with the disabled joint drawn red (headless, EGL)."""

import os
import subprocess
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _red_pixels(img) -> int:
    a = np.asarray(img.convert("RGB")).astype(int)
    return int(((a[..., 0] > a[..., 1] + 60) & (a[..., 0] > a[..., 2] + 60)).sum())


def test_render_cli_writes_gif_with_highlight(tmp_path):
    from PIL import Image

    out = tmp_path / "hc_c.gif"
    env = dict(os.environ, PYTHONPATH=ROOT, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    r = subprocess.run([sys.executable, "-m", "gralb_jax.render", "--env", "hc_disabled", "--task", "c", "--steps", "30",
                        "--out", str(out)], capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    im = Image.open(out)
    assert im.n_frames == 16  # every second of 31 states
    reds = []
    for i in range(im.n_frames):
        im.seek(i)
        reds.append(_red_pixels(im))
    assert min(reds) > 50, reds  # (c) always has one disabled joint, drawn red
    r = subprocess.run([sys.executable, "-m", "gralb_jax.render", "--env", "hc_disabled", "--task", "z"],
                       capture_output=True, text=True, cwd=ROOT, env=env, timeout=600)
    assert r.returncode == 2 and "unknown test task 'z'" in r.stderr and "Traceback" not in r.stderr
