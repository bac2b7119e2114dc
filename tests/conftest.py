"""Test settings: the suite is dominated by compiling tiny programs, so XLA's CPU backend optimises less, and
programs compiled by one test (or worker, or child process) are loaded by the others from a folder the run removes."""
import atexit
import os
import shutil
import subprocess
import sys
import tempfile

# The legacy fusion emitters compile the suite's programs about a quarter faster.
_LEGACY_FUSIONS = "--xla_cpu_use_fusion_emitters=false"


def _xla_accepts(flag: str) -> bool:
    """Whether this jaxlib's XLA knows `flag` (XLA ends the process on a flag it does not know)."""
    probe = [sys.executable, "-c", "import jax; jax.devices()"]
    env = dict(os.environ, XLA_FLAGS=flag, JAX_PLATFORMS="cpu")
    return subprocess.run(probe, env=env, capture_output=True).returncode == 0


os.environ.setdefault("JAX_PLATFORMS", "cpu")
if "CERL_JAX_TEST_SETTINGS" not in os.environ:  # the first process; xdist workers and children inherit them
    os.environ["CERL_JAX_TEST_SETTINGS"] = "set"
    if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
        os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="cerl-jax-tests-xla-")
        atexit.register(shutil.rmtree, os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
    fast_compile = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
    if _xla_accepts(_LEGACY_FUSIONS):
        fast_compile += f" {_LEGACY_FUSIONS}"
    # Four CPU devices, so that spreading sweeps over devices is tested as on a machine with several GPUs.
    devices = "--xla_force_host_platform_device_count=4"
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {fast_compile} {devices}".strip()
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
os.environ.setdefault("CERL_JAX_COMPILATION_CACHE", os.environ["JAX_COMPILATION_CACHE_DIR"])  # runs' default too
