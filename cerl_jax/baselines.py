"""The paper's baselines as configurations of the same code: TD3 alone, neuroevolution alone, ERL, CERL."""
from __future__ import annotations

from cerl_jax.config import CERLConfig

ALGORITHMS = ("cerl", "erl", "td3", "ea")


def td3(config: CERLConfig, gamma: float) -> CERLConfig:
    """One TD3 learner, no population: each generation is one noisy episode, then one update per step."""
    return config.replace(pop_size=0, gammas=(gamma,), rollout_size=1)


def neuroevolution(config: CERLConfig) -> CERLConfig:
    """The evolutionary population alone: no learners, no buffer, no learner rollouts."""
    return config.replace(gammas=(), rollout_size=0)


def erl(config: CERLConfig, gamma: float) -> CERLConfig:
    """CERL with a single learner (ERL; the resource manager then has nothing to choose)."""
    return config.replace(gammas=(gamma,))


def configure(algorithm: str, config: CERLConfig, gamma: float | None = None) -> CERLConfig:
    """The config of `algorithm` (one of ALGORITHMS); td3 and erl use `gamma` (default: 0.99)."""
    if algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {algorithm!r}; valid: {', '.join(ALGORITHMS)}")
    gamma = 0.99 if gamma is None else gamma
    if algorithm == "td3":
        return td3(config, gamma)
    if algorithm == "erl":
        return erl(config, gamma)
    if algorithm == "ea":
        return neuroevolution(config)
    return config
