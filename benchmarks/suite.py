"""Every performance figure in one call: the TD3 update against a reference script, the generation's compile
time, 1 seed against 5 vmapped seeds, the replay buffer's memory, a late generation's phases, the generation's
compile under several XLA flags and a full Humanoid run; prints a table.

Usage: python benchmarks/suite.py --baseline PATH/td3_update_baseline.py [--full_steps 1000000] [--out DIR]
       [--parts update,kernels,buffer,scaling,phases,compile,physics,concurrent,full]
"""
import argparse
import json
import os
import pathlib
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
PARTS = ("update", "kernels", "buffer", "scaling", "phases", "compile", "physics", "concurrent", "full")
CHILD_ENV = dict(os.environ)  # the measurements get the accelerator; this process only counts bytes, on the CPU
os.environ["JAX_PLATFORMS"] = "cpu"
# The compile part's XLA flags (added to any in XLA_FLAGS): fewer or no gemm autotuning runs, cuBLAS alone, the
# LLVM module split and compiled on every core.
PARALLEL_COMPILE = ("--xla_gpu_enable_llvm_module_compilation_parallelism=true "
                    f"--xla_gpu_force_compilation_parallelism={os.cpu_count()}")
COMPILE_FLAGS = ("", "--xla_gpu_autotune_level=0", "--xla_gpu_enable_triton_gemm=false",
                 "--xla_gpu_autotune_level=0 --xla_gpu_enable_triton_gemm=false", PARALLEL_COMPILE)
# The physics part's XLA flags: XLA's default command buffers, loops and conditionals recorded into CUDA graphs too
# (the rollout loop's test of whether every episode has ended then stays on the device), and none.
PHYSICS_FLAGS = ("", "--xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL", "--xla_gpu_enable_command_buffer=")
PHYSICS_ENVS = 70  # one seed's generation batch: 20 training and 50 test envs
PHYSICS_TASKS = ("humanoid", "hopper", "swimmer")  # MJX, and Brax's generalized backend (Swimmer's fluid)
# Then each of these tasks' loop, default flags, with fewer Newton iterations of MJX's solver than its model's (4 on
# Hopper): faster, but other physics (one iteration changes a hopping champion's score, two hardly; BENCHMARKS.md).
PHYSICS_SOLVERS = (("hopper", "iterations=2"), ("hopper", "iterations=1"))
# MJX's own line search (a scan of all the model's ls_iterations steps) under the first two PHYSICS_FLAGS, beside
# the rows above, whose line search stops with the batch's last (envs.LINE_SEARCHES): the same physics.
PHYSICS_SCAN_TASKS = ("hopper",)
# The concurrent part's XLA flags: the default order of a CUDA graph's kernels (one after the other, in the
# scheduler's order), kernels with no dependency between them free to run at once, and the same with the loops
# recorded into the graphs too (so that the physics' solver loops and the updates can share one graph).
CONCURRENT = "--xla_gpu_command_buffer_scheduling_mode=CONCURRENT"
CONCURRENT_FLAGS = ("", CONCURRENT, f"{CONCURRENT} --xla_gpu_enable_command_buffer=+WHILE,+CONDITIONAL")
# Its generation runs add this: with XLA's own GPU scatters and reductions no two runs end in the same state, so
# only under deterministic ops does the same digest under each flag show that the flag kept the results.
DETERMINISTIC = "--xla_gpu_deterministic_ops=true"


