"""Experiment runner: checks a command line into a plan, then runs it (or resumes it) to its budget."""
from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import datetime
import functools
import hashlib
import importlib.metadata
import json
import os
import pathlib
import signal
import threading
import time

import jax
import numpy as np
import tqdm

import envs
from cerl_jax import __version__, baselines, cerl, distribute, sweep, xla_setup
from cerl_jax.config import CERLConfig
from cerl_jax.flags import (CONTROL_DEFAULTS, DEFAULT_SEEDS, SMALL, UsageError, active_presets, config_from_args,
                            parse_sweep, parser_for)
from cerl_jax.run_folder import (CheckpointError, MetricsLog, checkpoint_manager, latest_checkpoint, restore_latest,
                                 save_checkpoint, swept_cell, write_champion, write_json)

# Settings that define a run: a resumed run must keep them.
IDENTITY = ("task", "backend", "algo", "baseline_gamma", "td3_episodes", "seeds", "sweep")
# Those added since the first run records, with the value an older record's run had.
ADDED_IDENTITY = dict(td3_episodes=1)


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
        "If the physics produced them, --drop_nonfinite_transitions true leaves such transitions out instead.")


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
            members=self.members, total_steps=self.total_steps, **{k: getattr(self, k) for k in CONTROL_DEFAULTS},
            code=list(self.code)))


def code_record() -> dict:
    """What runs: the package version, a hash of the library's and the tasks' sources, key library versions,
    the device kind and the XLA flags."""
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
    return dict(version=__version__, source_sha256=digest.hexdigest()[:16], **versions,
                device=jax.devices()[0].device_kind, xla_flags=os.environ.get("XLA_FLAGS", ""))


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
    keys = ("config", *(name for name in IDENTITY if name not in ADDED_IDENTITY))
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
    saved = dict(ADDED_IDENTITY, **saved)
    changed += [(name, saved[name], getattr(plan, name)) for name in IDENTITY
                if _jsonable(getattr(plan, name)) != saved[name]]
    return changed


def prepare(args) -> Plan:
    """Checks the command line (and the run folder to resume) and returns the plan; raises UsageError."""
    resume = pathlib.Path(args.resume) if args.resume else None
    saved, saved_config = _load_saved(resume) if resume else (None, CERLConfig())
    preset_run = {}
    for preset in sorted(active_presets(args), key=lambda p: p is SMALL):  # --small's budget wins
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
    # A new run starts from the paper's values; on brax's backends a non-finite physics step is left out.
    base_config = saved_config if resume else CERLConfig(drop_nonfinite_transitions=backend != "jax")
    algo = setting("algo", "cerl")
    gamma = setting("baseline_gamma", None)
    td3_episodes = setting("td3_episodes", 1)
    seeds = tuple(int(s) for s in setting("seeds", DEFAULT_SEEDS))
    sweeps = parse_sweep(args.sweep) if args.sweep else {
        name: [tuple(v) if name == "gammas" else v for v in values] for name, values in setting("sweep", {}).items()}
    if gamma is not None and algo not in ("td3", "erl"):
        raise UsageError(f"--baseline_gamma applies to --algo td3 and erl only, not {algo}"
                         + (" (CERL's discounts are --gammas)" if algo == "cerl" else ""))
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
    # Env steps are counted in int32, and a member's last generation may run past the budget by a whole batch.
    most_steps = np.iinfo(np.int32).max - cerl.batch_size(config) * config.max_episode_steps
    if total_steps > most_steps:
        raise UsageError(f"--total_steps must be at most {most_steps} (env steps are counted in int32), "
                         f"got {total_steps}")
    stop_after = getattr(args, "stop_after", None)
    if stop_after is not None and not stop_after > 0:
        raise UsageError(f"--stop_after must be a positive number of minutes, got {stop_after}")
    try:
        distribute.check_divisible(len(members), distribute.member_mesh(control["devices"]))
    except ValueError as error:
        raise UsageError(f"--devices: {error}") from None

    check_memory(config, _task(task, backend, config.max_episode_steps), members, control["devices"])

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
        if latest_checkpoint(run_dir) is None:
            raise UsageError(f"--resume {run_dir}: no checkpoint in {run_dir / 'checkpoints'}")
    return plan


def device_memory() -> tuple[int | None, str]:
    """The bytes each of this process's devices can allocate (a CPU: the host's memory; None: unknown), and their
    kind."""
    devices = jax.local_devices()
    limits = [(device.memory_stats() or {}).get("bytes_limit") for device in devices]
    if all(limits):
        return min(limits), devices[0].device_kind
    if devices[0].platform == "cpu" and hasattr(os, "sysconf"):
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "cpu"
    return None, devices[0].device_kind


