"""Experiment runner: command-line flags, run folders, metrics, TensorBoard, checkpoints and resume."""
from __future__ import annotations

import argparse
import csv
import dataclasses
import datetime
import functools
import hashlib
import importlib.metadata
import json
import os
import pathlib
import shutil
import sys
import time
import typing

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import tensorboardX
import tqdm
from jax.experimental.compilation_cache import compilation_cache as jax_cache

import envs
from cerl_jax import __version__, baselines, cerl, distribute, sweep
from cerl_jax.config import CERLConfig

DEFAULT_SEEDS = (2018, 2019, 2020, 2021, 2022)
# Settings that define a run: a resumed run must keep them.
IDENTITY = ("task", "backend", "algo", "baseline_gamma", "seeds", "sweep")
DEFAULT_COMPILATION_CACHE = "~/.cache/cerl_jax/xla"
# Settings that only steer a run: a resumed run may change them (unset, they keep the saved values).
CONTROL_DEFAULTS = dict(generations_per_call=1, checkpoint_every=20, keep_checkpoints=3, devices=1)


class UsageError(ValueError):
    """A bad command line, found before anything compiles."""


class CheckpointError(RuntimeError):
    """No checkpoint of the run folder to resume can be restored."""


class NonFiniteError(RuntimeError):
    """A generation produced NaN or inf; the run stops and keeps its last good checkpoint."""


def check_finite(metrics, members: list, last_checkpoint):
    """Raises NonFiniteError naming what went non-finite, in which generation and member."""
    flags = np.asarray(metrics.nonfinite)  # (generations, members, sources)
    if not flags.any():
        return
    g, m = (int(i) for i in np.argwhere(flags.any(axis=-1))[0])
    sources = [name for name, bad in zip(cerl.NONFINITE_SOURCES, flags[g, m]) if bad]
    raise NonFiniteError(
        f"non-finite values in {', '.join(sources)} at generation {int(metrics.generation[g, m])} of member {m} "
        f"(seed {members[m]['seed']}); the last good checkpoint is generation {last_checkpoint}. "
        "If MJX produced them, --drop_nonfinite_transitions true leaves such transitions out instead.")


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
            default = "default: true on the mjx backend, whose physics turns NaN now and then; false elsewhere"
        group.add_argument(f"--{field.name}", type=_flag_type(hints[field.name]), default=None,
                           metavar=field.name.upper(), help=default)
    return parser


def _active_presets(args) -> list:
    presets = [p for p in getattr(args, "presets", ()) if getattr(args, p.name, False)]
    return sorted(presets, key=lambda p: p is not SMALL)  # --small first: other presets keep their config


def config_overrides(args) -> dict:
    """Config fields set on the command line: by presets, then by explicit flags."""
    changes = {}
    for preset in _active_presets(args):
        changes.update(preset.config)
    for field in dataclasses.fields(CERLConfig):
        if getattr(args, field.name, None) is not None:
            changes[field.name] = getattr(args, field.name)
    return changes


def config_from_args(args, base: CERLConfig | None = None) -> CERLConfig:
    """`base` (default: the paper's values) with the command line's fields; a bad value raises ValueError."""
    return (base or CERLConfig()).replace(**config_overrides(args))


def parser_for(task_name: str, total_steps: int, description: str | None = None, presets=()):
    """The command line of an experiment script: config flags, run flags and preset switches."""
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
    run.add_argument("--stop_after", type=float, metavar="MINUTES",
                     help="checkpoint and stop once this much wall-clock has passed (for jobs with a time "
                          "limit); --resume continues (default: run to the budget)")
    presets = (SMALL, *presets)
    for preset in presets:
        run.add_argument(f"--{preset.name}", action="store_true", help=preset.help)
    parser.set_defaults(presets=presets, default_task=task_name, default_total_steps=total_steps)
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


# ---------------------------------------------------------------- plan

def _jsonable(value):
    return json.loads(json.dumps(value))


