"""Faults of a run (point task, CPU): SIGKILL or SIGTERM and resume, unfinished or corrupt checkpoints, bad resume
folders."""
import concurrent.futures
import csv
import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time
import types

import pytest

from cerl_jax import experiment, flags

ROOT = pathlib.Path(__file__).resolve().parents[1]
BUDGET = 1200
FLAGS = ["--task", "point", "--max_episode_steps", "25", "--hidden_sizes", "16", "--pop_size", "4",
         "--gammas", "0.9,0.99", "--batch_size", "16", "--buffer_capacity", "2000", "--test_episodes", "2",
         "--rollout_size", "2", "--learning_starts_batches", "2", "--seeds", "1", "--checkpoint_every", "1",
         "--keep_checkpoints", "2", "--total_steps", str(BUDGET)]
TMP_SUFFIX = ".orbax-checkpoint-tmp"  # how orbax names a checkpoint folder it has not finished writing


def run_main(argv):
    return experiment.main("point", BUDGET, "test", argv=argv)


def finished_steps(run_dir: pathlib.Path) -> list:
    folder = run_dir / "checkpoints"
    return sorted(int(p.name) for p in folder.iterdir() if p.name.isdigit()) if folder.is_dir() else []


def unfinished_folders(run_dir: pathlib.Path) -> list:
    return [p.name for p in (run_dir / "checkpoints").iterdir() if TMP_SUFFIX in p.name]


def start_run(run_dir: pathlib.Path, log_path: pathlib.Path, *extra) -> subprocess.Popen:
    """The FLAGS run (plus `extra` flags) as a child process on the CPU, its output in `log_path`."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    with open(log_path, "w") as log:
        return subprocess.Popen([sys.executable, "experiments/humanoid.py", *FLAGS, *extra, "--run_dir", str(run_dir)],
                                cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)


def kill_after_checkpoints(process, run_dir: pathlib.Path, count=2, timeout_s=120.0):
    """SIGKILLs `process` once `run_dir` holds `count` finished checkpoints; the steps seen then, else None."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and process.poll() is None:
        steps = finished_steps(run_dir)
        if len(steps) >= count:
            process.send_signal(signal.SIGKILL)
            process.wait()
            return steps
        time.sleep(0.01)
    process.kill()
    process.wait()
    return None


def biggest_file(folder: pathlib.Path) -> pathlib.Path:
    return max((p for p in folder.rglob("*") if p.is_file()), key=lambda p: p.stat().st_size)