def check_memory(config: CERLConfig, task, members: list, devices: int):
    """Raises UsageError if the members' run states alone exceed the memory of the devices they are spread over.
    It traces the members' init program, whose trace `execute` then reuses to initialise or restore them."""
    limit, kind = device_memory()
    total, buffers = sweep.state_bytes(_state_shapes(config, task, members, _mesh(devices)))
    per_device = len(members) // devices
    need = total // len(members) * per_device
    if limit is not None and need > limit:
        gb = lambda n: f"{n / 1e9:.2f} GB"  # noqa: E731
        raise UsageError(
            f"the run's states alone need {gb(need)} on each device ({per_device} member(s) of "
            f"{gb(total // len(members))}, {gb(buffers // len(members))} of it the replay buffer of --buffer_capacity "
            f"{config.buffer_capacity}), more than the {gb(limit)} a {kind} device can allocate; run fewer members "
            "(--seeds, --sweep), spread them over more devices (--devices) or lower --buffer_capacity")


# ---------------------------------------------------------------- execution

@functools.lru_cache(maxsize=None)
def _task(name: str, backend: str, max_episode_steps: int):
    return envs.make(name, backend, max_episode_steps)


def _members_key(members: list) -> str:
    return json.dumps(_jsonable(members))


def _replicated(mesh):
    """Where a value every member reads lives: on every device of the mesh, or on this process's first."""
    if mesh is None:
        return _placement(None)
    return jax.sharding.NamedSharding(mesh, distribute.REPLICATED)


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


def _mesh(devices: int):
    """The mesh the members are spread over, or None on one device."""
    return distribute.member_mesh(devices) if devices > 1 else None


def _state_shapes(config: CERLConfig, task, members: list, mesh=None):
    """Shapes and dtypes of the members' initial states, from a trace of their init program (nothing allocated)."""
    return jax.eval_shape(_init_program(config, task, _members_key(members), mesh))


def _restore_target(config: CERLConfig, task, members: list, mesh=None):
    """Shapes, dtypes and placement of freshly initialised states: the structure a checkpoint restores into."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=_placement(mesh)),
                        _state_shapes(config, task, members, mesh))


def _distinct_buffers(tree):
    """Copies every leaf whose buffer an earlier leaf already holds, so that the whole tree can be donated."""
    seen = set()

    def distinct(x):
        pointer = x.addressable_shards[0].data.unsafe_buffer_pointer()
        if pointer in seen:
            return jax.numpy.copy(x)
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


def compile_generations(config: CERLConfig, task, generations: int, budget: int | None, states, mesh=None):
    """The compiled, state-donating call of `generations` generations of every member (each holding once it
    has `budget` env steps; None: none holds), and the seconds this call spent compiling it (0 where this process
    had compiled it before); with a mesh, each device advances its own members. The budget is an argument of the
    compiled program, so a run extended to a larger budget reuses it.
    The episodes' start states come from a second program, compiled beside it in another thread, so that the
    resets' physics is not compiled into the larger one."""
    key = (config, task, generations, budget is None, jax.tree.structure(states),
           tuple((x.shape, x.dtype) for x in jax.tree.leaves(states)), mesh)
    compile_s = 0.0
    if key not in _PROGRAMS:
        start = time.perf_counter()
        if mesh is None:
            draw = jax.jit(lambda s: sweep.next_starts(s, config, task, generations))
            step = jax.jit(lambda s, x, b: sweep.run(s, config, task, generations, b, x), donate_argnums=0)
        else:
            draw = distribute.start_program(config, task, generations, mesh)
            step = distribute.run_program(config, task, generations, mesh)
        drawing = draw.lower(states)
        placed = _placement(None) if mesh is None else distribute.start_sharding(mesh)
        starts = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=placed), drawing.out_info)
        limit = None if budget is None else jax.ShapeDtypeStruct((), np.int32, sharding=_replicated(mesh))
        running = step.lower(states, starts, limit)
        with concurrent.futures.ThreadPoolExecutor(2) as pool:
            draw, step = pool.map(lambda lowered: lowered.compile(), (drawing, running))
        _PROGRAMS[key] = draw, step
        compile_s = time.perf_counter() - start
    draw, step = _PROGRAMS[key]
    limit = None if budget is None else np.int32(budget)
    return (lambda s: step(s, draw(s), limit)), compile_s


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
        print(f"{m['member']:>6} {m['seed']:>6} " + "".join(f"{swept_cell(m[n]):>14} " for n in swept)
              + f"{m['env_steps']:>10} {final if final is None else f'{final:.2f}':>15} {m['best_score']:>12.2f}")
    print(f"best member {summary['best_member']}: {summary['best_score']:.2f}; wall-clock "
          f"{summary['wall_clock_s']:.1f}s (compile {summary['compile_s']:.1f}s, checkpoints "
          f"{summary['checkpoint_s']:.1f}s), "
          f"{summary['env_steps_per_s']:.0f} env steps/s over all members")
    if summary["run_wall_clock_s"] > summary["wall_clock_s"] + 0.5:
        print(f"the run so far, earlier jobs included: {summary['run_wall_clock_s']:.1f}s wall-clock")


