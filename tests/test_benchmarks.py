"""Benchmark helpers: the kernel profile's arithmetic, the lockstep cost model, the phase timings' never-ending
task and the overlap loops."""
import gzip
import json
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "benchmarks"))
import kernels  # noqa: E402
import lockstep  # noqa: E402
import overlap  # noqa: E402
import phases  # noqa: E402
import suite  # noqa: E402


def test_kernel_summary_counts_only_gpu_stream_events(tmp_path):
    meta = [dict(ph="M", name="process_name", pid=1, args=dict(name="/host:CPU")),
            dict(ph="M", name="process_name", pid=2, args=dict(name="/device:GPU:0")),
            dict(ph="M", name="thread_name", pid=2, tid=7, args=dict(name="Stream #14(Compute)")),
            dict(ph="M", name="thread_name", pid=2, tid=8, args=dict(name="XLA Ops"))]
    gpu = [dict(ph="X", pid=2, tid=7, name=n, ts=t, dur=d) for n, t, d in
           [("gemm_fusion_dot_1", 0, 10), ("input_reduce_fusion", 12, 3), ("gemm_fusion_dot_1", 20, 14),
            ("loop_add_fusion", 40, 5)]]
    noise = [dict(ph="X", pid=1, tid=1, name="host work", ts=0, dur=999),
             dict(ph="X", pid=2, tid=8, name="fusion.3", ts=0, dur=999)]
    path = tmp_path / "perfetto_trace.json.gz"
    with gzip.open(path, "wt") as file:
        json.dump(dict(traceEvents=meta + gpu + noise), file)
    events, streams = kernels.device_events(path)
    assert len(events) == 4 and streams == ["Stream #14(Compute)", "XLA Ops"]
    summary = kernels.summarise(events, steps=2, top=1)
    assert summary["kernels_per_step"] == 2.0 and summary["busy_us_per_step"] == 16.0
    assert summary["elapsed_us_per_step"] == 22.5
    assert summary["kinds"]["gemm"] == dict(kernels=1.0, busy_us=12.0)
    assert summary["kinds"]["reduce"] == dict(kernels=0.5, busy_us=1.5)
    assert list(summary["top"]) == ["gemm_fusion_dot_1"]


def test_never_ending_task_only_switches_termination_off():
    task = envs.make("point")
    state = task.reset(jax.random.PRNGKey(0)).replace(position=jnp.zeros(2), goal=jnp.array([0.05, 0.0]))
    ended, running = task.step(state, jnp.zeros(2)), phases.never_ending(task).step(state, jnp.zeros(2))
    assert float(ended.done) == 1.0 and float(running.done) == 0.0  # the point reached its goal
    for a, b in zip(jax.tree.leaves(ended.replace(done=running.done)), jax.tree.leaves(running)):
        np.testing.assert_array_equal(a, b)


def test_suite_children_get_the_part_flags_after_the_callers(tmp_path, monkeypatch):
    script = tmp_path / "flags.py"
    script.write_text("import json, os; print('noise'); print(json.dumps(dict(flags=os.environ['XLA_FLAGS'])))")
    monkeypatch.setitem(suite.CHILD_ENV, "XLA_FLAGS", "--xla_a=1")
    result, _ = suite.run_json([script], tmp_path / "log", 60, "--xla_gpu_autotune_level=0")
    assert result == dict(flags="--xla_a=1 --xla_gpu_autotune_level=0")
    failing = tmp_path / "fail.py"
    failing.write_text("raise SystemExit('broken')")
    result, _ = suite.run_json([failing], tmp_path / "log", 60)
    assert result["error"].startswith("exit 1") and "broken" in result["error"]
    assert "XLA_FLAGS='--xla_a=1'" in (tmp_path / "log").read_text()