@dataclasses.dataclass(frozen=True)
class Plan:
    """A checked run: what `execute` carries out."""

    config: CERLConfig
    task: str
    backend: str
    algo: str
    baseline_gamma: float | None
    td3_episodes: int
    seeds: tuple
    sweep: dict
    members: list
    total_steps: int
    generations_per_call: int
    checkpoint_every: int
    keep_checkpoints: int
    devices: int
    run_dir: pathlib.Path
    resume: bool
    stop_after_s: float | None = None  # wall-clock after which the run checkpoints and stops early
    code: tuple = ()  # code_record() of each distinct code version that ran the run, oldest first

    def record(self) -> dict:
        """The contents of config.json."""
        return _jsonable(dict(
            config=dataclasses.asdict(self.config), task=self.task, backend=self.backend, algo=self.algo,
            baseline_gamma=self.baseline_gamma, td3_episodes=self.td3_episodes, seeds=self.seeds, sweep=self.sweep,
            members=self.members,
            total_steps=self.total_steps, **{k: getattr(self, k) for k in CONTROL_DEFAULTS}, code=list(self.code)))


def code_record() -> dict:
    """What runs: the package version, a hash of the library's and the tasks' sources, and key library versions."""
    root = pathlib.Path(__file__).resolve().parents[1]
    digest = hashlib.sha256()
    for path in sorted([*root.glob("cerl_jax/*.py"), *root.glob("envs/*.py")]):
        digest.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
    versions = {}
    for name in ("jax", "flax", "optax", "brax", "mujoco-mjx"):
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    return dict(version=__version__, source_sha256=digest.hexdigest()[:16], **versions)


def _checkpoint_manager(run_dir: pathlib.Path, keep: int | None = None, writable: bool = False):
    """The run's checkpoint manager; a writable one first removes unfinished (temporary) checkpoint folders."""
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=writable, cleanup_tmp_directories=writable)
    return ocp.CheckpointManager((run_dir / "checkpoints").resolve(), options=options)


def _latest_checkpoint(run_dir: pathlib.Path) -> int | None:
    if not (run_dir / "checkpoints").is_dir():
        return None
    manager = _checkpoint_manager(run_dir)
    try:
        return manager.latest_step()
    finally:
        manager.close()


def _read_record(run_dir: pathlib.Path) -> dict:
    """The parsed config.json of the run folder `run_dir`; raises UsageError if there is none."""
    if not run_dir.is_dir():
        raise UsageError(f"--resume {run_dir}: no such run folder")
    path = run_dir / "config.json"
    try:
        saved = json.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"--resume {run_dir}: no config.json there; is it a run folder?") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise UsageError(f"--resume {run_dir}: cannot read {path}: {error}") from None
    keys = ("config", *IDENTITY)
    missing = [key for key in keys if key not in saved] if isinstance(saved, dict) else list(keys)
    if missing:
        raise UsageError(f"--resume {run_dir}: {path} is not a run record (it lacks {', '.join(missing)})")
    return saved


def _load_saved(run_dir: pathlib.Path) -> tuple:
    """The saved run record of `run_dir` and its CERLConfig."""
    saved = _read_record(run_dir)
    unknown = set(saved["config"]) - {f.name for f in dataclasses.fields(CERLConfig)}
    if unknown:
        raise UsageError(f"--resume {run_dir}: the saved config has fields CERLConfig lacks: {sorted(unknown)}")
    try:
        return saved, CERLConfig(**saved["config"])
    except (TypeError, ValueError) as error:
        raise UsageError(f"--resume {run_dir}: the saved config is invalid: {error}") from None


def _differences(plan: Plan, saved: dict, saved_config: CERLConfig) -> list:
    changed = [(f.name, getattr(saved_config, f.name), getattr(plan.config, f.name))
               for f in dataclasses.fields(CERLConfig)
               if getattr(saved_config, f.name) != getattr(plan.config, f.name)]
    changed += [(name, saved[name], getattr(plan, name)) for name in IDENTITY
                if _jsonable(getattr(plan, name)) != saved[name]]
    return changed


