"""silica_protocol.jit: which path runs is decided by importing numba, once, when first asked."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _run(code: str, tmp_path: Path) -> str:
    """``code`` in a fresh interpreter whose first ``numba`` on the path is one that refuses to import, as a
    numba built for another numpy does (an ImportError from its version check)."""
    fake = tmp_path / "numba"
    fake.mkdir()
    (fake / "__init__.py").write_text('raise ImportError("Numba needs NumPy 2.0 or less")\n')
    env_path = f"{tmp_path}:{ROOT}"
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=120,
                         env={"PYTHONPATH": env_path, "PATH": "/usr/bin:/bin"}, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


def test_an_installed_numba_that_does_not_import_counts_as_none(tmp_path):
    """Every compiled path then gives numpy's (or libpng's) answer instead of an ImportError."""
    out = _run("""
        import sys
        import numpy as np
        import silica_protocol.wire, silica_protocol.maths.geometry
        from silica_protocol import jit
        assert "numba" not in sys.modules  # importing the package imports no numba
        assert jit.AVAILABLE is False
        from silica_protocol.maths.resize import enlarge
        from silica_protocol.maths.units import UnitDepth
        from silica_protocol.maths import geometry as g
        from silica_protocol.wire import codecs, png_grey
        assert not png_grey.available()
        units = (np.arange(4800, dtype=np.uint16).reshape(60, 80) % 700 * 5 + 400)
        png = codecs.encode_units_png16(units)
        assert (codecs.decode_units_png16(png) == units).all()  # libpng's path
        sensor = UnitDepth(units, 1000.0)
        pred = (1.0 / (units / 1000.0)).astype(np.float32)
        gd = g.recover_glass_depth(pred, np.zeros(units.shape, bool), sensor)
        assert gd.alignment.ok and abs(gd.alignment.scale - 1) < 1e-6
        assert enlarge(np.ones((2, 3), np.float32), (4, 6)).shape == (4, 6)
        print("ok")
    """, tmp_path)
    assert out.strip() == "ok"
