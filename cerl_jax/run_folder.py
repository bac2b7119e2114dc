"""A run folder's files: metrics.csv, timing.csv, TensorBoard events, the best champion and orbax checkpoints."""
from __future__ import annotations

import csv
import dataclasses
import json
import os
import pathlib
import shutil
import sys

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import tensorboardX

from cerl_jax import distribute


class CheckpointError(RuntimeError):
    """No checkpoint of the run folder to resume can be restored."""


# ---------------------------------------------------------------- files and metrics

def write_atomic(path: pathlib.Path, data: bytes):
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def write_json(path: pathlib.Path, value):
    write_atomic(path, (json.dumps(value, indent=2) + "\n").encode())


def _cell(value) -> str:
    """An integer, or a float as the shortest text that reads back to the same value of its own dtype."""
    value = np.asarray(value)
    return str(value.dtype.type(value)) if np.issubdtype(value.dtype, np.floating) else str(int(value))


def swept_cell(value) -> str:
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


def _header(path: pathlib.Path) -> list:
    """The column names on a CSV file's first line (the rest of the file is not read)."""
    with open(path, newline="") as file:
        return file.readline().rstrip("\n").split(",")


class MetricsLog:
    """metrics.csv (one row per member per generation), timing.csv (one row per generation: the run's
    wall-clock when its metrics reached the host) and TensorBoard scalars (x axis: generation). A member holding
    at its budget repeats its generation number, and those repeats are not written."""

    def __init__(self, run_dir: pathlib.Path, members: list, rows: int, generations, write: bool = True):
        self.path = run_dir / "metrics.csv"
        self.rows = rows
        self.members = members
        self.logged = np.asarray(generations, np.int64).copy()  # each member's last written generation
        generation = int(self.logged.max())
        self.swept = [name for name in members[0] if name != "seed"]
        self.write = write  # False: only count rows (a process other than the one writing the run folder)
        if not write:
            return
        _truncate_rows(self.path, rows)
        self.timing_path = run_dir / "timing.csv"
        if self.timing_path.exists():
            _truncate_rows(self.timing_path, generation)  # one row per generation of the slowest member
        self.timing = open(self.timing_path, "a", newline="")
        if self.timing.tell() == 0:
            self.timing.write("generation,elapsed_s\n")
        # TensorBoard tags keep only [A-Za-z0-9_.-/].
        self.labels = [(f"m{i}_seed{m['seed']}" + "".join(f"_{n}{swept_cell(m[n])}" for n in self.swept))
                       .replace(":", "-") for i, m in enumerate(members)]
        self.file = open(self.path, "a", newline="")
        self.csv = csv.writer(self.file, lineterminator="\n")
        self.header = None  # known from the first metrics
        # On resume, TensorBoard drops the events logged after the checkpoint (generation > `generation`).
        self.tensorboard = tensorboardX.SummaryWriter(str(run_dir / "tb"),
                                                      purge_step=generation + 1 if generation else None)

    def append(self, metrics, elapsed_s):
        """Writes host `metrics` shaped (generations, members, ...) and each generation's `elapsed_s`."""
        generations = np.asarray(metrics.generation)
        if not self.write:
            self.rows += int(self._new_rows(generations).sum())
            return
        columns, lead = dict(metric_columns(metrics)), 2 + len(self.swept)  # lead: member, seed, swept settings
        if self.header is None:
            self.header = ["member", "seed", *self.swept, *columns]
            if self.file.tell() == 0:
                self.csv.writerow(self.header)
            else:  # a run begun by code that logged fewer metrics goes on with its columns
                saved = _header(self.path)
                if saved[:lead] != self.header[:lead] or not set(saved[lead:]) <= set(columns):
                    raise RuntimeError(f"{self.path} has other columns than this run's metrics")
                self.header = saved
        written, scalars = self.header[lead:], list(columns.items())[1:]  # scalars: all but the generation
        last = int(self.logged.max())
        new = self._new_rows(generations)
        for g in range(generations.shape[0]):
            for m in np.flatnonzero(new[g]):
                member = self.members[m]
                self.csv.writerow([m, member["seed"], *(swept_cell(member[n]) for n in self.swept),
                                   *(_cell(columns[name][g, m]) for name in written)])
                for name, values in scalars:
                    if np.isfinite(values[g, m]):  # untested generations' NaN scores are left out
                        self.tensorboard.add_scalar(f"{name}/{self.labels[m]}", float(values[g, m]),
                                                    int(generations[g, m]))
        for g, seconds in zip(generations.max(axis=1), elapsed_s):
            if g > last:
                self.timing.write(f"{int(g)},{float(seconds):.3f}\n")
                last = g
        self.rows += int(new.sum())
        self.file.flush()
        self.timing.flush()

    def _new_rows(self, generations) -> np.ndarray:
        """Which (generation, member) entries of `generations` advance their member; marks them logged."""
        previous = np.vstack([self.logged, generations[:-1]])  # a member's generation never decreases
        self.logged = np.maximum(self.logged, generations.max(axis=0))
        return generations > previous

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
        write_atomic(path, flax.serialization.to_bytes(record))
    return record


# ---------------------------------------------------------------- checkpoints

def checkpoint_manager(run_dir: pathlib.Path, keep: int | None = None, writable: bool = False):
    """The run's checkpoint manager; a writable one first removes unfinished (temporary) checkpoint folders."""
    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=writable, cleanup_tmp_directories=writable)
    return ocp.CheckpointManager((run_dir / "checkpoints").resolve(), options=options)


def latest_checkpoint(run_dir: pathlib.Path) -> int | None:
    if not (run_dir / "checkpoints").is_dir():
        return None
    manager = checkpoint_manager(run_dir)
    try:
        return manager.latest_step()
    finally:
        manager.close()


def _without_empty(tree):
    """`tree` with its zero-size leaves (which orbax cannot save) replaced by None."""
    return jax.tree.map(lambda x: None if x.size == 0 else x, tree)


def save_checkpoint(manager, generation: int, states, progress: dict):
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
    if not steps:
        return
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
    manager, failed = checkpoint_manager(run_dir), []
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