@contextlib.contextmanager
def stop_on_signals(names=("SIGINT", "SIGTERM")):
    """Yields a dict whose "reason" becomes the name of the first of these signals received; a second acts as usual.
    Only in the main thread of a single-process run: with several processes each would stop at its own time."""
    received = dict(reason=None)
    if threading.current_thread() is not threading.main_thread() or jax.process_count() > 1:
        yield received
        return
    previous = {}

    def handle(signum, frame):
        received["reason"] = signal.Signals(signum).name
        for name, handler in previous.items():  # a second signal stops at once, as without this handler
            signal.signal(getattr(signal, name), handler)
        print(f"\n{received['reason']}: stopping with a checkpoint once the generation running ends; send it again "
              "to stop at once without one", flush=True)

    for name in names:
        previous[name] = signal.signal(getattr(signal, name), handle)
    try:
        yield received
    finally:
        for name, handler in previous.items():
            signal.signal(getattr(signal, name), handler)


def execute(plan: Plan) -> dict:
    """Runs (or resumes) the plan to its budget, writing the run folder; returns the summary."""
    start = time.perf_counter()
    config, members = plan.config, plan.members
    task = _task(plan.task, plan.backend, config.max_episode_steps)
    mesh = _mesh(plan.devices)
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
        write_json(plan.run_dir / "config.json", plan.record())
    distribute.barrier("run folder made")
    manager = checkpoint_manager(plan.run_dir, plan.keep_checkpoints, writable=True)
    states = _distinct_buffers(states)
    steps, generations = map(np.asarray, distribute.gather((states.env_steps, states.generation)))
    generation = saved_generation = int(np.max(generations))
    log = MetricsLog(plan.run_dir, members, progress["rows"], generations, write=primary)
    program, bar, compile_s, checkpoint_s = None, None, 0.0, 0.0
    loop_start, steps_start = time.perf_counter(), int(steps.sum())
    last_call = start
    with contextlib.ExitStack() as cleanup:
        stop = cleanup.enter_context(stop_on_signals())
        cleanup.callback(manager.close)
        cleanup.callback(log.close)
        while steps.min() < plan.total_steps:
            if program is None:
                program, compile_s = compile_generations(config, task, plan.generations_per_call, plan.total_steps,
                                                         states, mesh)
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
                save_checkpoint(manager, generation, states, progress)
                write_champion(plan.run_dir / "best_champion.msgpack", states, members)
                saved_generation = generation
                checkpoint_s += time.perf_counter() - saving
            if plan.stop_after_s is not None and time.perf_counter() - start >= plan.stop_after_s:
                stop["reason"] = stop["reason"] or "--stop_after"
            if stop["reason"]:
                break
        loop_s = time.perf_counter() - loop_start
        if bar is not None:
            bar.close()
        saving = time.perf_counter()
        log.sync()
        if manager.latest_step() != generation:
            save_checkpoint(manager, generation, states, progress)
        manager.wait_until_finished()
        checkpoint_s += time.perf_counter() - saving
    write_champion(plan.run_dir / "best_champion.msgpack", states, members)
    taken = int(np.asarray(distribute.gather(states.env_steps)).sum()) - steps_start
    summary = _summary(plan, states, progress, dict(
        wall_clock_s=time.perf_counter() - start, compile_s=compile_s, checkpoint_s=checkpoint_s,
        run_wall_clock_s=before + time.perf_counter() - start,  # earlier jobs included
        env_steps_per_s=taken / loop_s if taken and loop_s > 0 else 0.0))
    summary["stopped_by"] = None if summary["finished"] else stop["reason"]  # a signal in the last generation: None
    if not primary:
        return summary
    write_json(plan.run_dir / "summary.json", summary)
    _print_summary(summary, log.swept)
    if not summary["finished"]:
        print(f"stopped after {summary['wall_clock_s'] / 60:.1f} min ({summary['stopped_by']}) at generation "
              f"{generation}, before the budget of {plan.total_steps} env steps; continue with --resume {plan.run_dir}")
    return summary


def run(args) -> dict:
    """Checks and then runs the experiment that parsed `args` describe."""
    return execute(prepare(args))


def main(task_name: str, total_steps: int, description: str | None = None, presets=(), argv=None,
         loop_graphs: bool = False) -> dict:
    """Entry point of an experiment script: parses `argv`, reports bad flags as usage errors, runs;
    `loop_graphs` is the script's default of --loop_graphs."""
    parser = parser_for(task_name, total_steps, description, presets, loop_graphs)
    args = parser.parse_args(argv)
    try:
        xla_setup.use_xla_switches(args)
    except UsageError as error:
        parser.error(str(error))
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
        xla_setup.use_compilation_cache(args.compilation_cache)
    except UsageError as error:
        parser.error(str(error))
    try:
        return execute(plan)
    except (NonFiniteError, CheckpointError) as error:
        raise SystemExit(f"error: {error}")