def prepare(args) -> Plan:
    """Checks the command line (and the run folder to resume) and returns the plan; raises UsageError."""
    resume = pathlib.Path(args.resume) if args.resume else None
    saved, saved_config = _load_saved(resume) if resume else (None, CERLConfig())
    preset_run = {}
    for preset in sorted(_active_presets(args), key=lambda p: p is SMALL):  # --small's budget wins
        preset_run.update(preset.run)

    def setting(name, default):
        if getattr(args, name, None) is not None:
            return getattr(args, name)
        if name in preset_run:
            return preset_run[name]
        return saved.get(name, default) if saved else default

    task = setting("task", args.default_task)
    valid_backends = envs.TASK_BACKENDS[task]
    backend = setting("backend", None) or valid_backends[0]
    if backend not in valid_backends:
        raise UsageError(f"backend {backend!r} is not valid for task {task!r}; valid: {', '.join(valid_backends)}")
    # A new run starts from the paper's values, leaving out MJX's odd NaN step (Humanoid: within 150k steps).
    base_config = saved_config if resume else CERLConfig(drop_nonfinite_transitions=backend == "mjx")
    algo = setting("algo", "cerl")
    gamma = setting("baseline_gamma", None)
    td3_episodes = setting("td3_episodes", 1)
    seeds = tuple(int(s) for s in setting("seeds", DEFAULT_SEEDS))
    sweeps = parse_sweep(args.sweep) if args.sweep else {
        name: [tuple(v) if name == "gammas" else v for v in values] for name, values in setting("sweep", {}).items()}
    try:
        config = baselines.configure(algo, config_from_args(args, base_config), gamma, td3_episodes)
        members = sweep.grid(config, seeds, sweeps)
    except ValueError as error:
        raise UsageError(str(error)) from None
    control = {name: setting(name, default) for name, default in CONTROL_DEFAULTS.items()}
    if control["devices"] == "all":
        control["devices"] = len(jax.devices())
    if jax.process_count() > 1 and control["devices"] != len(jax.devices()):
        raise UsageError(f"--devices must be all ({len(jax.devices())} over {jax.process_count()} processes) when "
                         f"several processes run, got {control['devices']}")
    total_steps = setting("total_steps", args.default_total_steps)
    for name, value in dict(total_steps=total_steps, **control).items():
        if value < 1:
            raise UsageError(f"--{name} must be >= 1, got {value}")
    stop_after = getattr(args, "stop_after", None)
    if stop_after is not None and not stop_after > 0:
        raise UsageError(f"--stop_after must be a positive number of minutes, got {stop_after}")
    try:
        distribute.check_divisible(len(members), distribute.member_mesh(control["devices"]))
    except ValueError as error:
        raise UsageError(f"--devices: {error}") from None

    if resume:
        if args.run_dir and pathlib.Path(args.run_dir).resolve() != resume.resolve():
            raise UsageError("--run_dir and --resume name different folders")
        run_dir = resume
    else:
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        run_dir = pathlib.Path(args.run_dir or f"runs/{task}-{algo}-{stamp}")
        if run_dir.exists() and any(run_dir.iterdir()):
            raise UsageError(f"run folder {run_dir} is not empty; continue it with --resume {run_dir}")
    history, current = list(saved.get("code", [])) if saved else [], code_record()
    plan = Plan(config, task, backend, algo, gamma, td3_episodes, seeds, sweeps, members, total_steps,
                run_dir=run_dir, resume=resume is not None,
                stop_after_s=None if stop_after is None else 60.0 * stop_after,
                code=tuple(history if history and history[-1] == current else history + [current]), **control)
    if saved:
        changed = _differences(plan, saved, saved_config)
        if changed:
            listed = "; ".join(f"{name}: saved {old!r}, requested {new!r}" for name, old, new in changed)
            raise UsageError(f"--resume {run_dir}: the run differs from the saved one in {listed} "
                             f"(only total_steps and {', '.join(CONTROL_DEFAULTS)} may change)")
        if _latest_checkpoint(run_dir) is None:
            raise UsageError(f"--resume {run_dir}: no checkpoint in {run_dir / 'checkpoints'}")
    return plan


