"""Champion score against env steps or wall-clock (mean and 95% CI over seeds, one curve per run folder), the
score table (mean and 95% CI at given env steps and over the last tested generations), the window table (mean over
the tested generations within env-step windows) and allocation table."""
import argparse
import collections
import csv
import dataclasses
import importlib.util
import json
import os
import pathlib
import sys
import textwrap

import matplotlib
import matplotlib.ticker

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

# Two-sided 95% Student t quantiles for 1..30 degrees of freedom; 1.96 beyond.
T_95 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)

# Curve names longer than this put the legend below the axes.
LEGEND_INSIDE_CHARS = 50
# Settings of the tests alone, which change nothing trained.
TEST_SETTINGS = ("test_episodes", "test_every", "concurrent_test")


def x_column(metric: str) -> str:
    """Test scores are placed at the env steps when the tested actors were selected; the rest at env_steps."""
    return "champion_steps" if metric == "champion_score" or metric.startswith("learner_test") else "env_steps"


def rows_by_member(run_dir: pathlib.Path, until: float | None = None, seeds=None) -> dict:
    """{member: its metrics.csv rows in generation order} of one run folder (only the members of `seeds` if
    given); with `until`, each member's rows up to its first generation at or past `until` env steps (for members
    that ran on past a budget)."""
    members = {}
    with open(run_dir / "metrics.csv", newline="") as file:
        for row in csv.DictReader(file):
            if seeds is None or int(row["seed"]) in seeds:
                members.setdefault(int(row["member"]), []).append(row)
    if until is not None:
        for member, rows in members.items():
            past = [i for i, row in enumerate(rows) if float(row["env_steps"]) >= until]
            members[member] = rows[:past[0] + 1] if past else rows
    return members


def elapsed_by_generation(run_dir: pathlib.Path) -> dict:
    """{generation: the run's wall-clock seconds when its metrics were in} from timing.csv."""
    path = run_dir / "timing.csv"
    if not path.exists():
        raise SystemExit(f"error: {run_dir} holds no timing.csv, which plotting against time needs")
    with open(path, newline="") as file:
        return {int(row["generation"]): float(row["elapsed_s"]) for row in csv.DictReader(file)}


def gammas_swept(record: dict) -> bool:
    """Whether the run's members have gammas of their own (a sweep over them), not the config's."""
    return "gammas" in record.get("sweep", {})


def run_label(record: dict) -> str:
    """The algorithm, with its learner's gamma for the single-learner baselines (td3, erl) and td3's episodes
    per generation where there are several."""
    if record["algo"] in ("td3", "erl"):
        # With swept gammas each member's gamma joins the label as a sweep value.
        label = record["algo"] if gammas_swept(record) else f"{record['algo']} gamma={record['config']['gammas'][0]}"
        episodes = record.get("td3_episodes") or 1
        return label + (f" episodes={episodes}" if record["algo"] == "td3" and episodes > 1 else "")
    return record["algo"]


def swept_settings(record: dict, row: dict, leave_out=()) -> list:
    """A member's swept settings as 'name=value' (e.g. 'ucb_c=5.0'), read from one of its metrics.csv rows."""
    return [f"{name}={row[name]}" for name in record.get("sweep", {}) if name not in leave_out]


def load_curves(run_dir: pathlib.Path, metric: str, against: str = "steps", until: float | None = None,
                seeds=None):
    """{label: [(x, values) per seed]} of one run folder, x in env steps or (`against="time"`) seconds;
    sweep values join the algo in the label; `until` and `seeds` as in `rows_by_member`."""
    record = json.loads((run_dir / "config.json").read_text())
    x, curves = x_column(metric), {}
    elapsed = elapsed_by_generation(run_dir) if against == "time" else None
    for rows in rows_by_member(run_dir, until, seeds).values():
        label = " ".join([run_label(record), *swept_settings(record, rows[0])])
        values = np.array([float(r[metric]) for r in rows])
        if elapsed is None:
            steps = np.array([float(r[x]) for r in rows])
        else:  # a test score counts from the generation that produced it
            steps = np.array([elapsed[int(r["generation"])] for r in rows])
        tested = np.isfinite(values)  # with test_every > 1 the untested generations hold NaN scores
        curves.setdefault(label, []).append((steps[tested], values[tested]))
    return curves