def test_overlap_loops_compute_what_each_part_computes_alone():
    from cerl_jax.config import CERLConfig
    config = CERLConfig(hidden_sizes=(8, 8), buffer_capacity=512, batch_size=16)
    loops = overlap.programs(phases.never_ending(envs.make("point")), config, envs_=3, steps=3, cycles=2)
    physics, _ = jax.jit(loops["physics"][0])(*loops["physics"][1:])
    _, updates = jax.jit(loops["updates"][0])(*loops["updates"][1:])
    assert not np.allclose(physics.obs, loops["physics"][1].obs)  # the envs moved and the learners trained
    assert not np.allclose(updates.critic_opt[0].count, 0)
    both = jax.jit(loops["both_two_streams"][0])(*loops["both_two_streams"][1:])
    for a, b in zip(jax.tree.leaves(both), jax.tree.leaves((physics, updates))):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)


def test_suite_physics_and_concurrent_flags_are_accepted_by_xla(tmp_path):
    script = tmp_path / "step.py"
    script.write_text("import json, jax, jax.numpy as jnp\n"
                      "n = jax.jit(lambda k: jax.lax.while_loop(lambda c: c[0] < k, lambda c: (c[0] + 1, c[1] * 2),"
                      " (0, 1.0)))(3)\nprint(json.dumps(dict(value=float(n[1]))))")
    for flags in suite.PHYSICS_FLAGS + suite.CONCURRENT_FLAGS:  # XLA aborts on a flag or value it does not know
        result, _ = suite.run_json([script], tmp_path / "log", 120, flags)
        assert result == dict(value=8.0), (flags, result)


def test_suite_concurrent_part_runs_each_measurement_under_each_flag(tmp_path, monkeypatch, capsys):
    calls = []

    def fake_run_json(argv, log, timeout, xla_flags=""):
        script = pathlib.Path(argv[0]).name
        calls.append((script, xla_flags))
        if script == "overlap.py":  # one loop failing leaves the others' figures
            return dict(device="X", per_iteration_ms=dict(physics=2.0, updates=2.5)), 1.0
        if script == "generation.py":  # the last flags change the final state
            digest = "b" * 16 if xla_flags == f"{suite.DETERMINISTIC} {suite.CONCURRENT_FLAGS[-1]}" else "a" * 16
            return dict(device="X", compile_s=50.0, env_steps_per_s=1500, env_steps=3000, state_sha256=digest), 1.0
        return dict(device="X", scan_steps_per_s=3000), 1.0

    monkeypatch.setattr(suite, "run_json", fake_run_json)
    monkeypatch.setattr(sys, "argv", ["suite.py", "--parts", "concurrent", "--out", str(tmp_path)])
    suite.main()
    scripts = ("portfolio_update.py", "overlap.py", "generation.py")
    # The generation runs add deterministic ops, and default flags' runs twice.
    expected = [(script, f"{suite.DETERMINISTIC} {flags}".strip() if script == "generation.py" else flags)
                for flags in suite.CONCURRENT_FLAGS for script in scripts]
    expected.insert(3, ("generation.py", suite.DETERMINISTIC))
    expected.insert(6, ("overlap.py", suite.CONCURRENT))  # under C the loops run unrolled too
    assert calls == expected
    table = capsys.readouterr().out.split("| measurement (X) | figure |")[1]
    assert table.count("| 2.000 / 2.500 / failed ms |") == 4 and table.count("3,000 scan steps/s") == 3
    assert f"both in one loop, per env step, {suite.CONCURRENT}, unrolled |" in table
    assert f"Humanoid CERL generation, deterministic ops, {suite.CONCURRENT} | compile 50.0 s" in table
    assert "deterministic ops, default flags, again | compile 50.0 s, then 1,500 env steps/s over 3,000 env steps, " \
           f"final state {'a' * 16}, the same as default flags' |" in table
    assert table.count(", the same as default flags'") == 2 and table.count("NOT the same") == 1
    assert len(json.loads((tmp_path / "results.json").read_text())["concurrent"]) == 11