# ---------------------------------------------------------------- outputs

def _write_atomic(path: pathlib.Path, data: bytes):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _write_json(path: pathlib.Path, value):
    _write_atomic(path, (json.dumps(value, indent=2) + "\n").encode())


def _cell(value) -> str:
    return repr(float(value)) if np.issubdtype(np.asarray(value).dtype, np.floating) else str(int(value))


def _swept_cell(value) -> str:
    if isinstance(value, (tuple, list)):
        return ":".join(repr(float(v)) for v in value)
    return repr(float(value))


def metric_columns(metrics) -> list:
    """(column name, values shaped (generations, members)) per scalar; array entries as name_0, name_1, ..."""
    columns = []
    for field in dataclasses.fields(metrics):
        value = np.asarray(getattr(metrics, field.name))
        for index in np.ndindex(value.shape[2:]):
            columns.append(("_".join([field.name, *map(str, index)]), value[(slice(None), slice(None), *index)]))
    return columns


def _truncate_rows(path: pathlib.Path, rows: int):
    """Keeps the header and the first `rows` rows of a CSV file; drops later or torn lines."""
    if not path.exists():
        if rows:
            raise RuntimeError(f"{path} is missing but the checkpoint records {rows} rows")
        return
    with open(path, "rb+") as file:
        for _ in range(rows + 1):
            if not file.readline().endswith(b"\n"):
                raise RuntimeError(f"{path} holds fewer rows than the {rows} its checkpoint records")
        file.truncate(file.tell())