def ci_95(values):
    """Mean and 95% CI half-width (Student t) over the first axis: the seeds; half-width 0 for one seed."""
    values = np.asarray(values, dtype=float)
    n = len(values)
    if n < 2:
        return values.mean(0), np.zeros_like(values[0])
    t = T_95[n - 2] if n - 1 <= len(T_95) else 1.96
    return values.mean(0), t * values.std(0, ddof=1) / np.sqrt(n)


def mean_ci(curves, num_points: int = 200):
    """Common env-step grid, mean and 95% CI half-width of the seeds' curves interpolated onto it."""
    low, high = max(x[0] for x, _ in curves), min(x[-1] for x, _ in curves)
    grid = np.linspace(low, high, num_points) if high > low else np.array([low])
    return (grid, *ci_95(np.stack([np.interp(grid, x, y) for x, y in curves])))


def check_poolable(run_dirs):
    """Raises SystemExit unless the folders ran the same task and config (tests' settings aside), each seed in one
    folder only."""
    records = [(d, json.loads((pathlib.Path(d) / "config.json").read_text())) for d in run_dirs]
    first_dir, first = records[0]
    seen = {}
    for run_dir, record in records:
        for key in ("task", "backend", "algo", "sweep"):
            if record.get(key) != first.get(key):
                raise SystemExit(f"error: --pool: {run_dir} and {first_dir} differ in {key}")
        shared = set(record["config"]) & set(first["config"])
        differ = sorted(n for n in shared - set(TEST_SETTINGS) if record["config"][n] != first["config"][n])
        if differ:
            raise SystemExit(f"error: --pool: {run_dir} and {first_dir} differ in {', '.join(differ)}")
        newer = sorted(set(record["config"]) ^ set(first["config"]))
        if newer:  # fields added since: a field keeps the earlier behaviour at its default
            print(f"warning: --pool: only one of {run_dir} and {first_dir} records {', '.join(newer)}; "
                  f"pooling them as if the other ran with the default", file=sys.stderr)
        sources = {c.get("source_sha256") for c in record.get("code", [])} ^ {
            c.get("source_sha256") for c in first.get("code", [])}
        if sources:
            print(f"warning: --pool: {run_dir} and {first_dir} ran different source code "
                  f"(config.json's code records); pooling them anyway", file=sys.stderr)
        for member in record["members"]:
            member_key = json.dumps(member, sort_keys=True)
            if member_key in seen:
                raise SystemExit(f"error: --pool: {member} is in both {seen[member_key]} and {run_dir}")
            seen[member_key] = run_dir


def pooled(runs):
    """[(name, curves)] with the curves of one name (label and differing settings, `setting_names`) over all
    folders joined (checked by check_poolable)."""
    names = setting_names(runs)
    joined, folders = {}, {}
    for run_dir, curves_by_label in runs:
        for label, curves in curves_by_label.items():
            joined.setdefault(names[run_dir, label], []).extend(curves)
            folders.setdefault(names[run_dir, label], []).append(run_dir)
    for run_dirs in folders.values():
        check_poolable(run_dirs)
    return list(joined.items())


def metric_name(metric: str, record: dict) -> str:
    """A readable name of a metrics.csv column: learner_test_2 -> 'learner test, gamma 0.997'."""
    stem, _, index = metric.rpartition("_")
    gammas = () if gammas_swept(record) else record["config"]["gammas"]  # swept: a column's learner has no one gamma
    if stem.startswith("learner_") and index.isdigit() and int(index) < len(gammas):
        return f"{stem.replace('_', ' ')}, gamma {gammas[int(index)]}"
    return metric.replace("_", " ")


def named_curves(run_dirs, metric: str, against: str = "steps", pool: bool = False, until: float | None = None,
                 seeds=None):
    """[(name, curves)] of every run folder's labels, named as in `setting_names`; folders of the same name get
    their folder's name too, unless `pool` joins their seeds into one curve."""
    runs = [(pathlib.Path(d), load_curves(pathlib.Path(d), metric, against, until, seeds)) for d in run_dirs]
    if pool:
        return pooled(runs)
    names = setting_names(runs)
    counts = collections.Counter(names.values())
    return [(names[d, label] + (f" ({d.name})" if counts[names[d, label]] > 1 else ""), curves)
            for d, curves_by_label in runs for label, curves in curves_by_label.items()]


