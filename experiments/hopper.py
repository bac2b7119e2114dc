"""Hopper: CERL (or a baseline via --algo) for 1.5M env steps, seeds 2018-2022, the paper's hyperparameters.

--motivating runs the paper's motivating example instead: CERL with the discounts 0.0 and 1.0, up to 5M steps, and
time-limit ends terminal, as the original code had them: bootstrapped through them, gamma 1's target would be an
endless sum, where the paper's gamma 1 learner optimises the episode's return.
"""
import importlib.util
import os
import sys

if importlib.util.find_spec("cerl_jax") is None:  # run from a checkout without installing
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from cerl_jax.experiment import main  # noqa: E402
from cerl_jax.flags import Preset  # noqa: E402

MOTIVATING = Preset("motivating", "the motivating example: CERL with gammas 0.0,1.0 for 5M env steps, time-limit "
                                  "ends terminal (--bootstrap_truncation false), as the original",
                    config=dict(gammas=(0.0, 1.0), bootstrap_truncation=False), run=dict(total_steps=5_000_000))

if __name__ == "__main__":
    main("hopper", 1_500_000, __doc__, presets=[MOTIVATING], loop_graphs=True)