class MetricsLog:
    """metrics.csv (one row per member per generation), timing.csv (one row per generation: the run's
    wall-clock when its metrics reached the host) and TensorBoard scalars (x axis: generation)."""

    def __init__(self, run_dir: pathlib.Path, members: list, rows: int, generation: int, write: bool = True):
        self.path = run_dir / "metrics.csv"
        self.rows = rows
        self.members = members
        self.swept = [name for name in members[0] if name != "seed"]
        self.write = write  # False: only count rows (a process other than the one writing the run folder)
        if not write:
            return
        _truncate_rows(self.path, rows)
        self.timing_path = run_dir / "timing.csv"
        if self.timing_path.exists():
            _truncate_rows(self.timing_path, rows // len(members))
        self.timing = open(self.timing_path, "a", newline="")
        if self.timing.tell() == 0:
            self.timing.write("generation,elapsed_s\n")
        # TensorBoard tags keep only [A-Za-z0-9_.-/].
        self.labels = [(f"m{i}_seed{m['seed']}" + "".join(f"_{n}{_swept_cell(m[n])}" for n in self.swept))
                       .replace(":", "-") for i, m in enumerate(members)]
        self.file = open(self.path, "a", newline="")
        self.csv = csv.writer(self.file, lineterminator="\n")
        self.header = None  # known from the first metrics
        # On resume, TensorBoard drops the events logged after the checkpoint (generation > `generation`).
        self.tensorboard = tensorboardX.SummaryWriter(str(run_dir / "tb"),
                                                      purge_step=generation + 1 if generation else None)

    def append(self, metrics, elapsed_s):
        """Writes host `metrics` shaped (generations, members, ...) and each generation's `elapsed_s`."""
        if not self.write:
            self.rows += np.asarray(metrics.generation).size
            return
        columns = metric_columns(metrics)
        if self.header is None:
            self.header = ["member", "seed", *self.swept, *(name for name, _ in columns)]
            if self.file.tell() == 0:
                self.csv.writerow(self.header)
            elif self.path.read_text().split("\n", 1)[0].split(",") != self.header:
                raise RuntimeError(f"{self.path} has other columns than this run's metrics")
        generations = np.asarray(metrics.generation)
        for g in range(generations.shape[0]):
            for m, member in enumerate(self.members):
                self.csv.writerow([m, member["seed"], *(_swept_cell(member[n]) for n in self.swept),
                                   *(_cell(values[g, m]) for _, values in columns)])
                for name, values in columns[1:]:
                    self.tensorboard.add_scalar(f"{name}/{self.labels[m]}", float(values[g, m]),
                                                int(generations[g, m]))
        for g, seconds in zip(generations[:, 0], elapsed_s):
            self.timing.write(f"{int(g)},{float(seconds):.3f}\n")
        self.rows += generations.size
        self.file.flush()
        self.timing.flush()

    def sync(self):
        """Makes the written rows durable (before a checkpoint records their count)."""
        if not self.write:
            return
        for file in (self.file, self.timing):
            file.flush()
            os.fsync(file.fileno())
        self.tensorboard.flush()

    def close(self):
        if not self.write:
            return
        self.sync()
        self.file.close()
        self.timing.close()
        self.tensorboard.close()


def write_champion(path: pathlib.Path, states, members: list) -> dict:
    """best_champion.msgpack: actor parameters and score of the best member's best champion."""
    scores = np.asarray(distribute.gather(states.best_score))
    best = int(np.argmax(scores))
    actor = jax.tree.map(lambda x: x[best], distribute.gather(states.best_actor))
    record = dict(actor=actor, score=float(scores[best]), member=best, seed=members[best]["seed"])
    if distribute.is_primary():
        _write_atomic(path, flax.serialization.to_bytes(record))
    return record


# ---------------------------------------------------------------- execution

@functools.lru_cache(maxsize=None)
def _task(name: str, backend: str, max_episode_steps: int):
    return envs.make(name, backend, max_episode_steps)


def _members_key(members: list) -> str:
    return json.dumps(_jsonable(members))


def _placement(mesh):
    """Where the stacked states live: split over the mesh's devices by member, or on this process's first."""
    if mesh is None:
        return jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
    return distribute.member_sharding(mesh)


@functools.lru_cache(maxsize=None)
def _init_program(config: CERLConfig, task, members_key: str, mesh=None):
    members = [{k: tuple(v) if k == "gammas" else v for k, v in m.items()} for m in json.loads(members_key)]
    return jax.jit(lambda: sweep.init(config, task, members), out_shardings=_placement(mesh))


def _initial_states(config: CERLConfig, task, members: list, mesh=None):
    """The members' freshly initialised, stacked run states, each member built on its own device."""
    return _init_program(config, task, _members_key(members), mesh)()


def _restore_target(config: CERLConfig, task, members: list, mesh=None):
    """Shapes, dtypes and placement of freshly initialised states: the structure a checkpoint restores into."""
    abstract = jax.eval_shape(_init_program(config, task, _members_key(members), mesh))
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=_placement(mesh)), abstract)


def _distinct_buffers(tree):
    """Copies every leaf whose buffer an earlier leaf already holds, so that the whole tree can be donated."""
    seen = set()

    def distinct(x):
        pointer = x.addressable_shards[0].data.unsafe_buffer_pointer()
        if pointer in seen:
            return jnp.copy(x)
        seen.add(pointer)
        return x

    return jax.tree.map(distinct, tree)


_PROGRAMS = {}


def _last_tested(scores, previous: list) -> list:
    """Each member's latest champion score in `scores` (generations, members); untested ones (NaN) keep `previous`."""
    latest = list(previous)
    for row in np.asarray(scores):
        latest = [float(s) if np.isfinite(s) else last for s, last in zip(row, latest)]
    return latest


def _compile(config: CERLConfig, task, generations: int, states, mesh=None):
    """The compiled, state-donating call of `generations` generations of every member, and its compile time;
    with a mesh, each device advances its own block of members."""
    key = (config, task, generations, jax.tree.structure(states),
           tuple((x.shape, x.dtype) for x in jax.tree.leaves(states)), mesh)
    if key not in _PROGRAMS:
        start = time.perf_counter()
        if mesh is None:
            step = jax.jit(lambda s: sweep.run(s, config, task, generations), donate_argnums=0)
        else:
            step = distribute.run_program(config, task, generations, mesh)
        _PROGRAMS[key] = step.lower(states).compile(), time.perf_counter() - start
    return _PROGRAMS[key]