def setting_names(runs) -> dict:
    """{(folder, label): name}: the label, and for a label that several folders share, the trained settings in
    which those folders differ (e.g. 'td3 gamma=0.99 episodes=10 noisy_action_clip=sigmoid_space')."""
    records = {run_dir: json.loads((run_dir / "config.json").read_text()) for run_dir, _ in runs}
    folders = {}
    for run_dir, curves_by_label in runs:
        for label in curves_by_label:
            folders.setdefault(label, []).append(run_dir)
    names = {}
    for label, dirs in folders.items():
        for run_dir, settings in zip(dirs, differing_settings([records[d] for d in dirs])):
            names[run_dir, label] = " ".join([label, *settings])
    return names


def differing_settings(records) -> list:
    """Each record's 'name=value' of the config fields whose values differ, tests' settings left out; a field that
    an older record lacks counts at its default, which keeps the earlier behaviour."""
    fields = set.union(*(set(r["config"]) for r in records)) - set(TEST_SETTINGS)
    defaults = config_defaults() if any(fields - set(r["config"]) for r in records) else {}
    configs = [{n: r["config"].get(n, defaults.get(n)) for n in fields} for r in records]
    differ = sorted(n for n in fields if len({json.dumps(c[n]) for c in configs}) > 1)
    return [[f"{n}={c[n]}" for n in differ] for c in configs]


def config_defaults() -> dict:
    """{field: default} of CERLConfig, as config.json records them."""
    if importlib.util.find_spec("cerl_jax") is None:  # run from a checkout without installing
        sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from cerl_jax.config import CERLConfig
    return json.loads(json.dumps({f.name: f.default for f in dataclasses.fields(CERLConfig)}))


def plot(run_dirs, out: str, metric: str = "champion_score", against: str = "steps", pool: bool = False,
         until: float | None = None, seeds=None):
    """Draws every run folder's curves of each comma-separated `metric` into `out` (curves named as in
    `named_curves`), each the mean and 95% CI of its seeds with a tested generation; returns their labels."""
    metrics = metric.split(",")
    records = {pathlib.Path(d): json.loads((pathlib.Path(d) / "config.json").read_text()) for d in run_dirs}
    tasks = sorted({record["task"] for record in records.values()})
    figure, axis = plt.subplots(figsize=(7, 4.5))
    labels, lines = [], []
    for column in metrics:
        named = named_curves(records, column, against, pool, until, seeds)
        suffix = f": {metric_name(column, next(iter(records.values())))}" if len(metrics) > 1 else ""
        for name, curves in named:
            tested = [(x, y) for x, y in curves if len(x)]  # a seed with no tested generation has no curve
            if not tested:
                print(f"warning: {name}{suffix}: no seed has a tested generation; not drawn", file=sys.stderr)
                continue
            counted = f"{len(tested)} of {len(curves)} seeds tested" if len(tested) < len(curves) else \
                f"{len(curves)} seed(s)"
            grid, mean, half = mean_ci(tested)
            labels.append(f"{name}{suffix}, {counted}")
            line, = axis.plot(grid, mean, label=labels[-1])
            lines.append(line)
            axis.fill_between(grid, mean - half, mean + half, color=line.get_color(), alpha=0.2)
    axis.set_xlabel("environment steps" if against == "steps" else "wall-clock seconds (compile included)")
    axis.set_ylabel(metric_name(metrics[0], next(iter(records.values()))) if len(metrics) == 1 else "score")
    axis.set_title(", ".join(tasks))
    if against == "steps":
        axis.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda x, _: steps_label(x)))
    axis.grid(alpha=0.3)
    if labels and max(map(len, labels)) > LEGEND_INSIDE_CHARS:  # long names (differing settings) go below the axes
        figure.set_layout_engine("constrained")  # which keeps the legend clear of the axis label
        figure.legend(lines, [textwrap.fill(label, 90) for label in labels], fontsize="small",
                      loc="outside lower center")
    else:
        if labels:
            axis.legend(fontsize="small")
        figure.tight_layout()
    figure.savefig(out, dpi=120, bbox_inches="tight")
    plt.close(figure)
    return labels


def steps_label(steps: float) -> str:
    """1000000 -> '1M', 250000 -> '250k', 1500000 -> '1.5M'."""
    for size, suffix in ((1e6, "M"), (1e3, "k")):
        if steps >= size:
            return f"{steps / size:g}{suffix}"
    return f"{steps:g}"


