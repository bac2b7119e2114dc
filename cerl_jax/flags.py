"""Command-line flags of the experiment scripts: one flag per config field, run settings and presets."""
from __future__ import annotations

import argparse
import dataclasses
import typing

import envs
from cerl_jax import baselines, sweep
from cerl_jax.config import CERLConfig

DEFAULT_SEEDS = (2018, 2019, 2020, 2021, 2022)
DEFAULT_COMPILATION_CACHE = "~/.cache/cerl_jax/xla"
CONCURRENT_KERNELS = "--xla_gpu_command_buffer_scheduling_mode=CONCURRENT"  # what --concurrent_kernels adds
DETERMINISTIC_OPS = "--xla_gpu_deterministic_ops=true"  # what --deterministic_ops adds
LOOP_GRAPHS = "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL"  # what --loop_graphs adds
# Settings that only steer a run: a resumed run may change them (unset, they keep the saved values).
CONTROL_DEFAULTS = dict(generations_per_call=1, checkpoint_every=20, keep_checkpoints=3, devices=1)


class UsageError(ValueError):
    """A bad command line, found before anything compiles."""


@dataclasses.dataclass(frozen=True)
class Preset:
    """A `--name` switch setting config fields and run settings; explicitly given flags still win."""

    name: str
    help: str
    config: dict = dataclasses.field(default_factory=dict)
    run: dict = dataclasses.field(default_factory=dict)


SMALL = Preset(
    "small", "tiny networks, population, buffer and budget that finish on a CPU in about a minute",
    config=dict(hidden_sizes=(32, 32), pop_size=4, gammas=(0.9, 0.99), batch_size=64, buffer_capacity=20_000,
                rollout_size=2, test_episodes=2, max_episode_steps=100),
    run=dict(total_steps=5_000, seeds=(2018,)))


# ---------------------------------------------------------------- flags

def _parse_bool(text: str) -> bool:
    value = text.strip().lower()
    if value in ("true", "1", "yes", "on"):
        return True
    if value in ("false", "0", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def _list_of(element):
    def parse(text: str) -> tuple:
        return tuple(element(v) for v in text.split(",") if v.strip())

    parse.__name__ = f"comma-separated {element.__name__}"
    return parse


def _flag_type(hint):
    if hint is bool:
        return _parse_bool
    if typing.get_origin(hint) is tuple:
        return _list_of(typing.get_args(hint)[0])
    return hint


def _device_count(text: str):
    """`all` (every visible device, counted once the run has joined its other hosts) or an integer."""
    return "all" if text.strip().lower() == "all" else int(text)


def _show(value) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, tuple):
        return ",".join(map(str, value)) or '""'
    return str(value)