def _without_empty(tree):
    """`tree` with its zero-size leaves (which orbax cannot save) replaced by None."""
    return jax.tree.map(lambda x: None if x.size == 0 else x, tree)


def _save(manager, generation: int, states, progress: dict):
    manager.save(generation, args=ocp.args.Composite(
        state=ocp.args.StandardSave(_without_empty(states)), progress=ocp.args.JsonSave(progress)))


def _restore(manager, step: int, target, members: list) -> tuple:
    """Checkpoint `step`'s states (structured as `target`) and progress record."""
    restored = manager.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(_without_empty(target)), progress=ocp.args.JsonRestore()))
    states = jax.tree.map(
        lambda r, t: None if t is None else jnp.zeros(t.shape, t.dtype, device=t.sharding) if t.size == 0 else r,
        restored.state, target, is_leaf=lambda x: x is None)
    progress = dict(restored.progress)
    if not isinstance(progress.get("rows"), int) or len(progress.get("last_champion", ())) != len(members):
        raise ValueError(f"its progress record is malformed: {progress}")
    return states, progress


def _step_path(run_dir: pathlib.Path, step: int) -> pathlib.Path:
    return run_dir / "checkpoints" / str(step)


def _reason(error: Exception) -> str:
    lines = str(error).strip().splitlines()
    return f"{type(error).__name__}: {lines[0][:300] if lines else 'no message'}"


def _set_aside(run_dir: pathlib.Path, steps: list):
    """Moves unrestorable checkpoints to corrupt_checkpoints/, where they no longer count as checkpoints."""
    folder = run_dir / "corrupt_checkpoints"
    folder.mkdir(exist_ok=True)
    for step in steps:
        target, copy = folder / str(step), 1
        while target.exists():
            target, copy = folder / f"{step}-{copy}", copy + 1
        shutil.move(str(_step_path(run_dir, step)), str(target))
        print(f"warning: moved the unrestorable checkpoint of generation {step} to {target}", file=sys.stderr)


def _newest_restorable(run_dir: pathlib.Path, target, members: list) -> tuple:
    """(states and progress of the newest checkpoint that restores or None, [(step, reason) of newer ones])."""
    manager, failed = _checkpoint_manager(run_dir), []
    try:
        for step in sorted(manager.all_steps(), reverse=True):
            try:
                return _restore(manager, step, target, members), failed
            except Exception as error:  # orbax and tensorstore raise many kinds on damaged files
                failed.append((step, _reason(error)))
                print(f"warning: cannot restore checkpoint {_step_path(run_dir, step)} "
                      f"({failed[-1][1]}); trying the one before", file=sys.stderr, flush=True)
        return None, failed
    finally:
        manager.close()


def restore_latest(run_dir: pathlib.Path, target, members: list) -> tuple:
    """States and progress of the newest checkpoint that restores; newer, corrupt ones are set aside.
    Raises CheckpointError, naming each checkpoint and its fault, when none restores."""
    restored, failed = _newest_restorable(run_dir, target, members)
    if restored is None:
        listed = "; ".join(f"{_step_path(run_dir, s)}: {why}" for s, why in failed) or "none found"
        raise CheckpointError(f"--resume {run_dir}: no checkpoint can be restored ({listed})")
    if distribute.is_primary():
        _set_aside(run_dir, [step for step, _ in failed])
    distribute.barrier("checkpoints set aside")
    return restored


