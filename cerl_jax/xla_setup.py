"""What XLA is told before a run compiles: the folder of compiled programs and the XLA_FLAGS switches."""
import os
import pathlib
import warnings

import jax
from jax.experimental.compilation_cache import compilation_cache as jax_cache

from cerl_jax.flags import CONCURRENT_KERNELS, DEFAULT_COMPILATION_CACHE, DETERMINISTIC_OPS, LOOP_GRAPHS, UsageError


def use_compilation_cache(folder: str | None):
    """Keeps compiled programs in `folder` (None: $CERL_JAX_COMPILATION_CACHE or the default; "off": none).
    A folder that cannot be written is a UsageError where it was named, and no cache (with a warning) by default."""
    from_env = None if folder else os.environ.get("CERL_JAX_COMPILATION_CACHE")
    named = folder or from_env
    folder = named or DEFAULT_COMPILATION_CACHE
    path = None if folder == "off" else str(pathlib.Path(folder).expanduser())
    if path is not None:
        try:
            pathlib.Path(path).mkdir(parents=True, exist_ok=True)
            if not os.access(path, os.W_OK | os.X_OK):
                raise PermissionError(f"no permission to write in {path}")
        except OSError as error:
            if named:
                source = f"$CERL_JAX_COMPILATION_CACHE={named}" if from_env else f"--compilation_cache {named}"
                raise UsageError(f"{source}: cannot keep compiled programs there ({error}); "
                                 "name a folder that can be written, or off") from None
            warnings.warn(f"compiled programs are not kept: the default folder {path} cannot be written ({error})")
            path = None
    if jax.config.jax_compilation_cache_dir != path:
        jax_cache.set_cache_dir(path)
        jax_cache.reset_cache()  # takes effect even after earlier compilations in this process
    return path


def add_xla_flag(flag: str, switch: str, required: bool = True) -> bool:
    """Adds `flag` (--NAME=VALUE) to XLA_FLAGS, which JAX reads when it starts; returns whether it is in effect.

    Where XLA_FLAGS sets NAME otherwise or JAX has already started, `required` makes that a UsageError naming
    `switch`; else XLA_FLAGS is left as it is."""
    name = flag.partition("=")[0]
    flags = os.environ.get("XLA_FLAGS", "")
    given = [f if "=" in f else f"{f}=true" for f in flags.split() if f.partition("=")[0] == name]
    if given:
        if given[-1] == flag:
            return True
        if required:
            raise UsageError(f"{switch} conflicts with XLA_FLAGS={flags!r}, which sets {given[-1]}")
        return False
    from jax._src import xla_bridge  # no public way to ask whether JAX has started; without it, no check
    if getattr(xla_bridge, "backends_are_initialized", lambda: False)():
        if required:
            raise UsageError(f"{switch} must be given before JAX has started (this process already used a device); "
                             f"set XLA_FLAGS='{flag}' before starting Python instead")
        return False
    os.environ["XLA_FLAGS"] = f"{flags} {flag}".strip()
    return True


def use_xla_switches(args):
    """Puts --concurrent_kernels (on unless false), --loop_graphs (the script's default unless given; both
    required only where given) and --deterministic_ops into XLA_FLAGS before JAX starts."""
    if args.concurrent_kernels is not False:
        add_xla_flag(CONCURRENT_KERNELS, "--concurrent_kernels true", required=args.concurrent_kernels is True)
    if args.loop_graphs or (args.loop_graphs is None and getattr(args, "default_loop_graphs", False)):
        add_xla_flag(LOOP_GRAPHS, "--loop_graphs true", required=args.loop_graphs is True)
    if args.deterministic_ops:
        add_xla_flag(DETERMINISTIC_OPS, "--deterministic_ops true")
