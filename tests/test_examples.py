"""The README's example of using the pieces in one's own JAX code runs as shown."""
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_own_jax_code_example_runs():
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, str(ROOT / "examples" / "own_jax_code.py")], env=env, cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "buffer size 400" in out.stdout  # 100 of the 500 rows were masked out
    assert "elites keep their fitness [9. 8.]" in out.stdout