def test_phases_time_every_phase_of_a_generation_of_full_episodes(capsys):
    from cerl_jax.config import CERLConfig
    config = CERLConfig(hidden_sizes=(8, 8), buffer_capacity=2_048, batch_size=16, max_episode_steps=6)
    ways = ("inside", "after", "during")  # any order: each way's state is made to suit it
    result = phases.measure(envs.make("point", max_episode_steps=6), config, repeats=1, ways=ways)
    k, b = config.pop_size, config.rollout_size
    assert result["env_steps"] == (k + b) * 6 and result["loop_steps"] == 6  # every episode ran to its limit
    assert result["updates"] == (k + b) * 6 // config.policy_delay * config.policy_delay
    names = ["rollout loop, training and test envs", "rollout loop, training envs only", "buffer insert",
             "updates, cycle count known to the compiler", "updates, cycle count traced (as in a generation)",
             "selection and evolution",
             "whole generation, learning inside the rollout loop (10 cycles per step)",  # 60 cycles, 6 steps
             "whole generation", "whole generation, learning during the rollouts",
             "host: metrics.csv, timing.csv, TensorBoard"]
    assert list(result["phases"]) == names
    printed = capsys.readouterr().out  # each phase is printed as it is measured
    assert all(f"{name}: " in printed for name in names)
    rows = phases.table(result).splitlines()
    first_way = names.index("whole generation, learning inside the rollout loop (10 cycles per step)")
    assert len(rows) == 2 + len(names) and rows[2 + first_way].endswith("| 100% |")  # shares of the first way


def test_phases_refuses_an_unknown_way(monkeypatch):
    monkeypatch.setattr(sys, "argv", ["phases.py", "--ways", "after,sideways"])
    with pytest.raises(SystemExit, match="2"):  # argparse's usage error, before anything compiles
        phases.main()


def _run_folder(path, steps_by_seed, elapsed):
    path.mkdir()
    rows = [f"{seed},{g},{n}" for seed, steps in steps_by_seed.items() for g, n in steps.items()]
    (path / "metrics.csv").write_text("seed,generation,generation_steps\n" + "\n".join(rows) + "\n")
    timing = "".join(f"{g},{t}\n" for g, t in enumerate(elapsed, 1))
    (path / "timing.csv").write_text("generation,elapsed_s\n" + timing)
    return str(path)


def _add_column(run_dir, name, by_generation):
    """Appends a column to the one-member metrics.csv of `_run_folder`."""
    path = pathlib.Path(run_dir) / "metrics.csv"
    header, *rows = path.read_text().splitlines()
    path.write_text("\n".join([f"{header},{name}"] + [f"{row},{by_generation[g]}" for g, row in enumerate(rows, 1)])
                    + "\n")


def test_lockstep_fits_one_member_and_prices_a_group_by_its_busiest_member(tmp_path):
    steps = {1: 100, 2: 300, 3: 200, 4: 600, 5: 400}
    elapsed = np.cumsum([50.0] + [0.5 + 0.002 * steps[g] for g in range(2, 6)])  # the first holds the compile
    a, b = lockstep.fit_cost(_run_folder(tmp_path / "one", {7: steps}, elapsed))
    np.testing.assert_allclose([a, b], [0.5, 0.002], rtol=1e-6)
    short, long = {1: 10, 2: 10}, {1: 20}
    assert lockstep.lockstep_seconds([short, long], 1.0, 0.1) == 2 * 1.0 + 0.1 * (20 + 10)
    alone = ((2 * 1.0 + 0.1 * 20) + (1.0 + 0.1 * 20)) / 2
    np.testing.assert_allclose(lockstep.group_ratios([short, long], 2, 1.0, 0.1), [5.0 / alone])
    np.testing.assert_allclose(lockstep.group_ratios([steps, dict(steps)], 2, a, b), [1.0])
    pair = _run_folder(tmp_path / "pair", {1: short, 2: long}, [9.0, 10.0])
    assert sorted(lockstep.member_steps(pair).values(), key=len) == [long, short]
    assert lockstep.fit_loop_cost(pair) is None  # logged no rollout_steps