def run_json(argv, log, timeout, xla_flags=""):
    """Runs a benchmark process (with `xla_flags` added); returns its last JSON line (or an error record) and its
    wall-clock."""
    env = dict(CHILD_ENV, XLA_FLAGS=f"{CHILD_ENV.get('XLA_FLAGS', '')} {xla_flags}".strip())
    start = time.perf_counter()
    try:
        done = subprocess.run([sys.executable, *map(str, argv)], cwd=ROOT, capture_output=True, text=True,
                              timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return dict(error=f"timed out after {timeout}s"), time.perf_counter() - start
    wall = time.perf_counter() - start
    with open(log, "a") as file:
        file.write(f"$ XLA_FLAGS='{env['XLA_FLAGS']}' {' '.join(map(str, argv))}  [{wall:.1f}s, rc {done.returncode}]\n"
                   f"{done.stdout}\n{done.stderr}\n")
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if done.returncode or not lines:
        return dict(error=f"exit {done.returncode}: {done.stderr.strip()[-300:]}"), wall
    return json.loads(lines[-1]), wall


def same_state(found: dict, res: dict) -> str:
    """Whether `res` ended in the same state (digest) as the default flags' first generation run."""
    first = found.get("generation default flags", {}).get("state_sha256")
    if res is found.get("generation default flags") or not first or "state_sha256" not in res:
        return ""
    return ", the same as default flags'" if res["state_sha256"] == first else ", NOT the same as default flags'"


def buffer_bytes(task_name: str, capacity: int):
    """(bytes the ring buffer allocates, bytes its transitions need) for `capacity` transitions of the task."""
    import jax
    import numpy as np

    import envs
    from cerl_jax import cerl, replay

    task = envs.make(task_name)
    shapes = jax.eval_shape(lambda: replay.init(cerl.example_transition(task), capacity))
    allocated = sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree.leaves(shapes))
    one = cerl.example_transition(task)
    needed = capacity * sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(one))
    return allocated, needed


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline", help="the reference TD3 update script to compare with (skipped if not given)")
    p.add_argument("--scaling_steps", type=int, default=20_000, help="env steps of the 1-seed vs 5-seed runs")
    p.add_argument("--compile_steps", type=int, default=20_000, help="env steps run after each compile of the "
                   "compile part (its env steps/s show what a flag costs at run time)")
    p.add_argument("--full_steps", type=int, default=1_000_000, help="budget of the full Humanoid run (0: skip)")
    p.add_argument("--out", default="benchmark-results", help="folder for logs, the run folder and results.json")
    p.add_argument("--timeout", type=int, default=900, help="seconds allowed to each measurement")
    p.add_argument("--parts", default=",".join(PARTS), help="comma-separated subset of %(default)s")
    a = p.parse_args()
    parts = set(a.parts.split(","))
    if not parts <= set(PARTS):
        p.error(f"--parts: unknown {', '.join(sorted(parts - set(PARTS)))}; valid: {', '.join(PARTS)}")
    out = pathlib.Path(a.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    log = out / "suite.log"
    rows, results = [], {}

    def row(name, value):
        rows.append((name, value))
        print(f"{name}: {value}", flush=True)

    if a.baseline and "update" in parts:
        base, _ = run_json([a.baseline], log, a.timeout)
        results["baseline_update"] = base
        row("baseline TD3 portfolio update (4 learners, 244/17, 400-300, batch 256)",
            base.get("error") or f"{base['scan_steps_per_s']:,} scan steps/s, compile {base['compile_s']} s")
    if "update" in parts:
        ours, _ = run_json([ROOT / "benchmarks" / "portfolio_update.py"], log, a.timeout)
        results["update"] = ours
        text = ours.get("error") or f"{ours['scan_steps_per_s']:,} scan steps/s, compile {ours['compile_s']} s"
        if a.baseline and "error" not in ours and "error" not in results["baseline_update"]:
            text += f": {ours['scan_steps_per_s'] / results['baseline_update']['scan_steps_per_s']:.2f}x the baseline"
        row("portfolio.train, same sizes", text)
        traced, _ = run_json([ROOT / "benchmarks" / "portfolio_update.py", "--traced"], log, a.timeout)
        results["update_traced"] = traced
        row("portfolio.train, the cycle count traced as in a generation",
            traced.get("error") or f"{traced['scan_steps_per_s']:,} scan steps/s (chunks of {traced['chunk']} cycles)")

    if "kernels" in parts:
        res, _ = run_json([ROOT / "benchmarks" / "kernels.py", "--out", out / "kernels"], log, a.timeout)
        results["kernels"] = res
        row("portfolio.train under the profiler, per update step (4 learners)",
            res.get("error") or f"{res['kernels_per_step']} kernels, {res['busy_us_per_step']} us of GPU time "
                                f"(gemms, reductions and fusions in {out / 'kernels' / 'kernels.json'})")

    if "buffer" in parts:
        allocated, needed = buffer_bytes("humanoid", 1_000_000)
        results["buffer"] = dict(allocated=allocated, needed=needed)
        row("replay buffer, 1e6 Humanoid transitions", f"{allocated:,} bytes for {needed:,} bytes of transitions "
            f"({100 * (allocated / needed - 1):+.4f}%)")

    scaling = {}
    for seeds in (1, 5) if "scaling" in parts else ():
        res, _ = run_json([ROOT / "benchmarks" / "generation.py", "--seeds", seeds, "--steps", a.scaling_steps],
                          log, a.timeout)
        scaling[seeds] = results[f"generation_{seeds}_seeds"] = res
        row(f"Humanoid CERL, {seeds} seed(s) vmapped, {a.scaling_steps:,} env steps each",
            res.get("error") or f"{res['wall_s']} s after a {res['compile_s']} s compile "
                                f"({res['env_steps_per_s']:,} env steps/s per seed)")
    if scaling and all("error" not in r for r in scaling.values()):
        row("5 seeds / 1 seed wall-clock", f"{scaling[5]['wall_s'] / scaling[1]['wall_s']:.2f}x")

    if "phases" in parts:
        res, _ = run_json([ROOT / "benchmarks" / "phases.py"], log, a.timeout)
        results["phases"] = res
        for name, t in ({} if "error" in res else res["phases"]).items():
            row(f"late Humanoid generation ({res['env_steps']:,} env steps, {res['loop_steps']} loop steps): {name}",
                f"{1000 * t['s']:,.0f} ms")
        if "error" in res:
            row("late Humanoid generation, phases", res["error"])

    # Each flag with the resets drawn apart, as the experiments do, then the default with the resets compiled in.
    for flags, resets in [(f, "apart") for f in COMPILE_FLAGS] + [("", "inside")] if "compile" in parts else ():
        res, _ = run_json([ROOT / "benchmarks" / "generation.py", "--steps", a.compile_steps, "--resets", resets],
                          log, a.timeout, flags)
        inside = ", resets inside" if resets == "inside" else ""
        results.setdefault("compile", {})[(flags or "default") + inside] = res
        row(f"Humanoid CERL generation compiled with {flags or 'default flags'}{inside}",
            res.get("error") or f"compile {res['compile_s']} s, then {res['env_steps_per_s']:,} env steps/s over "
                                f"{res['env_steps']:,} env steps")

    def time_physics(task, key, setting, flags="", extra=()):
        res, _ = run_json([ROOT / "benchmarks" / "overlap.py", "--task", task, "--only", "physics", "--envs",
                           PHYSICS_ENVS, "--steps", 300, *extra], log, a.timeout, flags)
        results.setdefault("physics", {})[key] = res
        row(f"{task.capitalize()} physics loop, {PHYSICS_ENVS} envs, {setting}",
            res.get("error") or f"{res['per_iteration_ms']['physics']:.3f} ms per env step")

    for task, flags in [(t, f) for t in PHYSICS_TASKS for f in PHYSICS_FLAGS] if "physics" in parts else ():
        time_physics(task, f"{task} {flags or 'default'}", f"traced step count, {flags or 'default flags'}", flags)
    for task, solver in PHYSICS_SOLVERS if "physics" in parts else ():
        time_physics(task, f"{task} solver {solver}", f"default flags, solver {solver} (other physics)",
                     extra=("--solver", solver))
    for task, flags in [(t, f) for t in PHYSICS_SCAN_TASKS for f in PHYSICS_FLAGS[:2]] if "physics" in parts else ():
        time_physics(task, f"{task} scan {flags or 'default'}", f"MJX's line-search scan, {flags or 'default flags'}",
                     flags, extra=("--line_search", "scan"))

    for flags in CONCURRENT_FLAGS if "concurrent" in parts else ():
        name = flags or "default flags"
        res, _ = run_json([ROOT / "benchmarks" / "portfolio_update.py"], log, a.timeout, flags)
        results.setdefault("concurrent", {})[f"update {name}"] = res
        row(f"portfolio.train (4 learners), {name}", res.get("error") or f"{res['scan_steps_per_s']:,} scan steps/s")
        for unroll in ([], ["--unroll"]) if flags == CONCURRENT else ([],):  # unrolled: one CUDA graph a step?
            res, _ = run_json([ROOT / "benchmarks" / "overlap.py", "--only", "physics,updates,both_one_stream",
                               "--envs", PHYSICS_ENVS, "--steps", 300, *unroll], log, a.timeout, flags)
            label = f"{name}{', unrolled' if unroll else ''}"
            results["concurrent"][f"loops {label}"] = res
            ms = res.get("per_iteration_ms", {})
            row(f"Humanoid physics / updates / both in one loop, per env step, {label}",
                res.get("error") or " / ".join(f"{ms[k]:.3f}" if k in ms else "failed"
                                               for k in ("physics", "updates", "both_one_stream")) + " ms")
        for repeat in ("",) if flags else ("", ", again"):  # default flags twice: is the run reproducible?
            res, _ = run_json([ROOT / "benchmarks" / "generation.py", "--steps", a.compile_steps], log, a.timeout,
                              f"{DETERMINISTIC} {flags}".strip())
            results["concurrent"][f"generation {name}{repeat}"] = res
            row(f"Humanoid CERL generation, deterministic ops, {name}{repeat}", res.get("error") or
                f"compile {res['compile_s']} s, "
                f"then {res['env_steps_per_s']:,} env steps/s over {res['env_steps']:,} env steps, final state "
                f"{res.get('state_sha256', '?')}" + same_state(results["concurrent"], res))

    if a.full_steps and "full" in parts:
        run_dir = out / f"humanoid-{a.full_steps}"
        res, wall = run_json([ROOT / "experiments" / "humanoid.py", "--seeds", "2018", "--total_steps", a.full_steps,
                              "--run_dir", run_dir, "--compilation_cache", "off"], log, a.timeout)
        summary_path = run_dir / "summary.json"
        summary = json.loads(summary_path.read_text()) if summary_path.exists() else dict(error=res.get("error"))
        results["full_run"] = dict(summary, process_wall_s=wall)
        row(f"experiments/humanoid.py, 1 seed, {a.full_steps:,} env steps",
            summary.get("error") or f"{wall:.0f} s wall-clock in all (compile {summary['compile_s']:.0f} s), "
                                    f"{summary['env_steps_per_s']:,.0f} env steps/s, final champion "
                                    f"{summary['members'][0]['final_champion_score']:.0f}")

    found = [r for r in results.values() if isinstance(r, dict)]
    found += [r for part in ("compile", "physics", "concurrent") for r in results.get(part, {}).values()]  # per flag
    results["device"] = next((r["device"] for r in found if "device" in r), "?")
    (out / "results.json").write_text(json.dumps(results, indent=1))
    print(f"\n| measurement ({results['device']}) | figure |\n| --- | --- |")
    for name, value in rows:
        print(f"| {name} | {value} |")


if __name__ == "__main__":
    main()