def _summary(plan: Plan, states, progress: dict, timing: dict) -> dict:
    best, steps, generations = map(np.asarray, distribute.gather((states.best_score, states.env_steps,
                                                                  states.generation)))
    members = [dict(member=i, **m, generations=int(generations[i]), env_steps=int(steps[i]),
                    final_champion_score=progress["last_champion"][i], best_score=float(best[i]))
               for i, m in enumerate(plan.members)]
    return _jsonable(dict(task=plan.task, algo=plan.algo, total_steps=plan.total_steps, members=members,
                          finished=bool(steps.min() >= plan.total_steps), best_member=int(np.argmax(best)),
                          best_score=float(np.max(best)), **timing))


def _print_summary(summary: dict, swept: list):
    print(f"{'member':>6} {'seed':>6} " + "".join(f"{n:>14} " for n in swept)
          + f"{'env_steps':>10} {'final champion':>15} {'best':>12}")
    for m in summary["members"]:
        final = m["final_champion_score"]
        print(f"{m['member']:>6} {m['seed']:>6} " + "".join(f"{_swept_cell(m[n]):>14} " for n in swept)
              + f"{m['env_steps']:>10} {final if final is None else f'{final:.2f}':>15} {m['best_score']:>12.2f}")
    print(f"best member {summary['best_member']}: {summary['best_score']:.2f}; wall-clock "
          f"{summary['wall_clock_s']:.1f}s (compile {summary['compile_s']:.1f}s, checkpoints "
          f"{summary['checkpoint_s']:.1f}s), "
          f"{summary['env_steps_per_s']:.0f} env steps/s over all members")
    if summary["run_wall_clock_s"] > summary["wall_clock_s"] + 0.5:
        print(f"the run so far, earlier jobs included: {summary['run_wall_clock_s']:.1f}s wall-clock")


def execute(plan: Plan) -> dict:
    """Runs (or resumes) the plan to its budget, writing the run folder; returns the summary."""
    start = time.perf_counter()
    config, members = plan.config, plan.members
    task = _task(plan.task, plan.backend, config.max_episode_steps)
    mesh = distribute.member_mesh(plan.devices) if plan.devices > 1 else None
    if plan.resume:
        states, progress = restore_latest(plan.run_dir, _restore_target(config, task, members, mesh), members)
    else:
        states = _initial_states(config, task, members, mesh)
        progress = dict(rows=0, last_champion=[None] * len(members), elapsed_s=0.0)
    before = float(progress.get("elapsed_s", 0.0))  # the run's wall-clock in earlier jobs, to their checkpoint
    primary = distribute.is_primary()  # with several processes, process 0 alone writes the files
    distribute.barrier("run checked")  # every process has looked at the run folder before any writes to it
    if primary:
        plan.run_dir.mkdir(parents=True, exist_ok=True)
        _write_json(plan.run_dir / "config.json", plan.record())
    distribute.barrier("run folder made")
    manager = _checkpoint_manager(plan.run_dir, plan.keep_checkpoints, writable=True)
    states = _distinct_buffers(states)
    steps, generations = map(np.asarray, distribute.gather((states.env_steps, states.generation)))
    generation = saved_generation = int(np.max(generations))
    log = MetricsLog(plan.run_dir, members, progress["rows"], generation, write=primary)
    program, bar, compile_s, checkpoint_s = None, None, 0.0, 0.0
    loop_start, steps_start = time.perf_counter(), int(steps.sum())
    last_call = start
    try:
        while steps.min() < plan.total_steps:
            if program is None:
                program, compile_s = _compile(config, task, plan.generations_per_call, states, mesh)
                if primary:
                    print(f"compiled {plan.generations_per_call} generation(s) x {len(members)} member(s) "
                          f"in {compile_s:.1f}s", flush=True)
                bar = tqdm.tqdm(total=plan.total_steps, initial=int(min(steps.min(), plan.total_steps)),
                                unit="step", unit_scale=True, dynamic_ncols=True, desc=f"{plan.task} {plan.algo}",
                                disable=not primary)
                loop_start = time.perf_counter()
            states, metrics = program(states)
            metrics = distribute.gather(metrics)
            now = time.perf_counter()  # the call's generations share its time evenly
            log.append(metrics, before - start + np.linspace(last_call, now, plan.generations_per_call + 1)[1:])
            last_call = now
            check_finite(metrics, members, manager.latest_step())
            steps, generation = np.asarray(metrics.env_steps[-1]), int(np.max(metrics.generation[-1]))
            progress = dict(rows=log.rows, last_champion=_last_tested(metrics.champion_score,
                                                                      progress["last_champion"]),
                            elapsed_s=before + now - start)
            bar.update(int(min(steps.min(), plan.total_steps)) - bar.n)
            tested = [c for c in progress["last_champion"] if c is not None]
            bar.set_postfix(generation=generation, champion=f"{max(tested, default=float('nan')):.1f}")
            if generation // plan.checkpoint_every > saved_generation // plan.checkpoint_every:
                saving = time.perf_counter()
                log.sync()
                _save(manager, generation, states, progress)
                write_champion(plan.run_dir / "best_champion.msgpack", states, members)
                saved_generation = generation
                checkpoint_s += time.perf_counter() - saving
            if plan.stop_after_s is not None and time.perf_counter() - start >= plan.stop_after_s:
                break
        loop_s = time.perf_counter() - loop_start
        if bar is not None:
            bar.close()
        saving = time.perf_counter()
        log.sync()
        if manager.latest_step() != generation:
            _save(manager, generation, states, progress)
        manager.wait_until_finished()
        checkpoint_s += time.perf_counter() - saving
    finally:
        log.close()
        manager.close()
    write_champion(plan.run_dir / "best_champion.msgpack", states, members)
    taken = int(np.asarray(distribute.gather(states.env_steps)).sum()) - steps_start
    summary = _summary(plan, states, progress, dict(
        wall_clock_s=time.perf_counter() - start, compile_s=compile_s, checkpoint_s=checkpoint_s,
        run_wall_clock_s=before + time.perf_counter() - start,  # earlier jobs included
        env_steps_per_s=taken / loop_s if taken and loop_s > 0 else 0.0))
    if not primary:
        return summary
    _write_json(plan.run_dir / "summary.json", summary)
    _print_summary(summary, log.swept)
    if not summary["finished"]:
        print(f"stopped after {summary['wall_clock_s'] / 60:.1f} min (--stop_after) at generation {generation}, "
              f"before the budget of {plan.total_steps} env steps; continue with --resume {plan.run_dir}")
    return summary