def test_lockstep_keeps_apart_the_members_of_a_sweep_that_share_a_seed(tmp_path):
    run = tmp_path / "sweep"
    run.mkdir()
    (run / "metrics.csv").write_text("member,seed,ucb_c,generation,generation_steps\n"
                                     "0,2018,0.0,1,10\n1,2018,5.0,1,30\n0,2018,0.0,2,20\n")
    assert lockstep.member_steps(run) == {f"{run}:0": {1: 10, 2: 20}, f"{run}:1": {1: 30}}


def test_loop_cost_splits_a_generation_between_env_steps_and_loop_steps(tmp_path):
    steps = {1: 100, 2: 300, 3: 200, 4: 600, 5: 400, 6: 500}
    loops = {1: 10, 2: 40, 3: 90, 4: 60, 5: 100, 6: 30}
    elapsed = np.cumsum([50.0] + [0.1 + 0.002 * steps[g] + 0.01 * loops[g] for g in range(2, 7)])
    run = _run_folder(tmp_path / "one", {7: steps}, elapsed)
    _add_column(run, "rollout_steps", loops)
    np.testing.assert_allclose(lockstep.fit_loop_cost(run), [0.1, 0.002, 0.01], rtol=1e-6)


def test_full_loop_fit_keeps_the_generations_with_a_long_episode(tmp_path):
    steps = {1: 100, 2: 300, 3: 200, 4: 600, 5: 400, 6: 500}
    best = {1: 10.0, 2: 50.0, 3: 900.0, 4: 1000.0, 5: 950.0, 6: 20.0}  # generations 3-5 held a long episode
    elapsed = np.cumsum([50.0] + [(3.0 if best[g] >= 900 else 0.5) + 0.002 * steps[g] for g in range(2, 7)])
    run = _run_folder(tmp_path / "one", {7: steps}, elapsed)
    _add_column(run, "pop_max", best)
    _add_column(run, "learner_test_0", {g: "nan" for g in best})
    a, b, count, error = lockstep.fit_full_loops(run, 900.0)
    np.testing.assert_allclose([a, b], [3.0, 0.002], rtol=1e-6)
    assert count == 3 and error < 1e-9
    with pytest.raises(SystemExit, match="need 2"):
        lockstep.fit_full_loops(run, 2000.0)


def test_out_of_step_members_cost_the_slowest_alone_at_best_and_every_generation_end_at_worst():
    short, long = {1: 10, 2: 10}, {1: 20}  # alone: 2 * 1.0 + 0.1 * 20 = 4.0 and 1.0 + 0.1 * 20 = 3.0 seconds
    best, worst = lockstep.out_of_step_seconds([short, long], 1.0, 0.1)
    assert best == 4.0
    assert worst == 0.1 * 20 + 1.0 * (2 + 1)  # steps overlapped, the fixed part paid at all three generation ends
    ratios = lockstep.group_ratios([short, long], 2, 1.0, 0.1, lockstep.out_of_step_seconds)
    np.testing.assert_allclose(ratios, [[4.0 / 3.5, 5.0 / 3.5]])
    same = {1: 30, 2: 40}
    assert lockstep.out_of_step_seconds([same, dict(same)], 1.0, 0.1)[0] == lockstep.lockstep_seconds([same], 1.0, 0.1)


def test_shared_update_counts_keep_each_members_debt_within_its_bound():
    first, second = {1: 100, 2: 300}, {1: 300, 2: 100}  # each owes 400 updates; in lockstep the loop runs 600
    assert lockstep.shared_update_cycles([first, second], 0.0) == (600.0, 0.0)
    assert lockstep.shared_update_cycles([first, second], 100.0) == (400.0, 0.0)  # 200 a generation each
    # within 50: 150 and 250, then 200 and 200 (what each owes, 250 and 150, moved towards the mean by 50)
    assert lockstep.shared_update_cycles([first, second], 50.0) == (450.0, 50.0)
    # a member that has ended holds its debt and no longer counts towards the shared count
    total, left = lockstep.shared_update_cycles([{1: 100}, {1: 300, 2: 300}], 100.0)
    assert (total, left) == (200.0 + 400.0, 100.0)