def add_config_flags(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """One `--field` flag per CERLConfig field (bools true/false, tuples comma lists); unset flags stay None."""
    hints = typing.get_type_hints(CERLConfig)
    defaults = CERLConfig()
    group = parser.add_argument_group("CERL hyperparameters")
    for field in dataclasses.fields(CERLConfig):
        default = f"default: {_show(getattr(defaults, field.name))}"
        if field.name == "drop_nonfinite_transitions":
            default = "default: true on brax's physics backends, which turn NaN now and then; false on point"
        group.add_argument(f"--{field.name}", type=_flag_type(hints[field.name]), default=None,
                           metavar=field.name.upper(), help=default)
    return parser


def active_presets(args) -> list:
    presets = [p for p in getattr(args, "presets", ()) if getattr(args, p.name, False)]
    return sorted(presets, key=lambda p: p is not SMALL)  # --small first: other presets keep their config


def config_overrides(args) -> dict:
    """Config fields set on the command line: by presets, then by explicit flags."""
    changes = {}
    for preset in active_presets(args):
        changes.update(preset.config)
    for field in dataclasses.fields(CERLConfig):
        if getattr(args, field.name, None) is not None:
            changes[field.name] = getattr(args, field.name)
    return changes


def config_from_args(args, base: CERLConfig | None = None) -> CERLConfig:
    """`base` (default: the paper's values) with the command line's fields; a bad value raises ValueError."""
    return (base or CERLConfig()).replace(**config_overrides(args))


def parser_for(task_name: str, total_steps: int, description: str | None = None, presets=(),
               loop_graphs: bool = False):
    """The command line of an experiment script: config flags, run flags and preset switches; `loop_graphs` is
    the script's default of --loop_graphs."""
    parser = argparse.ArgumentParser(description=description,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    run = parser.add_argument_group("run")
    run.add_argument("--task", choices=envs.TASK_NAMES, help=f"environment (default: {task_name})")
    run.add_argument("--backend", choices=envs.BACKENDS, help="physics backend (default: the task's first)")
    run.add_argument("--algo", choices=baselines.ALGORITHMS,
                     help="cerl, or a baseline: erl (one learner), td3 (no population), ea (no learners) "
                          "(default: cerl)")
    run.add_argument("--baseline_gamma", type=float, help="discount of the erl and td3 learner (default: 0.99)")
    run.add_argument("--td3_episodes", type=int, metavar="N",
                     help="td3 baseline: noisy episodes stepped together per generation, each step then one update "
                          "(default: 1, the paper's TD3; more cut the sequential env steps N-fold)")
    run.add_argument("--seeds", type=_list_of(int), metavar="S1,S2,...",
                     help=f"one sweep member per seed (default: {_show(DEFAULT_SEEDS)})")
    run.add_argument("--sweep", action="append", metavar="NAME=V1,V2,...",
                     help=f"repeatable; sweepable: {', '.join(sweep.SWEEPABLE)}; gammas as g1:g2:...,g1:g2:...")
    run.add_argument("--total_steps", type=int, help=f"env-step budget of every member (default: {total_steps})")
    run.add_argument("--run_dir", help="run folder (default: runs/<task>-<algo>-<timestamp>)")
    run.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR from its latest checkpoint")
    run.add_argument("--generations_per_call", type=int,
                     help=f"generations per compiled call (default: {CONTROL_DEFAULTS['generations_per_call']})")
    run.add_argument("--checkpoint_every", type=int,
                     help=f"generations between checkpoints (default: {CONTROL_DEFAULTS['checkpoint_every']})")
    run.add_argument("--keep_checkpoints", type=int,
                     help=f"checkpoints kept (default: {CONTROL_DEFAULTS['keep_checkpoints']})")
    run.add_argument("--devices", type=_device_count, metavar="N|all",
                     help="devices the sweep members are spread over (default: 1; all: every visible device)")
    hosts = parser.add_argument_group("several hosts (jax.distributed): start the same command on each")
    hosts.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0, which writes the run folder")
    hosts.add_argument("--num_processes", type=int, help="processes in the run, one per host")
    hosts.add_argument("--process_id", type=int, help="this process's index, 0 to num_processes - 1")
    run.add_argument("--compilation_cache", metavar="DIR|off",
                     help="folder that keeps compiled programs across runs, so a resumed or repeated run loads "
                          "them instead of compiling (default: $CERL_JAX_COMPILATION_CACHE or "
                          f"{DEFAULT_COMPILATION_CACHE})")
    run.add_argument("--concurrent_kernels", type=_parse_bool, metavar="true|false",
                     help="true: the CUDA graphs XLA records run kernels that do not depend on each other at once "
                          f"(adds {CONCURRENT_KERNELS} to XLA_FLAGS; GPU only); false: one after another. Default: "
                          "true, unless XLA_FLAGS sets another scheduling mode or JAX has already started")
    run.add_argument("--loop_graphs", type=_parse_bool, metavar="true|false",
                     help="true: XLA records while loops and conditionals into its CUDA graphs too, so that a loop's "
                          f"test of whether to go on stays on the GPU (adds {LOOP_GRAPHS} to XLA_FLAGS; GPU only): "
                          "MJX's solver loops several times an env step on Hopper, Walker2d and HalfCheetah. "
                          f"Default: {_show(loop_graphs)} in this script, unless XLA_FLAGS sets command buffers "
                          "otherwise or JAX has already started")
    run.add_argument("--deterministic_ops", type=_parse_bool, default=False, metavar="true|false",
                     help="true: a GPU run repeats bit for bit, at about a third fewer env steps/s (adds "
                          f"{DETERMINISTIC_OPS} to XLA_FLAGS); default false: XLA's faster GPU scatters and "
                          "reductions, whose float sums may come out in another order each run")
    run.add_argument("--stop_after", type=float, metavar="MINUTES",
                     help="checkpoint and stop once this much wall-clock has passed (for jobs with a time "
                          "limit), as Ctrl-C and SIGTERM do; --resume continues (default: run to the budget)")
    presets = (SMALL, *presets)
    for preset in presets:
        run.add_argument(f"--{preset.name}", action="store_true", help=preset.help)
    parser.set_defaults(presets=presets, default_task=task_name, default_total_steps=total_steps,
                        default_loop_graphs=loop_graphs)
    return add_config_flags(parser)


def parse_sweep(specs) -> dict:
    """`NAME=v1,v2` specs as {name: values}; gammas values are tuples written g1:g2:..."""
    sweeps = {}
    for spec in specs or ():
        name, sep, values = spec.partition("=")
        if not sep or not values:
            raise UsageError(f"--sweep {spec!r}: expected NAME=V1,V2,...")
        if name in sweeps:
            raise UsageError(f"--sweep {name} is given twice")
        try:
            sweeps[name] = [tuple(float(g) for g in v.split(":")) if name == "gammas" else float(v)
                            for v in values.split(",")]
        except ValueError:
            raise UsageError(f"--sweep {spec!r}: values must be numbers (gammas as g1:g2:...)") from None
    return sweeps

