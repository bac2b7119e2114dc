"""The paper's baselines as configurations of the same code: TD3 alone, neuroevolution alone, ERL, CERL."""
from __future__ import annotations

from cerl_jax.config import CERLConfig

ALGORITHMS = ("cerl", "erl", "td3", "ea")


def td3(config: CERLConfig, gamma: float, episodes: int = 1) -> CERLConfig:
    """One TD3 learner, no population: each generation `episodes` noisy episodes stepped together (the paper's
    TD3: one), then one update per env step."""
    return config.replace(pop_size=0, gammas=(gamma,), rollout_size=episodes)


def neuroevolution(config: CERLConfig) -> CERLConfig:
    """The evolutionary population alone: no learners, no buffer, no learner rollouts."""
    return config.replace(gammas=(), rollout_size=0)


def erl(config: CERLConfig, gamma: float) -> CERLConfig:
    """CERL with a single learner (ERL; the resource manager then has nothing to choose)."""
    return config.replace(gammas=(gamma,))


def configure(algorithm: str, config: CERLConfig, gamma: float | None = None, td3_episodes: int = 1) -> CERLConfig:
    """The config of `algorithm` (one of ALGORITHMS); td3 and erl use `gamma` (default: 0.99), td3 `td3_episodes`."""
    if algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algorithm!r}; valid: {', '.join(ALGORITHMS)}")
    if isinstance(td3_episodes, bool) or not isinstance(td3_episodes, int) or td3_episodes < 1:
        raise ValueError(f"td3_episodes={td3_episodes!r} is invalid: must be an integer >= 1 "
                         "(the td3 baseline's episodes per generation)")
    if td3_episodes != 1 and algorithm != "td3":
        raise ValueError(f"td3_episodes={td3_episodes} applies to the td3 baseline only, not to {algorithm!r}")
    if gamma is not None and algorithm not in ("td3", "erl"):
        raise ValueError(f"gamma={gamma} applies to the td3 and erl baselines only, not to {algorithm!r}"
                         + (" (its discounts are config.gammas)" if algorithm == "cerl" else ""))
    gamma = 0.99 if gamma is None else gamma
    if algorithm == "td3":
        return td3(config, gamma, td3_episodes)
    if algorithm == "erl":
        return erl(config, gamma)
    if algorithm == "ea":
        return neuroevolution(config)
    return config
