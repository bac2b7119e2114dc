"""Experiment runner: flags, run folder contents, sweeps, checkpoints and exact resume (point task, CPU)."""
import csv
import dataclasses
import importlib.util
import json
import os
import pathlib
import shutil
import struct
import subprocess
import sys

import flax.serialization
import jax
import numpy as np
import pytest

from cerl_jax import experiment, flags, run_folder, xla_setup
from cerl_jax.config import CERLConfig

ROOT = pathlib.Path(__file__).resolve().parents[1]
BUDGET = 1150  # the members reach it in different generations: the first to get there hold
TINY = ["--task", "point", "--max_episode_steps", "25", "--hidden_sizes", "16", "--pop_size", "4",
        "--gammas", "0.9,0.99", "--batch_size", "16", "--buffer_capacity", "2000", "--test_episodes", "2",
        "--rollout_size", "2", "--learning_starts_batches", "2", "--seeds", "1,2", "--sweep", "ucb_c=0,5",
        "--checkpoint_every", "3", "--keep_checkpoints", "2"]


def run_main(argv, total_steps=BUDGET):
    return experiment.main("point", total_steps, "test", argv=argv)


def read_rows(run_dir):
    with open(run_dir / "metrics.csv", newline="") as file:
        return list(csv.DictReader(file))


def assert_same_rows(run_dir, reference):
    """Same columns and rows as the reference run's metrics.csv, up to float32 rounding across devices."""
    rows, expected = read_rows(run_dir), read_rows(reference)
    assert len(rows) == len(expected) and list(rows[0]) == list(expected[0])
    for a, b in zip(expected, rows):
        np.testing.assert_allclose([float(v) for v in a.values()], [float(v) for v in b.values()],
                                   rtol=1e-5, atol=1e-5)


def scalar_events(tb_dir):
    """(tag, step) of every scalar in the TFRecord event files of `tb_dir`."""
    from tensorboardX.proto import event_pb2

    found = set()
    for path in tb_dir.glob("events.out.tfevents.*"):
        data, pos = path.read_bytes(), 0
        while pos < len(data):
            (length,) = struct.unpack("<Q", data[pos:pos + 8])
            event = event_pb2.Event.FromString(data[pos + 12:pos + 12 + length])
            pos += 12 + length + 4
            found.update((v.tag, event.step) for v in event.summary.value)
    return found


