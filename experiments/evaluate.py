"""Noise-free test episodes of a run folder's best champion (best_champion.msgpack): mean, spread and length."""
import argparse
import importlib.util
import json
import os
import pathlib
import sys

if importlib.util.find_spec("cerl_jax") is None:  # run from a checkout without installing
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import flax.serialization  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

import envs  # noqa: E402
from cerl_jax import cerl, rollout  # noqa: E402
from cerl_jax.config import CERLConfig  # noqa: E402


def load_champion(run_dir: pathlib.Path, solver_options: dict | None = None):
    """(task, networks, config, saved record) of a run folder; the record holds the actor and its test score.
    `solver_options` replace the task's MuJoCo solver settings (`envs.make`)."""
    paths = [run_dir / "config.json", run_dir / "best_champion.msgpack"]
    for path in paths:
        if not path.exists():
            raise SystemExit(f"error: {run_dir} holds no {path.name}; is it a run folder?")
    record = json.loads(paths[0].read_text())
    try:
        config = CERLConfig(**record["config"])
    except (KeyError, TypeError, ValueError) as error:
        raise SystemExit(f"error: {paths[0]} holds no valid config: {error}") from None
    task = envs.make(record["task"], record["backend"], config.max_episode_steps, solver_options)
    networks = cerl.task_networks(task, config)
    template = dict(actor=networks.init_actor(jax.random.PRNGKey(0), task.obs_size), score=0.0, member=0, seed=0)
    saved = flax.serialization.from_bytes(template, paths[1].read_bytes())
    return task, networks, config, saved


def evaluate(run_dir, episodes: int = 100, seed: int = 0, solver_options: dict | None = None) -> dict:
    """Returns and lengths of `episodes` noise-free episodes of the saved champion, stepped in one batch."""
    task, networks, config, saved = load_champion(pathlib.Path(run_dir), solver_options)
    actors = rollout.repeat_actors(jax.tree.map(lambda x: x[None], saved["actor"]), episodes)
    result = rollout.run_episodes(task, networks, actors, jax.random.PRNGKey(seed), 0.0, collect=False,
                                  max_steps=cerl.episode_limit(config, task))
    returns, lengths = np.asarray(result.returns), np.asarray(result.lengths)
    return dict(task=task.name, backend=task.backend, solver_options=dict(task.solver_options),
                member=int(saved["member"]), seed=int(saved["seed"]),
                stored_score=float(saved["score"]), episodes=episodes, mean=float(returns.mean()),
                std=float(returns.std()), min=float(returns.min()), max=float(returns.max()),
                mean_length=float(lengths.mean()), returns=returns.tolist())


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("run_dir", metavar="RUN_DIR", help="a run folder written by the experiments")
    parser.add_argument("--episodes", type=int, default=100, help="test episodes (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the episodes' initial states")
    parser.add_argument("--solver", default="", metavar="KEY=VALUE,...",
                        help="MuJoCo solver settings replaced on MJX, e.g. iterations=1,ls_iterations=4 (changes "
                             f"the physics; keys: {', '.join(envs.SOLVER_OPTIONS)})")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be at least 1, got {args.episodes}")
    try:
        solver = envs.parse_solver_options(args.solver)
    except ValueError as error:
        parser.error(f"--solver: {error}")
    result = evaluate(args.run_dir, args.episodes, args.seed, solver)
    print(f"{result['task']} champion of member {result['member']} (seed {result['seed']}, test score "
          f"{result['stored_score']:.1f} when saved): {result['mean']:.1f} +- {result['std']:.1f} over "
          f"{result['episodes']} episodes (min {result['min']:.1f}, max {result['max']:.1f}, "
          f"mean length {result['mean_length']:.0f})")
    print(json.dumps({k: v for k, v in result.items() if k != "returns"}))
    return result


if __name__ == "__main__":
    main()