def test_unrolled_loops_trace_static_loops_unrolled_and_compute_the_same():
    def fn(x, n):
        x = jax.lax.scan(lambda c, _: (jnp.sin(c) + 1.0, None), x, None, length=5)[0]
        x = jax.lax.fori_loop(0, 4, lambda i, c: c * 0.5 + i, x)
        return jax.lax.fori_loop(0, n, lambda i, c: c + 1.0, x)  # a traced count stays a loop
    x, n = jnp.arange(3.0), jnp.int32(2)
    rolled = jax.jit(fn).lower(x, n).compile()
    unrolled = jax.jit(overlap.traced_unrolled(fn)).lower(x, n).compile()
    assert overlap.while_loops(rolled) == 3 and overlap.while_loops(unrolled) == 1
    np.testing.assert_allclose(unrolled(x, n), rolled(x, n), rtol=1e-6)
    assert jax.lax.scan.__name__ == "scan"  # restored on leaving
    with phases.unrolled_loops(False):  # the switch off: the loops as they are
        assert overlap.while_loops(jax.jit(fn).lower(x, n).compile()) == 3


def test_unrolled_benchmarks_take_mjx_line_search_scan(monkeypatch):
    made = []
    monkeypatch.setattr(envs, "make", lambda *args, **kwargs: made.append((args, kwargs)))
    phases.make_task("humanoid", unroll=True)
    phases.make_task("humanoid")
    phases.make_task("swimmer", unroll=True)
    phases.make_task("hopper", unroll=True, line_search="while", solver_options={"iterations": 2})
    assert [kwargs for _, kwargs in made] == [dict(line_search="scan"), dict(line_search=None),
                                              dict(line_search=None),
                                              dict(line_search="while", solver_options={"iterations": 2})]


def test_suite_physics_part_times_each_task_under_each_flag(tmp_path, monkeypatch, capsys):
    calls = []

    def fake_run_json(argv, log, timeout, xla_flags=""):
        task = argv[argv.index("--task") + 1]
        solver = argv[argv.index("--solver") + 1] if "--solver" in argv else ""
        line_search = argv[argv.index("--line_search") + 1] if "--line_search" in argv else ""
        calls.append((pathlib.Path(argv[0]).name, task, xla_flags, solver, line_search))
        ms = dict(swimmer=14.0, hopper=8.0).get(task, 2.0) / (4 if solver else 1) * (2 if line_search else 1)
        return dict(device="X", per_iteration_ms=dict(physics=ms)), 1.0

    monkeypatch.setattr(suite, "run_json", fake_run_json)
    monkeypatch.setattr(sys, "argv", ["suite.py", "--parts", "physics", "--out", str(tmp_path)])
    suite.main()
    assert calls == [("overlap.py", task, flags, "", "") for task in ("humanoid", "hopper", "swimmer")
                     for flags in suite.PHYSICS_FLAGS] + [("overlap.py", "hopper", "", "iterations=2", ""),
                                                          ("overlap.py", "hopper", "", "iterations=1", "")] + [
        ("overlap.py", "hopper", flags, "", "scan") for flags in suite.PHYSICS_FLAGS[:2]]
    table = capsys.readouterr().out.split("| measurement (X) | figure |")[1]
    assert table.count("| Swimmer physics loop, 70 envs") == 3 and table.count("| 14.000 ms per env step |") == 3
    assert table.count("| Hopper physics loop, 70 envs") == 7 and table.count("| 8.000 ms per env step |") == 3
    assert table.count("| Hopper physics loop, 70 envs, default flags, solver iterations=") == 2
    assert table.count("| Hopper physics loop, 70 envs, MJX's line-search scan, ") == 2
    assert table.count("| 16.000 ms per env step |") == 2
    assert table.count("| Humanoid physics loop, 70 envs") == 3
    assert table.count("| 2.000 ms per env step |") == 5  # Humanoid's three, Hopper's two solver rows (8 / 4)
    assert len(json.loads((tmp_path / "results.json").read_text())["physics"]) == 13
