"""What vmapped members cost through lockstep alone: a generation of members run together lasts as long as its
busiest member's, and the group runs until its slowest member has finished.

Fits one member's generation wall-clock as a + b * its env steps (`timing.csv` against `metrics.csv` of a
one-member run), then prices groups of the given runs' members, their generations run together, against one
member alone, and against members that each keep their own generations (out of step). Reads only the run
folders' CSVs, so it needs no accelerator."""
import argparse
import collections
import csv
import itertools
import pathlib

import numpy as np


def member_steps(run_dir, column: str = "generation_steps") -> dict[str, dict[int, int]]:
    """Each member's env steps per generation (or another integer `column`), keyed by 'RUN_DIR:member' (by seed
    in CSVs without a member column); empty where the CSV lacks the column (runs from before `rollout_steps`)."""
    steps = collections.defaultdict(dict)
    with open(pathlib.Path(run_dir) / "metrics.csv", newline="") as file:
        rows = csv.DictReader(file)
        if column not in (rows.fieldnames or ()):
            return {}
        member = "member" if "member" in rows.fieldnames else "seed"
        for row in rows:
            steps[f"{run_dir}:{row[member]}"][int(row["generation"])] = int(row[column])
    return dict(steps)


def generation_seconds(run_dir) -> dict[int, float]:
    """Each generation's wall-clock from `timing.csv`; the first, which holds the compile, is left out."""
    with open(pathlib.Path(run_dir) / "timing.csv", newline="") as file:
        elapsed = {int(row["generation"]): float(row["elapsed_s"]) for row in csv.DictReader(file)}
    return {g: elapsed[g] - elapsed[g - 1] for g in elapsed if g - 1 in elapsed}


def busiest(sequences, generation: int) -> int:
    """The most env steps any member took in `generation` (members already finished count none)."""
    return max(steps.get(generation, 0) for steps in sequences)


def _least_squares(seconds, generations, *sequence_groups) -> tuple[list, float]:
    """Coefficients of the fit of `seconds` over `generations` as a constant plus one term per group of member
    sequences (priced by its busiest member), and the fit's RMS error in seconds."""
    design = np.array([[1.0, *(busiest(group, g) for group in sequence_groups)] for g in generations])
    measured = np.array([seconds[g] for g in generations])
    coefficients, *_ = np.linalg.lstsq(design, measured, rcond=None)
    return [float(x) for x in coefficients], float(np.sqrt(np.mean((design @ coefficients - measured) ** 2)))


def fit_cost(run_dir) -> tuple[float, float]:
    """(a, b): least-squares fit of a generation's seconds as a + b * the busiest member's env steps."""
    seconds = generation_seconds(run_dir)
    (a, b), _ = _least_squares(seconds, sorted(seconds), list(member_steps(run_dir).values()))
    return a, b


def fit_loop_cost(run_dir) -> tuple[float, float, float] | None:
    """(a, b, c): the fit of a generation's seconds as a + b * the busiest member's env steps + c * the longest
    rollout loop's steps, from the CSV's `rollout_steps`; None where the run did not log them."""
    loops = list(member_steps(run_dir, "rollout_steps").values())
    if not loops:
        return None
    seconds = generation_seconds(run_dir)
    (a, b, c), _ = _least_squares(seconds, sorted(seconds), list(member_steps(run_dir).values()), loops)
    return a, b, c


def fit_full_loops(run_dir, min_return: float) -> tuple[float, float, int, float]:
    """(a, b, generations, RMS error) of the fit over the generations whose rollout loop ran to the episode
    limit, taken to be those in which some episode returned at least `min_return`: a is then that loop's cost."""
    names = ("pop_max", "champion_score", "learner_test_", "learner_rollout_return_")
    best = collections.defaultdict(lambda: -np.inf)
    with open(pathlib.Path(run_dir) / "metrics.csv", newline="") as file:
        for row in csv.DictReader(file):
            g = int(row["generation"])
            best[g] = max(best[g], np.nanmax([float(v) for k, v in row.items() if k.startswith(names)]))
    seconds = generation_seconds(run_dir)
    full = [g for g in sorted(seconds) if best[g] >= min_return]
    if len(full) < 2:
        raise SystemExit(f"{run_dir}: {len(full)} generations with a return of {min_return:g} or more; need 2")
    (a, b), error = _least_squares(seconds, full, list(member_steps(run_dir).values()))
    return a, b, len(full), error


def last_generation(sequences) -> int:
    """The last generation any member of `sequences` ran: where a program of them all ends."""
    return max(max(steps) for steps in sequences)


def priced_seconds(sequences, generations, a: float, b: float) -> float:
    """Modelled wall-clock of `generations` of `sequences` run as one program, each priced by its busiest member."""
    return sum(a + b * busiest(sequences, g) for g in generations)


def lockstep_seconds(sequences, a: float, b: float) -> float:
    """Modelled wall-clock of `sequences` run as one program, generation by generation, until all have ended."""
    return priced_seconds(sequences, range(1, last_generation(sequences) + 1), a, b)


