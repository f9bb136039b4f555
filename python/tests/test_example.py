"""The README's example runs (a short version: 2 seeds of the tiny scenario)."""

import subprocess
import sys

from conftest import REPO


def test_compare_modes_runs_and_reports_each_mode(tiny, tmp_path):
    png = tmp_path / "iou.png"
    r = subprocess.run(
        [sys.executable, str(REPO / "python/examples/compare_modes.py"), "--scenario", str(tiny), "--seeds", "2", "--threads", "2", "--png", str(png)],
        capture_output=True, text=True, cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    for mode in ["feedforward", "feedback"]:
        line = next(l for l in lines if l.startswith(mode))
        assert "over 2 seeds" in line and "IoU 0." in line, line
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        assert "(matplotlib not installed: no plot)" in r.stdout
    else:
        assert png.is_file() and f"wrote {png}" in r.stdout