def load_script(name):
    spec = importlib.util.spec_from_file_location(f"script_{name}", ROOT / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def no_execute(monkeypatch):
    def refuse(plan):
        raise AssertionError("execute() reached: the error should have come first")

    monkeypatch.setattr(experiment, "execute", refuse)


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("full") / "run"
    summary = run_main(TINY + ["--run_dir", str(run_dir)])
    return run_dir, summary


def test_every_config_field_has_a_flag():
    parser = flags.parser_for("point", 100)
    options = {s for action in parser._actions for s in action.option_strings}
    missing = [f.name for f in dataclasses.fields(CERLConfig) if f"--{f.name}" not in options]
    assert not missing
    assert "default: 0.9,0.99,0.997,0.9995" in parser.format_help()


def test_flags_parse_into_the_config():
    parser = flags.parser_for("point", 100)
    args = parser.parse_args(["--gammas", "0.5,0.9", "--bootstrap_truncation", "false", "--hidden_sizes", "8,8",
                              "--pop_size", "6", "--mutation_rule", "literal"])
    assert flags.config_from_args(args) == CERLConfig(
        gammas=(0.5, 0.9), bootstrap_truncation=False, hidden_sizes=(8, 8), pop_size=6, mutation_rule="literal")
    assert flags.config_from_args(parser.parse_args(["--bootstrap_truncation", "TRUE"])).bootstrap_truncation
    assert flags.config_from_args(parser.parse_args([])) == CERLConfig()


def test_presets_baselines_and_explicit_flags(tmp_path):
    hopper = load_script("hopper")
    parser = flags.parser_for("hopper", 1_500_000, presets=[hopper.MOTIVATING])
    plan = experiment.prepare(parser.parse_args(["--small", "--motivating", "--pop_size", "6",
                                                 "--run_dir", str(tmp_path / "a")]))
    assert (plan.config.gammas, plan.config.pop_size, plan.config.hidden_sizes) == ((0.0, 1.0), 6, (32, 32))
    assert (plan.total_steps, plan.seeds, plan.backend) == (5_000, (2018,), "mjx")
    plan = experiment.prepare(parser.parse_args(["--motivating", "--run_dir", str(tmp_path / "b")]))
    assert (plan.total_steps, plan.seeds, plan.config.gammas) == (5_000_000, flags.DEFAULT_SEEDS, (0.0, 1.0))
    assert not plan.config.bootstrap_truncation  # gamma 1 learns the episode's return, as in the original
    plan = experiment.prepare(parser.parse_args(["--motivating", "--algo", "td3", "--baseline_gamma", "1",
                                                 "--run_dir", str(tmp_path / "b1")]))
    assert (plan.config.gammas, plan.config.bootstrap_truncation, plan.total_steps) == ((1.0,), False, 5_000_000)
    plan = experiment.prepare(parser.parse_args(["--motivating", "--bootstrap_truncation", "true",
                                                 "--run_dir", str(tmp_path / "bt")]))
    assert plan.config.bootstrap_truncation  # an explicit flag wins
    plan = experiment.prepare(parser.parse_args(["--algo", "td3", "--baseline_gamma", "0.98",
                                                 "--run_dir", str(tmp_path / "c")]))
    assert (plan.config.pop_size, plan.config.gammas, plan.config.rollout_size) == (0, (0.98,), 1)
    plan = experiment.prepare(parser.parse_args(["--algo", "td3", "--td3_episodes", "10",
                                                 "--run_dir", str(tmp_path / "c10")]))
    assert (plan.config.rollout_size, plan.record()["td3_episodes"]) == (10, 10)
    # Non-finite physics steps are left out by default on brax's backends, kept (and stop the run) on point.
    assert plan.config.drop_nonfinite_transitions
    plan = experiment.prepare(parser.parse_args(["--drop_nonfinite_transitions", "false",
                                                 "--run_dir", str(tmp_path / "d")]))
    assert not plan.config.drop_nonfinite_transitions
    plan = experiment.prepare(flags.parser_for("point", 100).parse_args(["--run_dir", str(tmp_path / "e")]))
    assert not plan.config.drop_nonfinite_transitions
    swimmer = flags.parser_for("swimmer", 100).parse_args(["--run_dir", str(tmp_path / "f")])
    assert experiment.prepare(swimmer).config.drop_nonfinite_transitions  # the generalized backend
    assert not any(tmp_path.iterdir())  # preparing creates nothing


@pytest.mark.parametrize("argv, named", [
    (["--mut_prob", "2"], "mut_prob"),
    (["--update_order", "before_rollouts"], "update_order"),
    (["--bootstrap_truncation", "maybe"], "--bootstrap_truncation"),
    (["--pop_size", "4", "--gammas", "0.9,0.99,0.999,0.9999"], "pop_size"),
    (["--sweep", "tau=0.1,0.2"], "tau"),
    (["--sweep", "gammas=0.9:0.99"], "gammas"),
    (["--backend", "mjx"], "backend"),
    (["--total_steps", "0"], "total_steps"),
    (["--seeds", "1,2,1"], "seeds lists 1"),
    (["--sweep", "ucb_c=0,5,0"], "ucb_c lists 0.0"),
    (["--baseline_gamma", "0.9"], "--baseline_gamma"),
    (["--algo", "ea", "--baseline_gamma", "0.9"], "--baseline_gamma"),
    (["--total_steps", "2147483000"], "int32"),  # past what an int32 counter holds once a generation runs over
    (["--stop_after", "0"], "stop_after"),
    (["--algo", "td3", "--td3_episodes", "0"], "td3_episodes"),
    (["--td3_episodes", "4"], "td3_episodes"),
    (["--coordinator", "localhost:1234"], "--num_processes"),
    (["--coordinator", "localhost:1234", "--num_processes", "2", "--process_id", "2"], "process_id"),
])
def test_bad_values_are_usage_errors_before_compiling(argv, named, tmp_path, capsys, no_execute):
    with pytest.raises(SystemExit) as exit_info:
        run_main(argv + ["--run_dir", str(tmp_path / "run")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "error:" in err and named in err
    assert not (tmp_path / "run").exists()


def test_an_unwritable_compilation_cache_is_a_usage_error_where_named_and_none_by_default(tmp_path, capsys,
                                                                                         no_execute, monkeypatch):
    unwritable = tmp_path / "a_file" / "xla"  # below a file: no folder can be made there
    unwritable.parent.write_text("")
    with pytest.raises(SystemExit) as exit_info:
        run_main(["--run_dir", str(tmp_path / "run"), "--compilation_cache", str(unwritable)])
    assert exit_info.value.code == 2 and "--compilation_cache" in capsys.readouterr().err
    monkeypatch.setenv("CERL_JAX_COMPILATION_CACHE", str(unwritable))
    with pytest.raises(xla_setup.UsageError, match=r"^\$CERL_JAX_COMPILATION_CACHE=.*cannot keep"):
        xla_setup.use_compilation_cache(None)
    monkeypatch.delenv("CERL_JAX_COMPILATION_CACHE")
    monkeypatch.setattr(xla_setup, "DEFAULT_COMPILATION_CACHE", str(unwritable))
    try:
        with pytest.warns(UserWarning, match="not kept"):
            assert xla_setup.use_compilation_cache(None) is None
        assert jax.config.jax_compilation_cache_dir is None
    finally:
        monkeypatch.undo()
        xla_setup.use_compilation_cache(None)  # back to the suite's folder
    assert jax.config.jax_compilation_cache_dir == os.environ["CERL_JAX_COMPILATION_CACHE"]


def test_run_folder_contents(full_run):
    run_dir, summary = full_run
    record = json.loads((run_dir / "config.json").read_text())
    assert record["config"]["hidden_sizes"] == [16] and record["config"]["gammas"] == [0.9, 0.99]
    assert (record["task"], record["backend"], record["algo"], record["total_steps"]) == ("point", "jax", "cerl",
                                                                                        BUDGET)
    rows = read_rows(run_dir)
    generations = max(int(r["generation"]) for r in rows)
    assert {"learner_value_0", "learner_value_1", "critic_loss_1", "champion_score"} <= set(rows[0])
    own = []  # each member's generations: it stops at the first generation that reaches the budget
    for member in range(4):
        mine = [r for r in rows if int(r["member"]) == member]
        steps = [int(r["env_steps"]) for r in mine]
        own.append(len(mine))
        assert [int(r["generation"]) for r in mine] == list(range(1, len(mine) + 1))
        assert steps == sorted(steps) and steps[-1] == summary["members"][member]["env_steps"]
        assert steps[-1] >= BUDGET > steps[-2]
        assert summary["members"][member]["generations"] == len(mine)
    assert len(set(own)) > 1 and max(own) == generations and len(rows) == sum(own)

    events = scalar_events(run_dir / "tb")
    assert {("champion_score/m3_seed2_ucb_c5.0", g) for g in range(1, own[3] + 1)} <= events
    assert not {("champion_score/m3_seed2_ucb_c5.0", g) for g in range(own[3] + 1, generations + 1)} & events

    champion = flax.serialization.msgpack_restore((run_dir / "best_champion.msgpack").read_bytes())
    assert champion["score"] == pytest.approx(summary["best_score"])
    assert champion["score"] == max(np.float32(r["champion_score"]) for r in rows)
    assert champion["actor"]["params"]["Dense_0"]["kernel"].shape == (4, 16)
    assert json.loads((run_dir / "summary.json").read_text())["best_member"] == summary["best_member"]

    steps_kept = sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit())
    assert len(steps_kept) == 2 and steps_kept[-1] == generations


def test_sweep_members_and_columns(full_run):
    run_dir, _ = full_run
    rows = read_rows(run_dir)
    assert [(r["member"], r["seed"], r["ucb_c"]) for r in rows[:4]] == [
        ("0", "1", "0.0"), ("1", "1", "5.0"), ("2", "2", "0.0"), ("3", "2", "5.0")]
    assert json.loads((run_dir / "config.json").read_text())["members"] == [
        {"seed": 1, "ucb_c": 0.0}, {"seed": 1, "ucb_c": 5.0}, {"seed": 2, "ucb_c": 0.0}, {"seed": 2, "ucb_c": 5.0}]
    # The first generation depends on the seed only (ucb_c first acts on the next allocation).
    strip = lambda r: {k: v for k, v in r.items() if k not in ("member", "ucb_c")}
    assert strip(rows[0]) == strip(rows[1]) and strip(rows[0]) != strip(rows[2])


def test_resume_reproduces_the_uninterrupted_run(full_run, tmp_path, monkeypatch, request):
    full_dir, _ = full_run
    run_dir, cache = tmp_path / "run", tmp_path / "compiled"
    monkeypatch.setattr(experiment, "_PROGRAMS", {})  # compile here, not reuse the fixture's program
    # Every program is kept, however fast it compiled: one near the suite's threshold is kept in one run only.
    min_compile_s = jax.config.jax_persistent_cache_min_compile_time_secs
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    request.addfinalizer(lambda: jax.config.update("jax_persistent_cache_min_compile_time_secs", min_compile_s))
    run_main(TINY + ["--run_dir", str(run_dir), "--compilation_cache", str(cache)], total_steps=500)
    assert any(cache.iterdir())  # the resumed run loads the compiled generation instead of compiling it
    # Crash after the latest checkpoint: its folder is lost and metrics.csv ends in a torn row.
    kept = sorted((p for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit()), key=lambda p: int(p.name))
    assert len(kept) == 2
    shutil.rmtree(kept[-1])
    with open(run_dir / "metrics.csv", "a") as file:
        file.write("0,1,0.0,99,12")
    with open(run_dir / "timing.csv", "a") as file:
        file.write("99,1")
    experiment._PROGRAMS.clear()  # as a new process: the generation comes from the compilation cache
    compiled = sorted(p.name for p in cache.iterdir())
    record = json.loads((run_dir / "config.json").read_text())
    older = dict(record["code"][0], version="0.0.1")
    record["code"] = [older]  # as if an older version had started the run
    (run_dir / "config.json").write_text(json.dumps(record))
    try:
        summary = run_main(["--resume", str(run_dir), "--total_steps", str(BUDGET), "--compilation_cache", str(cache)])
    finally:
        xla_setup.use_compilation_cache(None)  # back to the suite's folder
    # The budget is an argument of the compiled generation: the larger one needed no second program.
    assert sorted(p.name for p in cache.iterdir()) == compiled
    # Members that held at the first budget carry on from where they were: the same rows, in another order.
    by_member = lambda path: sorted(path.read_text().splitlines(), key=lambda line: line.split(",")[:1])
    assert by_member(run_dir / "metrics.csv") == by_member(full_dir / "metrics.csv")
    assert json.loads((run_dir / "config.json").read_text())["total_steps"] == BUDGET
    assert not (run_dir / "corrupt_checkpoints").exists()  # the lost checkpoint was gone, none was damaged
    current = json.loads(json.dumps(experiment.code_record()))
    assert json.loads((run_dir / "config.json").read_text())["code"] == [older, current]  # every version that ran it
    assert summary["best_score"] == json.loads((full_dir / "summary.json").read_text())["best_score"]
    assert ((run_dir / "best_champion.msgpack").read_bytes() == (full_dir / "best_champion.msgpack").read_bytes())
    # timing.csv: one row per generation, the run's wall-clock rising across the resume.
    with open(run_dir / "timing.csv", newline="") as file:
        timing = list(csv.DictReader(file))
    last_generation = max(int(r["generation"]) for r in read_rows(run_dir))
    assert [int(r["generation"]) for r in timing] == list(range(1, last_generation + 1))
    elapsed = [float(r["elapsed_s"]) for r in timing]
    assert elapsed[0] > 0 and all(b > a for a, b in zip(elapsed, elapsed[1:]))
    assert summary["run_wall_clock_s"] > summary["wall_clock_s"] > 0


def test_stop_after_checkpoints_early_and_a_spread_run_resumes_to_the_same_results(full_run, tmp_path, capsys):
    full_dir, full_summary = full_run
    run_dir = tmp_path / "run"
    # A limit shorter than the compile: the run stops after its first generation, checkpointed. The members
    # are spread over the 4 devices, so the resume restores each member's state onto its own device.
    summary = run_main(TINY + ["--run_dir", str(run_dir), "--stop_after", "1e-6", "--devices", "all"])
    assert not summary["finished"] and full_summary["finished"]
    assert summary["stopped_by"] == "--stop_after" and full_summary["stopped_by"] is None
    assert all(m["generations"] == 1 for m in summary["members"])
    assert "--resume" in capsys.readouterr().out
    assert run_folder.latest_checkpoint(run_dir) == 1
    summary = run_main(["--resume", str(run_dir)])
    assert summary["finished"]
    assert_same_rows(run_dir, full_dir)


@pytest.mark.parametrize("argv, named", [(["--tau", "0.01"], "tau"), (["--seeds", "1"], "seeds"),
                                         (["--sweep", "ucb_c=0,6"], "sweep"), (["--algo", "erl"], "gammas")])
def test_resume_refuses_a_different_run(full_run, argv, named, capsys, no_execute):
    run_dir, _ = full_run
    with pytest.raises(SystemExit):
        run_main(["--resume", str(run_dir)] + argv)
    err = capsys.readouterr().err
    assert "error:" in err and named in err and "differs" in err


def test_a_run_resumed_to_a_larger_budget_reuses_its_compiled_generation(full_run, tmp_path):
    """The budget is an argument of the compiled generation: this process compiled it once, for the first budget."""
    run_dir = tmp_path / "run"
    shutil.copytree(full_run[0], run_dir)
    programs = len(experiment._PROGRAMS)
    summary = run_main(["--resume", str(run_dir), "--total_steps", str(BUDGET + 300)])
    assert summary["compile_s"] == 0.0 and len(experiment._PROGRAMS) == programs
    assert summary["finished"] and min(m["env_steps"] for m in summary["members"]) >= BUDGET + 300


def test_resume_at_budget_adds_nothing(full_run):
    run_dir, summary = full_run
    before = (run_dir / "metrics.csv").read_text()
    assert run_main(TINY + ["--resume", str(run_dir)])["members"] == summary["members"]
    assert (run_dir / "metrics.csv").read_text() == before


def test_plot(full_run, tmp_path):
    plot = load_script("plot")
    grid, mean, half = plot.mean_ci([(np.array([0.0, 10.0]), np.array([0.0, 2.0])),
                                     (np.array([0.0, 10.0]), np.array([2.0, 4.0]))], num_points=3)
    np.testing.assert_allclose(mean, [1.0, 2.0, 3.0])
    np.testing.assert_allclose(half, [12.706, 12.706, 12.706], rtol=1e-6)
    curves = plot.load_curves(full_run[0], "champion_score")
    with open(full_run[0] / "metrics.csv") as file:
        first = [row for row in csv.DictReader(file) if row["member"] == "0"]
    x, y = next(iter(curves.values()))[0]
    np.testing.assert_allclose(x, [float(r["champion_steps"]) for r in first])  # scores sit where selected
    np.testing.assert_allclose(y, [float(r["champion_score"]) for r in first])
    # Untested generations (test_every > 1) hold NaN scores: the curve skips them.
    untested = tmp_path / "untested"
    untested.mkdir()
    shutil.copy(full_run[0] / "config.json", untested / "config.json")
    with open(full_run[0] / "metrics.csv") as src, open(untested / "metrics.csv", "w", newline="") as dst:
        reader = csv.DictReader(src)
        writer = csv.DictWriter(dst, reader.fieldnames, lineterminator="\n")
        writer.writeheader()
        for row in reader:
            writer.writerow(dict(row, champion_score="nan") if int(row["generation"]) % 2 == 0 else row)
    x_kept, y_kept = next(iter(plot.load_curves(untested, "champion_score").values()))[0]
    assert np.all(np.isfinite(y_kept)) and 0 < len(y_kept) < len(y)
    with pytest.raises(SystemExit, match="timing.csv"):  # that copy has no timing.csv
        plot.load_curves(untested, "champion_score", against="time")
    # Against time, each score sits at its generation's wall-clock.
    with open(full_run[0] / "timing.csv", newline="") as file:
        elapsed = {int(r["generation"]): float(r["elapsed_s"]) for r in csv.DictReader(file)}
    x_time, y_time = next(iter(plot.load_curves(full_run[0], "champion_score", against="time").values()))[0]
    np.testing.assert_allclose(x_time, [elapsed[int(r["generation"])] for r in first])
    np.testing.assert_allclose(y_time, y)
    out = tmp_path / "curves.png"
    plot.main([str(full_run[0]), "--out", str(out)])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    plot.main([str(full_run[0]), "--out", str(out), "--against", "time"])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out.unlink()
    plot.main([str(full_run[0]), "--out", str(out), "--metric", "champion_score,learner_test_1"])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    record = json.loads((full_run[0] / "config.json").read_text())
    assert plot.metric_name("learner_test_1", record) == "learner test, gamma 0.99"
    assert plot.metric_name("pop_max", record) == "pop max"
    assert plot.metric_name("learner_test_1", dict(record, sweep=dict(gammas=[[0.9, 0.9], [0.99, 0.99]]))) == \
        "learner test 1"
    with pytest.raises(SystemExit):
        plot.main([str(full_run[0]), "--out", str(out), "--metric", "champion_scor"])
    with pytest.raises(SystemExit):  # not an image format: refused before plotting
        plot.main([str(full_run[0]), "--out", str(tmp_path / "curves.txt")])
    assert not (tmp_path / "curves.txt").exists()
    nested = tmp_path / "figures" / "curves.svg"  # the folder is made
    plot.main([str(full_run[0]), "--out", str(nested)])
    assert nested.read_text().lstrip().startswith("<?xml")
    # The allocation table: each learner's share of all rollouts at the end, from the learner_count columns, a
    # row per swept c (the members of seeds 1 and 2 with c = 0, and those with c = 5).
    rates_by = plot.allocation_rates(full_run[0])
    assert [settings for settings, _ in rates_by] == ["ucb_c=0.0", "ucb_c=5.0"]
    gammas = next(iter(rates_by))[1]
    last = {}
    with open(full_run[0] / "metrics.csv") as file:
        for row in csv.DictReader(file):
            last[int(row["member"])] = [int(row[f"learner_count_{i}"]) for i in range(len(gammas))]
    table = tmp_path / "allocation.md"
    plot.main([str(full_run[0]), "--allocation_table", str(table)])
    lines = table.read_text().splitlines()
    assert lines[0].count("gamma") == len(gammas) and len(lines) == 4
    for (settings, _), rates, line in zip(rates_by, rates_by.values(), lines[2:]):
        members = [i for i, m in enumerate(record["members"]) if f"ucb_c={m['ucb_c']}" == settings]
        expected = np.array([np.array(last[i]) / sum(last[i]) for i in members])
        np.testing.assert_allclose(rates, expected)
        np.testing.assert_allclose(rates.sum(1), 1.0)
        assert f"{settings}, 2 seed(s)" in line and f"{expected.mean(0)[0]:.2f} +- {expected.std(0)[0]:.2f}" in line


def _copy_run(source, target, seeds=None, **config_changes):
    """A copy of a run folder's config.json and metrics.csv with its seeds renamed and config fields changed."""
    target.mkdir()
    record = json.loads((source / "config.json").read_text())
    rename = dict(zip(record["seeds"], seeds or record["seeds"]))
    record["seeds"] = [rename[s] for s in record["seeds"]]
    record["members"] = [dict(m, seed=rename[m["seed"]]) for m in record["members"]]
    record["config"].update(config_changes)
    (target / "config.json").write_text(json.dumps(record))
    with open(source / "metrics.csv") as src, open(target / "metrics.csv", "w", newline="") as dst:
        reader = csv.DictReader(src)
        writer = csv.DictWriter(dst, reader.fieldnames, lineterminator="\n")
        writer.writeheader()
        for row in reader:
            writer.writerow(dict(row, seed=rename[int(row["seed"])]))
    return target


def test_plot_pools_the_seeds_of_folders_with_the_same_settings(full_run, tmp_path, capsys):
    plot = load_script("plot")
    first = full_run[0]
    second = _copy_run(first, tmp_path / "second", seeds=[11, 12])
    runs = [(d, plot.load_curves(d, "champion_score")) for d in (first, second)]
    joined = dict(plot.pooled(runs))
    assert sorted(joined) == ["cerl ucb_c=0.0", "cerl ucb_c=5.0"]
    for label, curves in joined.items():  # each label: the first folder's 2 seeds, then the second's
        assert len(curves) == 4
        for got, expected in zip(curves, runs[0][1][label] + runs[1][1][label]):
            np.testing.assert_array_equal(got[1], expected[1])
    other = _copy_run(first, tmp_path / "other", seeds=[21, 22], tau=0.5)
    with pytest.raises(SystemExit, match="differ in tau"):
        plot.check_poolable([first, other])
    with pytest.raises(SystemExit, match="is in both"):
        plot.check_poolable([first, _copy_run(first, tmp_path / "again")])
    # The run records the code that ran it; folders of other code pool with a warning.
    code = json.loads((first / "config.json").read_text())["code"]
    assert len(code) == 1 and code[0] == json.loads(json.dumps(experiment.code_record()))
    assert len(code[0]["source_sha256"]) == 16 and code[0]["jax"] == jax.__version__
    assert code[0]["device"] == jax.devices()[0].device_kind and code[0]["xla_flags"] == os.environ["XLA_FLAGS"]
    changed = tmp_path / "changed"
    _copy_run(first, changed, seeds=[31, 32])
    record = json.loads((changed / "config.json").read_text())
    record["code"] = [dict(code[0], source_sha256="0" * 16)]
    (changed / "config.json").write_text(json.dumps(record))
    plot.check_poolable([first, changed])
    assert "different source code" in capsys.readouterr().err
    older = _copy_run(first, tmp_path / "older", seeds=[41, 42])  # from a version without one of today's fields
    record = json.loads((older / "config.json").read_text())
    del record["config"]["value_normalisation"]
    (older / "config.json").write_text(json.dumps(record))
    plot.check_poolable([first, older])
    assert "records value_normalisation" in capsys.readouterr().err
    table = tmp_path / "allocation.md"
    out = tmp_path / "pooled.png"
    plot.main([str(first), str(second), "--pool", "--out", str(out), "--allocation_table", str(table)])
    rows = table.read_text().splitlines()[2:]
    assert len(rows) == 2 and "(run + second, ucb_c=0.0, 4 seed(s))" in rows[0] and "ucb_c=5.0, 4 seed(s)" in rows[1]
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert plot.run_label(dict(algo="td3", config=dict(gammas=[0.997]))) == "td3 gamma=0.997"
    assert plot.run_label(dict(algo="td3", td3_episodes=10, config=dict(gammas=[0.9]))) == "td3 gamma=0.9 episodes=10"
    swept = dict(algo="td3", td3_episodes=10, sweep=dict(gammas=[[0.9], [0.99]]), config=dict(gammas=[0.99]))
    assert plot.run_label(swept) == "td3 episodes=10"


def test_plot_names_same_labelled_folders_by_the_settings_they_differ_in(full_run, tmp_path):
    plot = load_script("plot")
    first = full_run[0]
    tau = json.loads((first / "config.json").read_text())["config"]["tau"]
    other = _copy_run(first, tmp_path / "other", tau=0.5, test_every=7)  # the tests' settings name nothing
    names = [name for name, _ in plot.named_curves([first, other], "champion_score")]
    assert names == [f"cerl ucb_c=0.0 tau={tau}", f"cerl ucb_c=5.0 tau={tau}", "cerl ucb_c=0.0 tau=0.5",
                     "cerl ucb_c=5.0 tau=0.5"]
    same = _copy_run(first, tmp_path / "same", seeds=[11, 12], test_every=7)  # no trained setting differs
    names = [name for name, _ in plot.named_curves([first, same], "champion_score")]
    assert names == [f"cerl ucb_c=0.0 ({first.name})", f"cerl ucb_c=5.0 ({first.name})", "cerl ucb_c=0.0 (same)",
                     "cerl ucb_c=5.0 (same)"]
    # Pooled, the folders of the same settings join and the other stays apart, named by its settings.
    pooled = dict(plot.named_curves([first, same, other], "champion_score", pool=True))
    assert sorted(pooled) == [f"cerl ucb_c=0.0 tau={tau}", "cerl ucb_c=0.0 tau=0.5", f"cerl ucb_c=5.0 tau={tau}",
                              "cerl ucb_c=5.0 tau=0.5"]
    assert [len(pooled[f"cerl ucb_c=0.0 tau={t}"]) for t in (tau, 0.5)] == [4, 2]
    rows = plot.allocation_table([first, same, other], pool=True).splitlines()[2:]  # a row per settings and ucb_c
    assert len(rows) == 4 and sum("4 seed(s)" in row for row in rows) == 2
    # A record from before a field existed counts it at its default (the behaviour it kept).
    older = _copy_run(first, tmp_path / "older", seeds=[41, 42])
    record = json.loads((older / "config.json").read_text())
    del record["config"]["tau"]
    (older / "config.json").write_text(json.dumps(record))
    names = [name for name, _ in plot.named_curves([older, other], "champion_score")][::2]
    assert names == [f"cerl ucb_c=0.0 tau={CERLConfig().tau}", "cerl ucb_c=0.0 tau=0.5"]


def test_pooled_allocation_table_keeps_a_sweep_apart_from_unswept_folders(full_run, tmp_path):
    plot = load_script("plot")
    first = full_run[0]  # seeds 1 and 2, swept over ucb_c = 0 and 5
    unswept = _copy_run(first, tmp_path / "unswept", seeds=[21, 22])  # its config as the sweep's base
    record = json.loads((unswept / "config.json").read_text())
    kept = [i for i, m in enumerate(record["members"]) if m["ucb_c"] == 5.0]
    record.update(sweep={}, members=[dict(seed=record["members"][i]["seed"]) for i in kept])
    (unswept / "config.json").write_text(json.dumps(record))
    with open(unswept / "metrics.csv") as file:
        rows = [r for r in csv.DictReader(file) if int(r["member"]) in kept]
    fields = [f for f in rows[0] if f != "ucb_c"]
    with open(unswept / "metrics.csv", "w", newline="") as file:
        writer = csv.DictWriter(file, fields, extrasaction="ignore", lineterminator="\n")
        writer.writeheader()
        writer.writerows(dict(r, member=kept.index(int(r["member"]))) for r in rows)
    rows = plot.allocation_table([first, unswept], pool=True).splitlines()[2:]
    assert len(rows) == 3 and "(unswept, 2 seed(s))" in rows[2]
    assert "ucb_c=0.0, 2 seed(s)" in rows[0] and "ucb_c=5.0, 2 seed(s)" in rows[1]
    alone = plot.allocation_table([unswept]).splitlines()[2]
    assert alone.split("|")[2:] == rows[2].split("|")[2:]  # the same shares as the folder's own table


def test_a_legend_of_long_names_goes_below_the_axis_label(full_run, tmp_path, monkeypatch):
    plot = load_script("plot")
    first = full_run[0]
    other = _copy_run(first, tmp_path / "other", tau=0.5, actor_lr=0.01, critic_lr=0.01, exploration_noise=0.3)
    figures = []
    monkeypatch.setattr(plot.plt, "close", figures.append)  # keeps the drawn figure to measure
    labels = plot.plot([first, other], str(tmp_path / "long.png"))
    assert len(labels) == 4 and max(map(len, labels)) > plot.LEGEND_INSIDE_CHARS
    renderer = figures[0].canvas.get_renderer()
    legend, axis = figures[0].legends[0], figures[0].axes[0]
    assert not axis.get_legend()  # one legend, the figure's
    assert legend.get_window_extent(renderer).y1 < axis.xaxis.label.get_window_extent(renderer).y0


def test_allocation_table_of_a_gamma_sweep_has_a_row_per_gamma_set(tmp_path):
    plot = load_script("plot")
    run_dir = tmp_path / "swept"
    run_dir.mkdir()
    members = [dict(seed=1, gammas=[0.9, 0.99]), dict(seed=1, gammas=[0.5, 0.6]), dict(seed=2, gammas=[0.9, 0.99])]
    (run_dir / "config.json").write_text(json.dumps(dict(task="point", members=members, sweep=dict(
        gammas=[[0.9, 0.99], [0.5, 0.6]]), config=dict(gammas=[0.9, 0.99]))))
    counts = [(3, 1), (1, 1), (1, 3)]  # each member's rollouts per learner at the end
    with open(run_dir / "metrics.csv", "w") as file:
        file.write("member,seed,generation,learner_count_0,learner_count_1\n")
        file.writelines(f"{m},{members[m]['seed']},1,{a},{b}\n" for m, (a, b) in enumerate(counts))
    lines = plot.allocation_table([run_dir]).splitlines()
    assert lines[0] == "| task | learner 0 | learner 1 |" and len(lines) == 4
    assert lines[2] == "| point (swept, gammas 0.9:0.99, 2 seed(s)) | 0.50 +- 0.25 | 0.50 +- 0.25 |"
    assert lines[3] == "| point (swept, gammas 0.5:0.6, 1 seed(s)) | 0.50 | 0.50 |"
    # Only seed 2's member: one row, so the columns name its gammas.
    assert plot.allocation_table([run_dir], seeds={2}).splitlines()[::2] == [
        "| task | gamma 0.9 | gamma 0.99 |", "| point (swept, 1 seed(s)) | 0.25 | 0.75 |"]


def _scores_run(run_dir, scores_by_member, steps_per_generation=100, total_steps=400):
    """A hand-made run folder: member m's generation g (from 1) tests scores_by_member[m][g - 1], selected at
    (g - 1) * steps_per_generation env steps, its generation ending at g * steps_per_generation."""
    run_dir.mkdir()
    members = [dict(seed=m) for m in range(len(scores_by_member))]
    (run_dir / "config.json").write_text(json.dumps(dict(task="point", algo="ea", members=members, sweep={},
                                                         total_steps=total_steps, config=dict(gammas=[]))))
    with open(run_dir / "metrics.csv", "w") as file:
        file.write("member,seed,generation,env_steps,champion_steps,champion_score\n")
        for m, scores in enumerate(scores_by_member):
            file.writelines(f"{m},{m},{g + 1},{(g + 1) * steps_per_generation},{g * steps_per_generation},{s}\n"
                            for g, s in enumerate(scores))
    return run_dir


def test_score_table_gives_mean_and_ci_over_seeds_at_env_steps_and_over_the_last_generations(tmp_path, capsys):
    plot = load_script("plot")
    scores = [[0, 10, 20, 30, 40, 50], [0, 20, 40, 60, 80, 100], [0, 30, "nan", 90, 120, 150]]  # one untested
    run_dir = _scores_run(tmp_path / "run", scores)
    lines = plot.score_table([run_dir], at=[150, 250, 600], last=2).splitlines()
    assert lines[0] == ("| champion score (mean +- 95% CI over seeds) | 150 | 250 | 600 | last 2 tested generations |")
    # At 150 env steps the seeds' curves read 15, 30 and 45 (the third's untested generation is skipped); at
    # 250, 25, 50 and 75; 600 is past every seed's last tested generation (selected at 500).
    at_150 = np.array([15.0, 30.0, 45.0])
    half = 4.303 * at_150.std(ddof=1) / np.sqrt(3)
    last = np.array([45.0, 90.0, 135.0])
    expected = (f"| ea, 3 seed(s) | 30 +- {half:,.0f} | 50 +- {half * 25 / 15:,.0f} | n/a | "
                f"90 +- {4.303 * last.std(ddof=1) / np.sqrt(3):,.0f} |")
    assert lines[2] == expected
    # --until keeps each member's generations up to its first at or past that many env steps.
    until = plot.rows_by_member(run_dir, until=250)
    assert [len(rows) for rows in until.values()] == [3, 3, 3]
    assert [len(rows) for rows in plot.rows_by_member(run_dir, until=10_000).values()] == [6, 6, 6]
    table = tmp_path / "scores.md"
    plot.main([str(run_dir), "--score_table", str(table), "--until", "0.3k", "--last", "1"])
    # Default columns: 10, 25, 50 and 75% of total_steps (40, 100, 200, 300 env steps), seeds up to generation 3.
    rows = table.read_text().splitlines()
    assert rows[0].split(" | ")[1:5] == ["40", "100", "200", "300"]
    # The third seed's last tested champion within them was selected at 100 steps: 200 and 300 are past it.
    assert rows[2] == "| ea, 3 seed(s) | 8 +- 10 | 20 +- 25 | n/a | n/a | 30 +- 25 |"
    # A seed with no tested generation leaves every cell of its curve without a figure.
    never = _scores_run(tmp_path / "never", [[0, 10, 20], ["nan", "nan", "nan"]])
    assert plot.score_table([never], at=[100], last=2).splitlines()[2] == "| ea, 2 seed(s) | n/a | n/a |"
    # The figure draws the tested seeds and says how many; a curve with none is left out with a warning.
    assert plot.plot([never], str(tmp_path / "never.png")) == ["ea, 1 of 2 seeds tested"]
    untested = _scores_run(tmp_path / "untested", [["nan", "nan"], ["nan", "nan"]])
    assert plot.plot([untested], str(tmp_path / "untested.png")) == []
    assert "no seed has a tested generation" in capsys.readouterr().err
    assert plot.parse_steps("1.5M") == 1_500_000 and plot.parse_steps("250k") == 250_000
    # --seeds keeps those seeds' members: seed 1's curve alone reads 30 at 150 env steps, and 90 over its last 2.
    plot.main([str(run_dir), "--score_table", str(table), "--at", "150", "--last", "2", "--seeds", "1"])
    assert table.read_text().splitlines()[2] == "| ea, 1 seed(s) | 30 | 90 |"
    assert plot.plot([run_dir], str(tmp_path / "one.png"), "champion_score,env_steps", seeds={1}) == [
        "ea: champion score, 1 seed(s)", "ea: env steps, 1 seed(s)"]
    for argv, named in ((["--at", "100,x"], "--at 100,x"), (["--until", "-1"], "--until -1"),
                        (["--last", "0"], "--last 0"), (["--seeds", "7"], "holds none of them (its seeds: 0, 1, 2)"),
                        (["--seeds", "1,x"], "--seeds 1,x: not a comma-separated list")):
        with pytest.raises(SystemExit):
            plot.main([str(run_dir), "--score_table", str(table)] + argv)
        assert named in capsys.readouterr().err


def test_window_table_gives_each_seeds_mean_over_its_tested_generations_in_each_window(tmp_path, capsys):
    plot = load_script("plot")
    scores = [[0, 10, 20, 30, 40, 50], [0, 20, 40, 60, 80, 100], [0, 30, "nan", 90, 120, 150]]  # one untested
    run_dir = _scores_run(tmp_path / "run", scores)
    lines = plot.window_table([run_dir], [0, 200, 500, 700]).splitlines()
    assert lines[0].endswith("| 0-200 | 200-500 | 500-700 |")
    # Selected at 0 and 100 env steps: 5, 10 and 15; at 200-400 (the window's end is open): 30, 60 and 105 (the
    # third seed's untested generation at 200 skipped); the last window, closed, holds only the tests at 500.
    first, second, last = np.array([5.0, 10.0, 15.0]), np.array([30.0, 60.0, 105.0]), np.array([50.0, 100.0, 150.0])
    half = lambda v: 4.303 * v.std(ddof=1) / np.sqrt(3)  # noqa: E731
    assert lines[2] == (f"| ea, 3 seed(s) | 10 +- {half(first):,.0f} (6) | 65 +- {half(second):,.0f} (8) | "
                        f"100 +- {half(last):,.0f} (3) |")
    # A window where some seed has no tested generation has no figure.
    assert plot.window_table([run_dir], [600, 700]).splitlines()[2] == "| ea, 3 seed(s) | n/a |"
    table = tmp_path / "windows.md"
    plot.main([str(run_dir), "--window_table", str(table), "--windows", "0,0.2k", "--seeds", "1"])
    # One seed's cell has no interval: 0, 20 and 40 (the last window's end is closed).
    assert table.read_text().splitlines()[2] == "| ea, 1 seed(s) | 20 (3) |"
    for argv, named in ((["--windows", "0,x"], "--windows 0,x: not a comma-separated list"),
                        (["--windows", "200,100"], "each larger than the one before"),
                        (["--windows", "100"], "at least two edges"), ([], "go together")):
        with pytest.raises(SystemExit):
            plot.main([str(run_dir), "--window_table", str(table)] + argv)
        assert named in capsys.readouterr().err
    with pytest.raises(SystemExit):
        plot.main([str(run_dir), "--score_table", str(table), "--windows", "0,100"])
    assert "go together" in capsys.readouterr().err


def test_evaluate_runs_the_saved_champion(full_run, tmp_path, capsys):
    evaluate = load_script("evaluate")
    run_dir, summary = full_run
    task, _, config, saved = evaluate.load_champion(run_dir)
    raw = flax.serialization.msgpack_restore((run_dir / "best_champion.msgpack").read_bytes())
    assert saved["score"] == summary["best_score"] and saved["member"] == summary["best_member"]
    for a, b in zip(jax.tree.leaves(saved["actor"]), jax.tree.leaves(raw["actor"])):  # the saved weights
        np.testing.assert_array_equal(a, b)
    result = evaluate.main([str(run_dir), "--episodes", "3", "--seed", "4"])
    assert "over 3 episodes" in capsys.readouterr().out
    assert len(result["returns"]) == 3 and 1 <= result["mean_length"] <= config.max_episode_steps
    assert result["mean"] == pytest.approx(np.mean(result["returns"]))
    assert evaluate.evaluate(run_dir, 3, seed=4)["returns"] == result["returns"]  # the seed fixes the episodes
    assert evaluate.evaluate(run_dir, 3, seed=5)["returns"] != result["returns"]
    with pytest.raises(SystemExit, match="no best_champion.msgpack"):
        evaluate.load_champion(_copy_run(run_dir, tmp_path / "copy"))
    with pytest.raises(SystemExit):  # a bad solver setting is a usage error, before any episode
        evaluate.main([str(run_dir), "--solver", "iterations=0"])
    assert "--solver: solver option iterations must be an integer >= 1, got 0" in capsys.readouterr().err
    with pytest.raises(ValueError, match="mjx backend only"):  # this run's task steps in pure JAX
        evaluate.main([str(run_dir), "--solver", "iterations=1"])


def test_metric_cells_read_back_to_the_same_float32():
    values = np.random.default_rng(0).standard_normal(1000).astype(np.float32) * np.float32(1e4)
    cells = [run_folder._cell(v) for v in values]
    assert [np.float32(c) for c in cells] == list(values)
    assert max(map(len, cells)) <= 15  # float32's shortest text, not float64's 17 digits
    assert run_folder._cell(np.float32("nan")) == "nan" and run_folder._cell(np.int32(7)) == "7"


def test_metrics_log_leaves_out_a_held_members_repeats_and_nan_scalars(tmp_path):
    @dataclasses.dataclass
    class Metrics:
        generation: np.ndarray
        champion_score: np.ndarray

    log = run_folder.MetricsLog(tmp_path, [dict(seed=1), dict(seed=2)], 0, [0, 0])
    # Member 1 reaches its budget in generation 1 and then holds, repeating it; member 0 goes on.
    log.append(Metrics(np.array([[1, 1], [2, 1], [3, 1]]), np.array([[0.5, np.nan], [1.5, 7.0], [2.5, 7.0]])),
               [1.0, 2.0, 3.0])
    log.sync()
    log.close()
    rows = read_rows(tmp_path)
    assert [(r["member"], r["generation"], r["champion_score"]) for r in rows] == [
        ("0", "1", "0.5"), ("1", "1", "nan"), ("0", "2", "1.5"), ("0", "3", "2.5")]
    assert log.rows == 4
    assert (tmp_path / "timing.csv").read_text() == "generation,elapsed_s\n1,1.000\n2,2.000\n3,3.000\n"
    assert scalar_events(tmp_path / "tb") == {("champion_score/m0_seed1", g) for g in (1, 2, 3)}


def test_metrics_log_goes_on_with_the_columns_of_a_run_begun_with_fewer_metrics(tmp_path):
    @dataclasses.dataclass
    class Before:
        generation: np.ndarray
        champion_score: np.ndarray

    @dataclasses.dataclass
    class After:  # a metric added since, and another order
        generation: np.ndarray
        rollout_steps: np.ndarray
        champion_score: np.ndarray

    members = [dict(seed=1)]
    log = run_folder.MetricsLog(tmp_path, members, 0, [0])
    log.append(Before(np.array([[1]]), np.array([[0.5]])), [1.0])
    log.sync()
    log.close()
    log = run_folder.MetricsLog(tmp_path, members, 1, [1])  # resumed by the newer code
    log.append(After(np.array([[2]]), np.array([[30]]), np.array([[1.5]])), [2.0])
    log.sync()
    log.close()
    assert (tmp_path / "metrics.csv").read_text() == "member,seed,generation,champion_score\n0,1,1,0.5\n0,1,2,1.5\n"
    assert ("rollout_steps/m0_seed1", 2) in scalar_events(tmp_path / "tb")  # TensorBoard has every metric
    Other = dataclasses.make_dataclass("Other", ["generation", "pop_max"])  # lacks a column of the file
    log = run_folder.MetricsLog(tmp_path, members, 2, [2])
    with pytest.raises(RuntimeError, match="other columns"):
        log.append(Other(np.array([[3]]), np.array([[2.0]])), [3.0])
    log.close()


def test_summary_keeps_each_members_last_tested_score():
    scores = np.array([[1.0, np.nan], [np.nan, np.nan], [3.0, np.nan]])
    assert experiment._last_tested(scores, [None, 7.0]) == [3.0, 7.0]


def test_scripts_help():
    # Without the checkout on PYTHONPATH: the scripts find the package themselves.
    paths = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p and pathlib.Path(p).resolve() != ROOT]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(paths))
    names = ["humanoid", "hopper", "swimmer", "halfcheetah", "walker2d", "plot", "evaluate"]
    processes = [subprocess.Popen([sys.executable, f"experiments/{n}.py", "--help"], cwd=ROOT, env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for n in names]
    outputs = {n: p.communicate(timeout=120) for n, p in zip(names, processes)}
    for name, process in zip(names, processes):
        assert process.returncode == 0, outputs[name][1]
        assert "usage:" in outputs[name][0]
    assert "--motivating" in outputs["hopper"][0] and "--tau" in outputs["humanoid"][0]
    assert "--out" in outputs["plot"][0]


def test_nonfinite_values_stop_the_run_and_keep_the_last_good_checkpoint(tmp_path):
    """Learning rates of 1e30 blow the learners up: the run stops naming the source; no bad state is saved."""
    run_dir = tmp_path / "nan"
    argv = TINY[:-8] + ["--seeds", "1", "--checkpoint_every", "1", "--run_dir", str(run_dir),
                        "--actor_lr", "1e30", "--critic_lr", "1e30", "--learning_starts_batches", "20"]
    with pytest.raises(SystemExit, match=r"non-finite values in .*(losses|learners).* at generation (\d+)") as error:
        run_main(argv, total_steps=5000)
    bad_generation = int(__import__("re").search(r"at generation (\d+)", str(error.value)).group(1))
    saved = sorted(int(p.name) for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit())
    assert saved and max(saved) < bad_generation


def test_devices_spread_the_sweep_and_give_the_single_device_results(full_run, tmp_path):
    """--devices 4 runs one of the 4 sweep members on each (host) device; the metrics equal the 1-device run."""
    import jax

    assert len(jax.devices()) == 4, "tests/conftest.py provides 4 CPU devices"
    run_dir, _ = full_run
    spread = tmp_path / "spread"
    run_main(TINY + ["--run_dir", str(spread), "--devices", "all"])
    assert_same_rows(spread, run_dir)
    assert json.loads((spread / "config.json").read_text())["devices"] == 4


def test_several_processes_give_the_single_device_results(full_run, tmp_path):
    """Two processes (two hosts' worth) of 2 CPU devices each, joined by jax.distributed, run the 4 members."""
    import socket

    with socket.socket() as probe:
        probe.bind(("localhost", 0))
        port = probe.getsockname()[1]
    run_dir = tmp_path / "hosts"
    flags = os.environ["XLA_FLAGS"].replace("device_count=4", "device_count=2")
    env = dict(os.environ, XLA_FLAGS=flags, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    code = f"import sys; from cerl_jax.experiment import main; main('point', {BUDGET}, 'test', argv=sys.argv[1:])"
    argv = TINY + ["--run_dir", str(run_dir), "--devices", "all", "--coordinator", f"localhost:{port}",
                   "--num_processes", "2"]
    processes = [subprocess.Popen([sys.executable, "-c", code, *argv, "--process_id", str(i)], cwd=ROOT, env=env,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    outputs = [p.communicate(timeout=600) for p in processes]
    for process, (out, err) in zip(processes, outputs):
        assert process.returncode == 0, err[-2000:]
    assert "best member" in outputs[0][0] and "best member" not in outputs[1][0]  # process 0 alone reports
    assert_same_rows(run_dir, full_run[0])
    assert json.loads((run_dir / "config.json").read_text())["devices"] == 4
    members = json.loads((run_dir / "summary.json").read_text())["members"]
    assert run_folder.latest_checkpoint(run_dir) == max(m["generations"] for m in members)


def test_devices_must_divide_the_sweep(tmp_path, capsys, no_execute):
    with pytest.raises(SystemExit):
        run_main(TINY + ["--run_dir", str(tmp_path / "x"), "--devices", "3"])
    err = capsys.readouterr().err
    assert "--devices" in err and "evenly" in err


def test_states_beyond_the_devices_memory_are_a_usage_error_before_compiling(tmp_path, capsys, monkeypatch):
    import envs
    from cerl_jax import sweep
    config = CERLConfig(hidden_sizes=(16,), pop_size=4, gammas=(0.9, 0.99), batch_size=16, buffer_capacity=2000)
    task = envs.make("point")
    members = sweep.grid(config, [1, 2])
    states = sweep.init(config, task, members)
    total, buffers = sweep.state_bytes(jax.eval_shape(lambda: sweep.init(config, task, members)))
    assert (total, buffers) == sweep.state_bytes(states)  # the shapes count what is allocated
    assert total == sum(x.nbytes for x in jax.tree.leaves(states))
    # Per member: obs and next obs (4 each), action (2) and reward as float32, two end flags, position and size.
    assert buffers == 2 * (2000 * ((4 + 4 + 2 + 1) * 4 + 2) + 2 * 4)
    limit, kind = experiment.device_memory()
    assert limit > 2**20 and kind == "cpu"  # the host's memory
    argv = TINY + ["--run_dir", str(tmp_path / "run")]  # four members
    plan = experiment.prepare(flags.parser_for("point", BUDGET).parse_args(argv))
    four = sweep.state_bytes(sweep.init(plan.config, task, plan.members))[0]
    monkeypatch.setattr(experiment, "device_memory", lambda: (four // 2, "small"))
    compiled = []
    monkeypatch.setattr(experiment, "compile_generations", lambda *args: compiled.append(args))
    with pytest.raises(SystemExit) as exit_info:
        run_main(argv)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "4 member(s)" in err and "--buffer_capacity 2000" in err and "small" in err
    assert not (tmp_path / "run").exists() and not compiled
    plan = experiment.prepare(flags.parser_for("point", BUDGET).parse_args(argv + ["--devices", "2"]))
    assert plan.devices == 2  # two members a device fit


def test_xla_switches_add_their_flags_before_jax_starts(monkeypatch):
    from jax._src import xla_bridge

    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: False)  # as in a fresh process
    monkeypatch.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
    parse = lambda *argv: flags.parser_for("point", 100).parse_args(list(argv))  # noqa: E731
    xla_setup.use_xla_switches(parse())  # by default: concurrent kernels, XLA's own (faster) ops
    assert os.environ["XLA_FLAGS"] == f"--xla_dump_to=/tmp/x {flags.CONCURRENT_KERNELS}"
    xla_setup.use_xla_switches(parse("--concurrent_kernels", "true", "--deterministic_ops", "true"))
    assert os.environ["XLA_FLAGS"] == f"--xla_dump_to=/tmp/x {flags.CONCURRENT_KERNELS} {flags.DETERMINISTIC_OPS}"
    monkeypatch.setenv("XLA_FLAGS", "")
    xla_setup.use_xla_switches(parse("--concurrent_kernels", "false"))
    assert os.environ["XLA_FLAGS"] == ""
    # Another scheduling mode in XLA_FLAGS: kept by default, a usage error where the switch is given.
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_command_buffer_scheduling_mode=LHS")
    xla_setup.use_xla_switches(parse())
    assert os.environ["XLA_FLAGS"] == "--xla_gpu_command_buffer_scheduling_mode=LHS"
    with pytest.raises(flags.UsageError, match="conflicts with XLA_FLAGS.*scheduling_mode=LHS"):
        xla_setup.use_xla_switches(parse("--concurrent_kernels", "true"))
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_deterministic_ops=false")
    with pytest.raises(flags.UsageError, match="--deterministic_ops true conflicts"):
        xla_setup.use_xla_switches(parse("--deterministic_ops", "true"))
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_deterministic_ops")  # a bare boolean flag reads as true
    assert xla_setup.add_xla_flag(flags.DETERMINISTIC_OPS, "--deterministic_ops true")
    # Loop graphs: the script's default (Hopper's on, the others' off) unless given; kept out where XLA_FLAGS
    # sets command buffers otherwise, a usage error there only where given.
    looping = lambda *argv: flags.parser_for("hopper", 100, loop_graphs=True).parse_args(list(argv))  # noqa: E731
    for args, expected in [(looping(), f"{flags.CONCURRENT_KERNELS} {flags.LOOP_GRAPHS}"),
                           (looping("--loop_graphs", "false"), flags.CONCURRENT_KERNELS),
                           (parse(), flags.CONCURRENT_KERNELS),
                           (parse("--loop_graphs", "true"), f"{flags.CONCURRENT_KERNELS} {flags.LOOP_GRAPHS}")]:
        monkeypatch.setenv("XLA_FLAGS", "")
        xla_setup.use_xla_switches(args)
        assert os.environ["XLA_FLAGS"] == expected
    monkeypatch.setenv("XLA_FLAGS", "--xla_gpu_enable_command_buffer=")
    xla_setup.use_xla_switches(looping("--concurrent_kernels", "false"))
    assert os.environ["XLA_FLAGS"] == "--xla_gpu_enable_command_buffer="
    with pytest.raises(flags.UsageError, match="--loop_graphs true conflicts"):
        xla_setup.use_xla_switches(looping("--loop_graphs", "true"))
    # XLA accepts the flags where they do nothing (this CPU), so the switches are safe on any machine.
    env = dict(os.environ, XLA_FLAGS=f"{flags.CONCURRENT_KERNELS} {flags.DETERMINISTIC_OPS} {flags.LOOP_GRAPHS}")
    done = subprocess.run([sys.executable, "-c", "import jax; print(float(jax.numpy.ones(2).sum()))"], env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "2.0", done.stderr


def test_xla_switches_after_jax_started(tmp_path, monkeypatch, capsys):
    jax.numpy.ones(1).block_until_ready()  # this process has started JAX
    monkeypatch.setenv("XLA_FLAGS", "")
    for switch in ("--concurrent_kernels", "--deterministic_ops", "--loop_graphs"):  # given: a usage error first
        with pytest.raises(SystemExit):
            run_main(TINY + ["--run_dir", str(tmp_path / "r"), switch, "true"])
        assert "before JAX has started" in capsys.readouterr().err and not (tmp_path / "r").exists()
    # The default of concurrent kernels cannot take effect any more, so it leaves XLA_FLAGS alone.
    xla_setup.use_xla_switches(flags.parser_for("point", 100).parse_args([]))
    assert os.environ["XLA_FLAGS"] == ""


def test_distinct_buffers_copies_a_leaf_whose_buffer_another_holds():
    shared, other = jax.numpy.arange(4.0), jax.numpy.ones(3)
    tree = dict(a=shared, b=shared, c=other)  # a and b are one buffer: donating the tree would donate it twice
    out = experiment._distinct_buffers(tree)
    pointers = [x.addressable_shards[0].data.unsafe_buffer_pointer() for x in jax.tree.leaves(out)]
    assert len(set(pointers)) == 3 and out["a"] is shared and out["c"] is other
    np.testing.assert_array_equal(out["b"], shared)
