"""The exported .rrd seen in the real rerun viewer: render a screenshot under Xvfb and check it.

The viewer (``rerun --screenshot-to``) opens the file with its saved blueprint; the test checks
that the picture is not blank and that every panel of the blueprint read back from the file is
where the blueprint puts it and shows what it should (pixel statistics per panel region: the
signal traces' rail colours, the spectrogram's viridis colours, the WIM bars' colours, text).
Slow (the software renderer takes 10 s to minutes): ``pytest --runslow``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from railrec.viewer import export
from tests.test_viewer import HORIZONTAL, RERUN, VERTICAL, analyzed_passage, bp_tree

pytestmark = pytest.mark.slow

W, H = 1600, 1000  # logical window size


def _start_xvfb(tmp: Path) -> tuple[subprocess.Popen, str]:
    """Xvfb on a free display number (no lock file, no socket); returns the process and ``:N``."""
    exe = shutil.which("Xvfb")
    if exe is None:
        pytest.skip("Xvfb is not installed (apt-get install -y xvfb mesa-vulkan-drivers)")
    log = tmp / "xvfb.log"
    start = 100 + os.getpid() % 500
    for n in range(start, start + 40):
        if os.path.exists(f"/tmp/.X{n}-lock") or os.path.exists(f"/tmp/.X11-unix/X{n}"):
            continue
        with open(log, "ab") as err:
            proc = subprocess.Popen([exe, f":{n}", "-screen", "0", "1920x1200x24", "-nolisten",
                                     "tcp"], stdout=subprocess.DEVNULL, stderr=err)
        t_end = time.monotonic() + 30
        while time.monotonic() < t_end and proc.poll() is None:
            if os.path.exists(f"/tmp/.X11-unix/X{n}"):
                time.sleep(0.5)
                return proc, f":{n}"
            time.sleep(0.1)
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    pytest.skip("Xvfb did not start: " + log.read_text(errors="replace")[-300:])


def _render(rrd: Path, png: Path, display: str, tmp: Path) -> np.ndarray:
    if not os.path.exists(RERUN):
        pytest.skip(f"the rerun viewer binary is missing ({RERUN})")
    env = dict(os.environ, DISPLAY=display, RERUN_ANALYTICS="0")
    for var in ("XDG_CONFIG_HOME", "XDG_DATA_HOME", "XDG_CACHE_HOME", "XDG_RUNTIME_DIR"):
        d = tmp / var.lower()
        d.mkdir(mode=0o700, exist_ok=True)
        env[var] = str(d)
    # a viewer of its own (never stream into a viewer already running), on 127.0.0.1 only
    res = subprocess.run([RERUN, "--port", "auto", "--bind", "127.0.0.1", "--screenshot-to",
                          str(png), "--window-size", f"{W}x{H}", str(rrd)], env=env,
                         capture_output=True, text=True, timeout=900)
    assert res.returncode == 0 and png.is_file(), res.stderr[-2000:]
    from PIL import Image

    return np.asarray(Image.open(png).convert("RGB"), dtype=np.int16)


def _regions(reader) -> dict[str, tuple[float, float, float, float]]:
    """Panel regions (x0, y0, x1, y1) as fractions of the viewport, from the blueprint read
    back: passage = Vertical[signals, analysis = Horizontal[FDA, WIM, results]]."""
    containers, _ = bp_tree(reader)
    shares = {}
    for b in reader.blueprints():
        for c in reader.stream(store=b).to_chunks():
            rb = c.to_record_batch()
            for col in ("ContainerBlueprint:row_shares", "ContainerBlueprint:col_shares"):
                if col in rb.schema.names:
                    shares[c.entity_path.lstrip("/")] = rb.column(col).to_pylist()[-1]
    passage = next(e for e, c in containers.items() if c["kind"] == VERTICAL and
                   [containers.get(x, {}).get("name") for x in c["contents"]] ==
                   ["signals", "analysis"])
    rows = np.asarray(shares.get(passage, [1, 1]), dtype=float)
    y = np.concatenate([[0], np.cumsum(rows) / rows.sum()])
    sig_e, ana_e = containers[passage]["contents"]
    ana = containers[ana_e]
    assert ana["kind"] == HORIZONTAL
    cols = np.asarray(shares.get(ana_e, [1] * len(ana["contents"])), dtype=float)
    x = np.concatenate([[0], np.cumsum(cols) / cols.sum()])
    out = {"signals": (0.0, y[0], 1.0, y[1])}
    for i, e in enumerate(ana["contents"]):
        out[containers[e]["name"]] = (x[i], y[1], x[i + 1], y[2])
    return out


def _crop(img: np.ndarray, box, viewport) -> np.ndarray:
    """Pixels of a region, shrunk by 8 % on every side (titles, borders, splitters)."""
    vx0, vy0, vx1, vy1 = viewport
    x0, y0, x1, y1 = box
    mx, my = 0.08 * (x1 - x0), 0.08 * (y1 - y0)
    px = lambda f: int(round(vx0 + f * (vx1 - vx0)))  # noqa: E731
    py = lambda f: int(round(vy0 + f * (vy1 - vy0)))  # noqa: E731
    return img[py(y0 + my):py(y1 - my), px(x0 + mx):px(x1 - mx)]


def _hue_share(px: np.ndarray, hue: str) -> float:
    """Fraction of pixels of a colour family (the viewer shades bars and lines, so exact
    colours vary): the left rail's blue, the right rail's orange, the truth's green."""
    r, g, b = (px.reshape(-1, 3)[:, i] for i in range(3))
    m = {"blue": (b > 100) & (b - r > 60) & (b > g),
         "orange": (r > 120) & (r - b > 90) & (r > g) & (g > b),
         "green": (g > 90) & (g - r > 50) & (g - b > 50)}[hue]
    return float(m.mean())