def use_compilation_cache(folder: str | None):
    """Keeps compiled programs in `folder` (None: $CERL_JAX_COMPILATION_CACHE or the default; "off": none)."""
    folder = folder or os.environ.get("CERL_JAX_COMPILATION_CACHE") or DEFAULT_COMPILATION_CACHE
    path = None if folder == "off" else str(pathlib.Path(folder).expanduser())
    if jax.config.jax_compilation_cache_dir != path:
        jax_cache.set_cache_dir(path)
        jax_cache.reset_cache()  # takes effect even after earlier compilations in this process
    return path


def run(args) -> dict:
    """Checks and then runs the experiment that parsed `args` describe."""
    return execute(prepare(args))


def main(task_name: str, total_steps: int, description: str | None = None, presets=(), argv=None) -> dict:
    """Entry point of an experiment script: parses `argv`, reports bad flags as usage errors, runs."""
    parser = parser_for(task_name, total_steps, description, presets)
    args = parser.parse_args(argv)
    given = [args.coordinator is not None, args.num_processes is not None, args.process_id is not None]
    if any(given):
        if not all(given):
            parser.error("--coordinator, --num_processes and --process_id go together")
        try:
            distribute.initialize(args.coordinator, args.num_processes, args.process_id)
        except ValueError as error:
            parser.error(str(error))
    try:
        plan = prepare(args)
    except UsageError as error:
        parser.error(str(error))
    use_compilation_cache(args.compilation_cache)
    try:
        return execute(plan)
    except (NonFiniteError, CheckpointError) as error:
        raise SystemExit(f"error: {error}")