def out_of_step_seconds(sequences, a: float, b: float) -> tuple[float, float]:
    """Modelled wall-clock of `sequences` as one program whose members keep their own generations: (at best) the
    slowest member's own seconds, and (at worst) its steps' seconds with the fixed a paid at every member's
    generation, as when each member's generation end stops all of them."""
    best = max(lockstep_seconds([s], a, b) for s in sequences)
    worst = max(b * sum(s.values()) for s in sequences) + a * sum(max(s) for s in sequences)
    return best, worst


def shared_update_cycles(sequences, max_debt: float) -> tuple[float, float]:
    """(total, largest debt left): the update loop's length over a program whose running members share each
    generation's update count (the mean of what they owe), each member's count kept within `max_debt` of what it
    owes and the rest carried as its debt; the vmapped loop runs its busiest member's count. `max_debt` 0 is
    lockstep: Algorithm 2's one update per env step of the generation."""
    debt = np.zeros(len(sequences))
    total = 0.0
    for g in range(1, last_generation(sequences) + 1):
        running = np.array([g in steps for steps in sequences])
        owed = np.array([steps.get(g, 0) for steps in sequences]) + debt
        shared = np.mean(owed[running])
        cycles = np.where(running, np.maximum(np.clip(shared, owed - max_debt, owed + max_debt), 0.0), 0.0)
        total += cycles.max()
        debt = np.where(running, owed - cycles, debt)
    return float(total), float(np.abs(debt).max())


def group_ratios(sequences, size: int, a: float, b: float, price=lockstep_seconds) -> list:
    """Each group of `size` members: its `price` (default: lockstep seconds) over the mean seconds of one member
    alone."""
    alone = np.mean([lockstep_seconds([s], a, b) for s in sequences])
    return [np.divide(price(group, a, b), alone) for group in itertools.combinations(sequences, size)]


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("run_dirs", nargs="+", help="run folders whose members are grouped")
    p.add_argument("--model", required=True, help="a one-member run folder whose timing gives a and b")
    p.add_argument("--sizes", default="2,3,5", help="group sizes to price")
    p.add_argument("--full_loop_return", type=float, metavar="R",
                   help="also fit the model's generations in which some episode returned R or more "
                        "(their rollout loops ran to the episode limit)")
    p.add_argument("--shared_updates", metavar="D1,D2,...",
                   help="also price the updates of all the given runs' members as one program whose members share "
                        "each generation's update count, each owing at most D updates (or running D ahead)")
    args = p.parse_args()
    a, b = fit_cost(args.model)
    print(f"cost model from {args.model}: {a:.3f} s + {b * 1e3:.3f} ms per env step of the busiest member")
    with_loops = fit_loop_cost(args.model)
    if with_loops is not None:
        print("with its rollout loops: {:.3f} s + {:.3f} ms per env step + {:.3f} ms per loop step".format(
            with_loops[0], with_loops[1] * 1e3, with_loops[2] * 1e3))
    if args.full_loop_return is not None:
        full_a, full_b, count, error = fit_full_loops(args.model, args.full_loop_return)
        print(f"its {count} generations with a return of {args.full_loop_return:g} or more: {full_a:.3f} s + "
              f"{full_b * 1e3:.3f} ms per env step (RMS error {error * 1e3:.0f} ms)")
    runs = {run: list(member_steps(run).values()) for run in args.run_dirs}
    sequences = [s for members in runs.values() for s in members]
    print("| members run together | groups | lockstep alone, times one member (mean, min-max) "
          "| out of step, times one member (mean at best - at worst) |")
    print("| --- | --- | --- | --- |")
    for size in (int(n) for n in args.sizes.split(",")):
        if size <= len(sequences):
            r = group_ratios(sequences, size, a, b)
            best, worst = np.mean(group_ratios(sequences, size, a, b, out_of_step_seconds), axis=0)
            print(f"| {size} | {len(r)} | {np.mean(r):.2f} ({min(r):.2f}-{max(r):.2f}) | {best:.2f} - {worst:.2f} |")
    if args.shared_updates:
        member = np.mean([sum(s.values()) for s in sequences])
        print(f"| {len(sequences)} members' updates, debt at most | update cycles, times one member's "
              "| largest debt left |")
        print("| --- | --- | --- |")
        for debt in [0.0] + [float(d) for d in args.shared_updates.split(",")]:
            total, left = shared_update_cycles(sequences, debt)
            print(f"| {debt:,.0f}{' (lockstep)' if debt == 0 else ''} | {total / member:.2f} | {left:,.0f} |")
    for run, members in runs.items():
        if len(members) < 2 or not (pathlib.Path(run) / "timing.csv").exists():
            continue
        seconds = generation_seconds(run)
        if seconds:
            modelled = priced_seconds(members, seconds, a, b)
            print(f"{run}: {len(members)} members measured {sum(seconds.values()):.0f} s against {modelled:.0f} s "
                  f"modelled by lockstep alone ({sum(seconds.values()) / modelled:.2f}x: the vmapped computation)")


if __name__ == "__main__":
    main()