def _viridis_share(px: np.ndarray, tol: int = 24) -> float:
    """Fraction of pixels close to the spectrogram's colour map (viridis, railrec.viewer)."""
    from railrec.viewer import _VIRIDIS

    flat = px.reshape(-1, 1, 3)
    d = np.abs(flat - _VIRIDIS.astype(np.int16)[None]).max(axis=2).min(axis=1)
    return float((d <= tol).mean())


def _share_near(px: np.ndarray, rgb, tol: int = 40) -> float:
    """Fraction of pixels within ``tol`` (max abs channel difference) of colour ``rgb``."""
    d = np.abs(px.reshape(-1, 3) - np.asarray(rgb, dtype=np.int16)).max(axis=1)
    return float((d <= tol).mean())


def test_screenshot_shows_every_panel_of_the_blueprint(tmp_path: Path):
    from rerun.chunk import RrdReader

    xvfb, display = _start_xvfb(tmp_path)
    try:
        p = analyzed_passage()
        rrd = tmp_path / "one.rrd"
        export([p], rrd, names=["one"])
        img = _render(rrd, tmp_path / "one.png", display, tmp_path)
    finally:
        xvfb.terminate()
        xvfb.wait(timeout=30)
    h, w, _ = img.shape
    assert w >= W and h >= H and w * H == h * W  # the window size (HiDPI: a multiple)
    # not blank: many colours, bright and dark pixels
    flat = img.reshape(-1, 3)
    assert flat.std() > 10 and len(np.unique(flat[::7], axis=0)) > 200
    regions = _regions(RrdReader(rrd))
    assert set(regions) == {"signals", "FDA", "WIM", "results"}
    # the viewport: below the top bar and above the (collapsed) time panel
    s = h / H
    viewport = (0, 32 * s, w, h - 28 * s)
    bg = np.median(flat, axis=0)
    stats = {}
    for name, box in regions.items():
        px = _crop(img, box, viewport)
        stats[name] = {
            "non_bg": float((np.abs(px - bg).max(axis=2) > 30).mean()),
            "blue": _hue_share(px, "blue"), "orange": _hue_share(px, "orange"),
            "green": _hue_share(px, "green"),
            "viridis": _viridis_share(px),
            "light": float((px.min(axis=2) > 180).mean()),
        }
    st = stats
    # signals: the two rails' traces (blue left, orange right) cross the panel
    assert st["signals"]["orange"] > 0.005 and st["signals"]["blue"] > 0.001, st["signals"]
    # FDA: the spectrogram image (viridis) fills a good part of its panel
    assert st["FDA"]["viridis"] > 0.15, st["FDA"]
    # WIM: wheel-load bars, left blue, right orange, truth green
    for c in ("blue", "orange", "green"):
        assert st["WIM"][c] > 0.01, (c, st["WIM"])
    # results: the report text (light glyphs on the dark background)
    assert st["results"]["light"] > 0.002 and st["results"]["non_bg"] > 0.01, st["results"]
    # and the panels differ: the spectrogram colours are not in the results panel
    assert st["results"]["viridis"] < 0.5 * st["FDA"]["viridis"]
