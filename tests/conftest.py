"""Test settings: the suite is dominated by compiling tiny programs, so XLA's CPU backend optimises less."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("CERL_JAX_COMPILATION_CACHE", "off")  # tests leave no compiled programs behind
_FAST_COMPILE = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
# Four CPU devices, so that spreading sweeps over devices is tested as on a machine with several GPUs.
_DEVICES = "--xla_force_host_platform_device_count=4"
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_FAST_COMPILE} {_DEVICES}".strip()