def mean_ci_cell(mean: float, half: float, seeds: int) -> str:
    """A table cell '1,234 +- 56', or '1,234' for one seed."""
    return f"{mean:,.0f}" + (f" +- {half:,.0f}" if seeds > 1 else "")


def score_table(run_dirs, at, last: int = 10, metric: str = "champion_score", pool: bool = False,
                until: float | None = None, seeds=None) -> str:
    """Markdown table: per curve, the mean +- 95% CI over seeds of `metric` interpolated at each env-step count
    of `at` (n/a past a seed's last tested generation), and of each seed's mean over its last `last` tested
    generations."""
    record = json.loads((pathlib.Path(run_dirs[0]) / "config.json").read_text())
    lines = [f"| {metric_name(metric, record)} (mean +- 95% CI over seeds) | "
             + " | ".join(steps_label(a) for a in at) + f" | last {last} tested generations |",
             "| --- |" + " --- |" * (len(at) + 1)]
    for name, curves in named_curves(run_dirs, metric, "steps", pool, until, seeds):
        untested = any(len(x) == 0 for x, _ in curves)  # a seed with no tested generation has no figure
        cells = []
        for a in at:
            if untested or any(a < x[0] or a > x[-1] for x, _ in curves):
                cells.append("n/a")
            else:
                cells.append(mean_ci_cell(*ci_95([np.interp(a, x, y) for x, y in curves]), len(curves)))
        cells.append("n/a" if untested else mean_ci_cell(*ci_95([y[-last:].mean() for _, y in curves]), len(curves)))
        lines.append(f"| {name}, {len(curves)} seed(s) | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def window_table(run_dirs, edges, metric: str = "champion_score", pool: bool = False, until: float | None = None,
                 seeds=None) -> str:
    """Markdown table: per curve and env-step window [edges[i], edges[i + 1]) (the last one closed), the mean +-
    95% CI over seeds of each seed's mean `metric` over its tested generations in the window, and (in brackets)
    how many generations that is over all seeds; n/a where a seed has none there."""
    record = json.loads((pathlib.Path(run_dirs[0]) / "config.json").read_text())
    windows = list(zip(edges[:-1], edges[1:]))
    lines = [f"| mean {metric_name(metric, record)} over the tested generations in these env-step windows (mean +- "
             f"95% CI over seeds; generations, all seeds) | "
             + " | ".join(f"{steps_label(lo)}-{steps_label(hi)}" for lo, hi in windows) + " |",
             "| --- |" + " --- |" * len(windows)]
    for name, curves in named_curves(run_dirs, metric, "steps", pool, until, seeds):
        cells = []
        for index, (lo, hi) in enumerate(windows):
            last = index == len(windows) - 1
            inside = [y[(x >= lo) & ((x <= hi) if last else (x < hi))] for x, y in curves]
            if any(len(values) == 0 for values in inside):
                cells.append("n/a")
                continue
            cell = mean_ci_cell(*ci_95([values.mean() for values in inside]), len(curves))
            cells.append(f"{cell} ({sum(map(len, inside))})")
        lines.append(f"| {name}, {len(curves)} seed(s) | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def allocation_rates(run_dir: pathlib.Path, until: float | None = None, seeds=None):
    """{(swept settings, gammas): per-seed cumulative allocation rates}: each learner's share of all rollouts at
    the run's end (or at `until`, as in `rows_by_member`), the members grouped by their swept settings other
    than gammas (as 'ucb_c=5.0', '' unless swept) and their learners' gammas; `seeds` as in `rows_by_member`."""
    record = json.loads((run_dir / "config.json").read_text())
    groups, rows = {}, rows_by_member(run_dir, until, seeds)
    for index, member in enumerate(record["members"]):
        if index not in rows:
            continue
        gammas = tuple(member.get("gammas", record["config"]["gammas"]))
        settings = " ".join(swept_settings(record, rows[index][0], leave_out=("gammas",)))
        counts = np.array([float(rows[index][-1][f"learner_count_{i}"]) for i in range(len(gammas))])
        groups.setdefault((settings, gammas), []).append(counts / max(counts.sum(), 1))
    return {key: np.array(rates) for key, rates in groups.items()}


def allocation_table(run_dirs, pool: bool = False, until: float | None = None, seeds=None) -> str:
    """Markdown table (the paper's Table 1): mean +- std over seeds (no std for one seed) of each learner's share;
    with `pool`, one row per task, algorithm and settings over all its folders (a sweep's folders apart from the
    others). Columns name the gammas when every row has the same; otherwise they are learner indices and each row
    names its gammas."""
    groups = [[pathlib.Path(d)] for d in run_dirs]
    if pool:  # one row per task, algorithm and settings
        records = {d: json.loads((d / "config.json").read_text()) for d in map(pathlib.Path, run_dirs)}
        names = setting_names([(d, {run_label(record): None}) for d, record in records.items()])
        by_kind = {}
        for run_dir, record in records.items():
            sweep = json.dumps(record.get("sweep") or {}, sort_keys=True)
            by_kind.setdefault((record["task"], names[run_dir, run_label(record)], sweep), []).append(run_dir)
        groups = list(by_kind.values())
        for folders in groups:
            check_poolable(folders)
    rows = []  # (task, folders, swept settings, gammas, rates)
    for folders in groups:
        joined = {}
        for run_dir in folders:
            for key, rates in allocation_rates(run_dir, until, seeds).items():
                joined.setdefault(key, []).append(rates)
        task = json.loads((folders[0] / "config.json").read_text())["task"]
        rows += [(task, folders, settings, g, np.concatenate(r)) for (settings, g), r in joined.items() if g]
    if not rows:
        return "\n"
    same = len({gammas for *_, gammas, _ in rows}) == 1
    width = max(len(gammas) for *_, gammas, _ in rows)
    names = [f"gamma {g}" for g in rows[0][3]] if same else [f"learner {i}" for i in range(width)]
    lines = ["| task | " + " | ".join(names) + " |", "| --- |" + " --- |" * width]
    for task, folders, settings, gammas, rates in rows:
        cells = [f"{m:.2f}" + (f" +- {s:.2f}" if len(rates) > 1 else "") for m, s in zip(rates.mean(0), rates.std(0))]
        cells += [""] * (width - len(gammas))
        where = " + ".join(d.name for d in folders) + (f", {settings}" if settings else "") + (
            "" if same else ", gammas " + ":".join(map(str, gammas)))
        lines.append(f"| {task} ({where}, {len(rates)} seed(s)) | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def parse_steps(text: str, allow_zero: bool = False) -> float:
    """'250k' -> 250000.0, '1.5M' -> 1500000.0, '20000' -> 20000.0; ValueError otherwise or if not positive (or,
    with `allow_zero`, negative)."""
    scale = {"k": 1e3, "m": 1e6}.get(text[-1:].lower(), 1.0)
    steps = float(text[:-1] if scale != 1.0 else text)
    if not (steps >= 0 if allow_zero else steps > 0):
        raise ValueError(text)
    return steps * scale


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run folders written by the experiments")
    parser.add_argument("--out", metavar="FILE.png", help="image to write")
    parser.add_argument("--allocation_table", metavar="FILE.md",
                        help="also write each learner's cumulative share of the rollouts (the paper's Table 1)")
    parser.add_argument("--metric", default="champion_score",
                        help="metrics.csv column(s) to plot, comma-separated (default: %(default)s)")
    parser.add_argument("--against", choices=("steps", "time"), default="steps",
                        help="x axis: env steps, or the run's wall-clock from timing.csv (default: %(default)s)")
    parser.add_argument("--pool", action="store_true",
                        help="join the seeds of run folders with the same algorithm and settings into one curve "
                             "(and one allocation row): for programs split over jobs by seed; folders that differ "
                             "in settings stay separate curves, named by those settings")
    parser.add_argument("--score_table", metavar="FILE.md",
                        help="also write each curve's mean +- 95%% CI at the --at env steps and over its last "
                             "tested generations")
    parser.add_argument("--at", metavar="STEPS,...",
                        help="env steps of the score table's columns, e.g. 100k,250k,1M (default: 10, 25, 50 and "
                             "75%% of the first folder's total_steps)")
    parser.add_argument("--window_table", metavar="FILE.md",
                        help="also write each curve's mean over its tested generations within the --windows "
                             "env-step windows (mean +- 95%% CI over seeds)")
    parser.add_argument("--windows", metavar="STEPS,...",
                        help="the window table's edges, increasing, e.g. 0,100k,250k,500k (windows 0-100k, "
                             "100k-250k, 250k-500k)")
    parser.add_argument("--last", type=int, default=10,
                        help="tested generations averaged in the score table's last column (default: %(default)s)")
    parser.add_argument("--until", metavar="STEPS",
                        help="each member's generations up to its first at or past STEPS env steps, e.g. 1M (for "
                             "members that ran on past a budget)")
    parser.add_argument("--seeds", metavar="SEED,...",
                        help="only the members of these seeds, e.g. 2021 for one seed of a several-seed run folder")
    args = parser.parse_args(argv)
    try:
        until = parse_steps(args.until) if args.until else None
    except ValueError:
        parser.error(f"--until {args.until}: not a positive env-step count (e.g. 1000000, 250k, 1.5M)")
    try:
        at = [parse_steps(a) for a in args.at.split(",")] if args.at else None
    except ValueError:
        parser.error(f"--at {args.at}: not a comma-separated list of positive env-step counts (e.g. 100k,250k,1M)")
    try:
        edges = [parse_steps(e, allow_zero=True) for e in args.windows.split(",")] if args.windows else None
    except ValueError:
        parser.error(f"--windows {args.windows}: not a comma-separated list of env-step counts (e.g. 0,100k,250k)")
    if edges is not None and (len(edges) < 2 or any(b <= a for a, b in zip(edges, edges[1:]))):
        parser.error(f"--windows {args.windows}: give at least two edges, each larger than the one before")
    if bool(args.window_table) != bool(edges):
        parser.error("--window_table FILE.md and --windows STEPS,... go together")
    if args.last < 1:
        parser.error(f"--last {args.last}: must be at least 1")
    try:
        seeds = {int(s) for s in args.seeds.split(",")} if args.seeds else None
    except ValueError:
        parser.error(f"--seeds {args.seeds}: not a comma-separated list of integer seeds (e.g. 2021,2022)")
    for run_dir in args.run_dirs:
        path = pathlib.Path(run_dir) / "metrics.csv"
        if not path.exists():
            parser.error(f"{run_dir} holds no metrics.csv")
        with open(path, newline="") as file:
            columns = next(csv.reader(file), [])
        unknown = [m for m in args.metric.split(",") if m not in columns]
        if unknown:
            parser.error(f"--metric {','.join(unknown)}: not a column of {path} (columns: {', '.join(columns)})")
        if seeds is not None:
            record = json.loads((pathlib.Path(run_dir) / "config.json").read_text())
            held = sorted({member["seed"] for member in record["members"]})
            if not seeds & set(held):
                parser.error(f"--seeds {args.seeds}: {run_dir} holds none of them "
                             f"(its seeds: {', '.join(map(str, held))})")
    if not (args.out or args.allocation_table or args.score_table or args.window_table):
        parser.error("give --out FILE.png, --allocation_table FILE.md, --score_table FILE.md, --window_table FILE.md "
                     "or several")
    formats = plt.figure().canvas.get_supported_filetypes()
    plt.close("all")
    if args.out and pathlib.Path(args.out).suffix.lstrip(".").lower() not in formats:
        parser.error(f"--out {args.out}: name an image file ending in one of .{', .'.join(sorted(formats))}")
    for output in (args.out, args.allocation_table, args.score_table, args.window_table):
        try:  # the folders of the outputs, made as the experiments make their run folders
            if output:
                pathlib.Path(output).parent.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            parser.error(f"cannot write {output}: {error}")
    if args.out:
        plot(args.run_dirs, args.out, args.metric, args.against, args.pool, until, seeds)
        print(f"wrote {args.out}")
    if args.allocation_table:
        pathlib.Path(args.allocation_table).write_text(allocation_table(args.run_dirs, args.pool, until, seeds))
        print(f"wrote {args.allocation_table}")
    if args.score_table:
        if at is None:
            total = json.loads((pathlib.Path(args.run_dirs[0]) / "config.json").read_text())["total_steps"]
            at = [fraction * total for fraction in (0.1, 0.25, 0.5, 0.75)]
        tables = [score_table(args.run_dirs, at, args.last, m, args.pool, until, seeds) for m in args.metric.split(",")]
        pathlib.Path(args.score_table).write_text("\n".join(tables))
        print(f"wrote {args.score_table}")
    if args.window_table:
        tables = [window_table(args.run_dirs, edges, m, args.pool, until, seeds) for m in args.metric.split(",")]
        pathlib.Path(args.window_table).write_text("\n".join(tables))
        print(f"wrote {args.window_table}")


if __name__ == "__main__":
    main()
