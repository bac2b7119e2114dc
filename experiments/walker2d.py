"""Walker2d: CERL (or a baseline via --algo) for 2M env steps, seeds 2018-2022, the paper's hyperparameters."""
import importlib.util
import os
import sys

if importlib.util.find_spec("cerl_jax") is None:  # run from a checkout without installing
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from cerl_jax.experiment import main  # noqa: E402

if __name__ == "__main__":
    main("walker2d", 2_000_000, __doc__, loop_graphs=True)
