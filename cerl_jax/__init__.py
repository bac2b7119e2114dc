"""cerl-jax: Collaborative Evolutionary Reinforcement Learning (Khadka et al., ICML 2019) in JAX."""
from cerl_jax import (allocation, baselines, cerl, champion, distribute, migration, population, portfolio, replay,
                      rollout, sweep)
from cerl_jax.cerl import CERLState, Hyperparams, Metrics
from cerl_jax.config import CERLConfig
from cerl_jax.networks import Networks, make_networks
from cerl_jax.portfolio import LearnerState
from cerl_jax.replay import ReplayBuffer, Transition

__version__ = "0.1.0"

__all__ = [
    "allocation", "baselines", "cerl", "champion", "distribute", "migration", "population", "portfolio", "replay",
    "rollout", "sweep", "CERLConfig", "CERLState", "Hyperparams", "Metrics", "LearnerState", "Networks", "ReplayBuffer",
    "Transition", "make_networks",
]