def truncate_half(path: pathlib.Path):
    path.write_bytes(path.read_bytes()[:path.stat().st_size // 2])


def tear_last_row(run_dir: pathlib.Path):
    with open(run_dir / "metrics.csv", "a") as file:
        file.write("0,1,7,12")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """An uninterrupted run (in process) and, side by side, the same run SIGKILLed after two checkpoints."""
    root = tmp_path_factory.mktemp("faults")
    killed, reference = root / "killed", root / "reference"
    process = start_run(killed, root / "killed.log")
    try:
        with concurrent.futures.ThreadPoolExecutor(1) as pool:
            killed_at = pool.submit(kill_after_checkpoints, process, killed)
            summary = run_main(FLAGS + ["--run_dir", str(reference)])
            killed_at = killed_at.result()
    finally:
        process.kill()
    return types.SimpleNamespace(reference=reference, summary=summary, killed=killed, killed_at=killed_at,
                                 returncode=process.returncode, log=root / "killed.log")


def damageable_copy(runs, tmp_path) -> pathlib.Path:
    """A copy of the uninterrupted run folder, to damage and resume."""
    run_dir = tmp_path / "run"
    shutil.copytree(runs.reference, run_dir)
    assert finished_steps(run_dir) == [runs.summary["members"][0]["generations"] - 1,
                                       runs.summary["members"][0]["generations"]]
    return run_dir


def assert_same_run(run_dir: pathlib.Path, reference: pathlib.Path):
    text = (run_dir / "metrics.csv").read_text()
    assert text == (reference / "metrics.csv").read_text()
    with open(run_dir / "metrics.csv", newline="") as file:
        keys = [(row["member"], row["generation"]) for row in csv.DictReader(file)]
    assert len(keys) == len(set(keys))  # no torn or repeated rows
    assert (run_dir / "best_champion.msgpack").read_bytes() == (reference / "best_champion.msgpack").read_bytes()
    assert finished_steps(run_dir) == finished_steps(reference)  # only the last --keep_checkpoints kept
    assert not unfinished_folders(run_dir)


def test_sigkill_then_resume_matches_the_uninterrupted_run(runs):
    assert runs.killed_at, f"not killed after two checkpoints; its output: {runs.log.read_text()[-3000:]}"
    assert runs.returncode == -signal.SIGKILL and not (runs.killed / "summary.json").exists()
    written = (runs.killed / "metrics.csv").read_text().splitlines(keepends=True)
    complete = [line for line in written if line.endswith("\n")]
    assert complete == (runs.reference / "metrics.csv").read_text().splitlines(keepends=True)[:len(complete)]
    summary = run_main(["--resume", str(runs.killed)])
    assert summary["members"] == runs.summary["members"]
    assert_same_run(runs.killed, runs.reference)


def test_sigterm_stops_after_the_generation_with_a_checkpoint_and_resume_matches(runs, tmp_path):
    """SIGTERM (a scheduler's) ends the run at the end of its generation: rows, checkpoint and summary kept."""
    run_dir, log_path = tmp_path / "stopped", tmp_path / "stopped.log"
    # No compilation cache: the signal lands while the child compiles.
    process = start_run(run_dir, log_path, "--checkpoint_every", "1000", "--compilation_cache", "off")
    try:
        deadline = time.monotonic() + 120
        while not (run_dir / "metrics.csv").exists() and process.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(1.0)  # the handler is in place just after the metrics file opens
        process.send_signal(signal.SIGTERM)
        returncode = process.wait(timeout=120)
    finally:
        process.kill()
    output = log_path.read_text()
    assert returncode == 0, output[-3000:]
    assert "SIGTERM" in output and f"--resume {run_dir}" in output
    summary = json.loads((run_dir / "summary.json").read_text())
    generation = summary["members"][0]["generations"]
    assert not summary["finished"] and summary["stopped_by"] == "SIGTERM"
    assert 1 <= generation < runs.summary["members"][0]["generations"]
    assert finished_steps(run_dir) == [generation]  # the stop's own checkpoint: none was due before it
    rows = (run_dir / "metrics.csv").read_text().splitlines(keepends=True)
    assert rows == (runs.reference / "metrics.csv").read_text().splitlines(keepends=True)[:generation + 1]
    summary = run_main(["--resume", str(run_dir)])
    assert summary["members"] == runs.summary["members"]
    assert (run_dir / "metrics.csv").read_text() == (runs.reference / "metrics.csv").read_text()


def test_stop_on_signals_takes_the_first_signal_and_lets_a_second_through():
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal, not as in a worker
    sigterm = signal.getsignal(signal.SIGTERM)
    try:
        with experiment.stop_on_signals() as stop:
            assert stop["reason"] is None
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.1)
            assert stop["reason"] == "SIGINT"
            with pytest.raises(KeyboardInterrupt):
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(5)
            assert stop["reason"] == "SIGINT"
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        assert signal.getsignal(signal.SIGTERM) is sigterm
    finally:
        signal.signal(signal.SIGINT, previous)


def test_an_unfinished_checkpoint_write_is_ignored_and_removed(runs, tmp_path, capsys):
    """A kill while orbax writes the last checkpoint leaves its temporary folder: resume uses the one before."""
    run_dir = damageable_copy(runs, tmp_path)
    last = finished_steps(run_dir)[-1]
    unfinished = run_dir / "checkpoints" / f"{last}{TMP_SUFFIX}"
    (run_dir / "checkpoints" / str(last)).rename(unfinished)
    (unfinished / "commit_success.txt").unlink()
    truncate_half(biggest_file(unfinished))
    tear_last_row(run_dir)
    run_main(["--resume", str(run_dir)])
    assert_same_run(run_dir, runs.reference)
    assert "cannot restore" not in capsys.readouterr().err


def test_a_corrupt_latest_checkpoint_falls_back_to_the_one_before(runs, tmp_path, capsys):
    run_dir = damageable_copy(runs, tmp_path)
    last = finished_steps(run_dir)[-1]
    truncate_half(biggest_file(run_dir / "checkpoints" / str(last) / "state"))
    tear_last_row(run_dir)
    run_main(["--resume", str(run_dir)])
    err = capsys.readouterr().err
    assert f"warning: cannot restore checkpoint {run_dir / 'checkpoints' / str(last)} " in err
    assert (run_dir / "corrupt_checkpoints" / str(last) / "state").is_dir()
    assert_same_run(run_dir, runs.reference)


def test_no_restorable_checkpoint_stops_naming_each(runs, tmp_path, capsys):
    run_dir = damageable_copy(runs, tmp_path)
    before, after = finished_steps(run_dir)
    (run_dir / "checkpoints" / str(before) / "progress" / "metadata").unlink()
    truncate_half(biggest_file(run_dir / "checkpoints" / str(after) / "state"))
    untouched = {name: (run_dir / name).read_bytes() for name in ("metrics.csv", "config.json")}
    with pytest.raises(SystemExit, match="no checkpoint can be restored") as error:
        run_main(["--resume", str(run_dir)])
    for step in (before, after):
        assert str(run_dir / "checkpoints" / str(step)) in str(error.value)
    assert finished_steps(run_dir) == [before, after]  # nothing set aside, nothing started over
    assert {name: (run_dir / name).read_bytes() for name in untouched} == untouched


def test_same_seed_and_config_give_identical_runs(runs, tmp_path):
    run_dir = tmp_path / "again"
    run_main(FLAGS + ["--run_dir", str(run_dir)])
    assert_same_run(run_dir, runs.reference)


@pytest.fixture
def nothing_compiles(monkeypatch):
    def refuse(*args):
        raise AssertionError("reached compiling or running: the usage error should have come first")

    for name in ("execute", "compile_generations", "_restore_target", "_initial_states"):
        monkeypatch.setattr(experiment, name, refuse)


def write_record(run_dir: pathlib.Path, argv: list):
    """config.json of the run that `argv` describes, as a run would leave it."""
    plan = experiment.prepare(flags.parser_for("point", BUDGET).parse_args(argv + ["--run_dir", str(run_dir)]))
    run_dir.mkdir()
    (run_dir / "config.json").write_text(json.dumps(plan.record()))


def record_without(run_dir: pathlib.Path, argv: list, key: str):
    """config.json of an older version that did not record `key`."""
    write_record(run_dir, argv)
    record = json.loads((run_dir / "config.json").read_text())
    del record[key]
    (run_dir / "config.json").write_text(json.dumps(record))


def only_unfinished_checkpoint(run_dir: pathlib.Path):
    write_record(run_dir, FLAGS)
    (run_dir / "checkpoints" / f"3{TMP_SUFFIX}").mkdir(parents=True)


@pytest.mark.parametrize("make, flags, named", [
    (lambda d: None, [], "no such run folder"),
    (lambda d: d.mkdir(), [], "no config.json"),
    (lambda d: (d.mkdir(), (d / "config.json").write_text('{"config": {')), [], "cannot read"),
    (lambda d: (d.mkdir(), (d / "config.json").write_text("[1, 2]")), [], "not a run record"),
    (lambda d: write_record(d, FLAGS), ["--tau", "0.01"], "differs from the saved one in tau"),
    (lambda d: write_record(d, FLAGS), [], "no checkpoint in"),
    (lambda d: record_without(d, FLAGS, "td3_episodes"), [], "no checkpoint in"),  # an older record still resumes
    (lambda d: write_record(d, FLAGS + ["--algo", "td3", "--td3_episodes", "3"]), ["--td3_episodes", "2"],
     "td3_episodes: saved 3, requested 2"),
    (only_unfinished_checkpoint, [], "no checkpoint in"),
])
def test_bad_resume_folders_are_usage_errors_before_compiling(make, flags, named, tmp_path, capsys,
                                                               nothing_compiles):
    run_dir = tmp_path / "run"
    make(run_dir)
    with pytest.raises(SystemExit) as exit_info:
        run_main(flags + ["--resume", str(run_dir)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert f"error: --resume {run_dir}: " in err and named in err
