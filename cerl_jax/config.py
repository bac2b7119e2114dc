"""CERL hyperparameters: one frozen dataclass, the paper's appendix values as defaults, validated on construction."""
from __future__ import annotations

import dataclasses
import math
from typing import Tuple

MUTATION_RULES = ("relative", "literal")
ACTION_SQUASHES = ("tanh", "sigmoid")
NOISY_ACTION_CLIPS = ("bounds", "sigmoid_space")
VALUE_NORMALISATIONS = ("minmax", "sum")
UPDATE_ORDERS = ("after_rollouts", "during_rollouts")


def _fail(field: str, value, allowed: str):
    raise ValueError(f"CERLConfig.{field}={value!r} is invalid: {allowed}")


@dataclasses.dataclass(frozen=True)
class CERLConfig:
    """Every hyperparameter of CERL (paper appendix table); fields that change array shapes are static."""

    # Evolution (population of k actors).
    pop_size: int = 10  # k; 0 runs without a population (TD3 / portfolio alone)
    elite_fraction: float = 0.2  # e = round(k * fraction), at least 1 when k > 0
    tournament_size: int = 3
    mut_prob: float = 0.9
    mut_frac: float = 0.1
    mut_strength: float = 0.1
    super_mut_prob: float = 0.05
    super_mut_factor: float = 100.0  # super-mutation std = factor * mut_strength
    reset_mut_prob: float = 0.05
    # "relative": w <- w * (1 + N(0, s)) as the original code; "literal": w <- w * N(0, s) as Algorithm 4 reads.
    mutation_rule: str = "relative"
    # Largest |weight| a mutation leaves (clipped there); 0: any finite float32; the original code: 1e7. LayerNorm
    # hides a layer's scale from selection, so weights can grow by super-mutation until the forward pass overflows.
    mutation_weight_limit: float = 0.0
    migration_period: int = 5  # omega, generations between Lamarckian transfers

    # Portfolio of TD3 learners, one per discount; () runs neuroevolution alone.
    gammas: Tuple[float, ...] = (0.9, 0.99, 0.997, 0.9995)
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    tau: float = 5e-3
    batch_size: int = 256
    policy_delay: int = 2
    target_noise: float = 0.2
    target_noise_clip: float = 0.5
    hidden_sizes: Tuple[int, ...] = (400, 300)
    # True: only real termination stops bootstrapping; False: time-limit ends are terminal too (original code).
    bootstrap_truncation: bool = True
    # "tanh": actor output tanh scaled to the action bounds; "sigmoid": sigmoid mapped to the bounds (original).
    action_squash: str = "tanh"
    # Where the learner rollouts' noisy actions are clipped: "bounds", the task's action bounds; "sigmoid_space",
    # the original code's defect (needs action_squash="sigmoid"): to the bounds in the sigmoid's [0, 1] space,
    # before the map to the bounds, so on bounds of +-0.4 (Humanoid) no positive action (networks.py).
    noisy_action_clip: str = "bounds"
    updates_per_step: float = 1.0  # learner updates per env step of the generation
    learning_starts_batches: int = 10  # no updates until the buffer holds more than this many batches
    # "after_rollouts": Algorithm 2, the learners train after the generation's rollouts, for its env steps, on a
    # buffer that holds them; "during_rollouts": the original code, they train while the rollouts run, on the
    # buffer as it was before them, for the env steps of the generations before (a generation's transitions
    # wait in CERLState.pending and enter the buffer at the start of the next).
    update_order: str = "after_rollouts"
    # update_order="during_rollouts" only: TD3 cycles of every learner run inside each step of the rollout loop
    # (the same cycles with the same keys, equal up to rounding; the rest after the loop), so that a GPU may
    # overlap them with the physics in one CUDA graph; 0: all of them beside the loop.
    cycles_per_rollout_step: int = 0

    # Shared replay buffer.
    buffer_capacity: int = 1_000_000
    # True: transitions holding NaN or inf (should the physics produce them) are left out instead of stopping a run.
    drop_nonfinite_transitions: bool = False

    # Resource manager (allocation of b learner rollouts).
    rollout_size: int = 10  # b
    exploration_noise: float = 0.1  # sigma of the learners' Gaussian action noise
    ucb_c: float = 0.9
    value_alpha: float = 0.2
    # How learner values are normalised into (0, 1) for the UCB score: "minmax" (v - min) / (max - min);
    # "sum" (v - min) / (sum(v - min) + 0.1), the original code's, which gives the exploration term more weight.
    # Both give the lowest value 0: with ucb_c = 0 that learner runs no rollouts while it stays the lowest.
    value_normalisation: str = "minmax"

    # Evaluation.
    test_episodes: int = 10  # champion (and learner) test episodes, without noise
    test_every: int = 1  # generations between those tests (the original code: 5); untested ones log NaN scores
    # True: the previous generation's champion and the learners are tested in the same batch as this
    # generation's rollouts (as the original's parallel test workers); False: a separate test after learning.
    concurrent_test: bool = True
    max_episode_steps: int = 1000  # episodes end after this many steps or the task's own limit, whichever is less

    def __post_init__(self):
        object.__setattr__(self, "gammas", tuple(float(g) for g in self.gammas))
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))
        self._validate()

    @property
    def num_learners(self) -> int:
        return len(self.gammas)

    @property
    def num_elites(self) -> int:
        if self.pop_size == 0:
            return 0
        return max(1, int(round(self.elite_fraction * self.pop_size)))

    @property
    def min_buffer_size(self) -> int:
        """Transitions the buffer must hold before learners update."""
        return self.learning_starts_batches * self.batch_size

    def replace(self, **changes) -> "CERLConfig":
        return dataclasses.replace(self, **changes)

    def _validate(self):
        def integer(name, low, allowed):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                _fail(name, v, allowed)

        def number(name, low=None, high=None, allowed="", open_low=False):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                _fail(name, v, allowed or "must be a finite number")
            if low is not None and (v < low or (open_low and v == low)):
                _fail(name, v, allowed)
            if high is not None and v > high:
                _fail(name, v, allowed)

        for name in ("mut_prob", "mut_frac", "super_mut_prob", "reset_mut_prob", "elite_fraction"):
            number(name, 0.0, 1.0, "a probability or fraction must lie in [0, 1]")
        if self.super_mut_prob + self.reset_mut_prob > 1.0:
            _fail("reset_mut_prob", self.reset_mut_prob, "super_mut_prob + reset_mut_prob must not exceed 1")
        integer("pop_size", 0, "must be 0 (no population) or an integer >= 2")
        if self.pop_size == 1:
            _fail("pop_size", 1, "must be 0 (no population) or an integer >= 2")
        if self.pop_size and self.num_elites > self.pop_size:
            _fail("elite_fraction", self.elite_fraction, f"gives more elites than pop_size={self.pop_size}")
        integer("tournament_size", 1, "must be an integer >= 1")
        number("mut_strength", 0.0, allowed="must be >= 0")
        number("super_mut_factor", 0.0, allowed="must be >= 0")
        number("mutation_weight_limit", 0.0, allowed="must be >= 0 (0: no limit but float32's)")
        if self.mutation_rule not in MUTATION_RULES:
            _fail("mutation_rule", self.mutation_rule, f"must be one of {MUTATION_RULES}")
        integer("migration_period", 1, "must be an integer >= 1")
        if self.pop_size == 0 and not self.gammas:
            _fail("gammas", self.gammas, "must hold at least one discount when pop_size=0 (nothing would train)")
        for g in self.gammas:
            if not (0.0 <= g <= 1.0):
                _fail("gammas", self.gammas, "every discount must lie in [0, 1]")
        if self.pop_size and self.gammas and self.pop_size - self.num_elites < self.num_learners:
            _fail("pop_size", self.pop_size,
                  f"needs at least num_elites + len(gammas) = {self.num_elites + self.num_learners} members "
                  "so that migration never overwrites an elite")
        number("actor_lr", 0.0, allowed="must be > 0", open_low=True)
        number("critic_lr", 0.0, allowed="must be > 0", open_low=True)
        number("tau", 0.0, 1.0, "must lie in (0, 1]", open_low=True)
        integer("batch_size", 1, "must be an integer >= 1")
        integer("policy_delay", 1, "must be an integer >= 1")
        number("target_noise", 0.0, allowed="noise must be >= 0")
        number("target_noise_clip", 0.0, allowed="noise clip must be >= 0")
        number("exploration_noise", 0.0, allowed="noise must be >= 0")
        if not self.hidden_sizes or any(h < 1 for h in self.hidden_sizes):
            _fail("hidden_sizes", self.hidden_sizes, "must be a non-empty tuple of positive layer widths")
        for name in ("bootstrap_truncation", "drop_nonfinite_transitions", "concurrent_test"):
            if not isinstance(getattr(self, name), bool):
                _fail(name, getattr(self, name), "must be True or False")
        if self.action_squash not in ACTION_SQUASHES:
            _fail("action_squash", self.action_squash, f"must be one of {ACTION_SQUASHES}")
        if self.noisy_action_clip not in NOISY_ACTION_CLIPS:
            _fail("noisy_action_clip", self.noisy_action_clip, f"must be one of {NOISY_ACTION_CLIPS}")
        if self.noisy_action_clip == "sigmoid_space" and self.action_squash != "sigmoid":
            _fail("noisy_action_clip", self.noisy_action_clip,
                  f'needs action_squash="sigmoid", the original\'s actor (it is "{self.action_squash}")')
        if self.value_normalisation not in VALUE_NORMALISATIONS:
            _fail("value_normalisation", self.value_normalisation, f"must be one of {VALUE_NORMALISATIONS}")
        if self.update_order not in UPDATE_ORDERS:
            _fail("update_order", self.update_order, f"must be one of {UPDATE_ORDERS}")
        integer("cycles_per_rollout_step", 0, "must be an integer >= 0")
        if self.cycles_per_rollout_step and self.update_order != "during_rollouts":
            _fail("cycles_per_rollout_step", self.cycles_per_rollout_step,
                  f'must be 0 unless update_order="during_rollouts" (it is "{self.update_order}")')
        number("updates_per_step", 0.0, allowed="must be >= 0")
        integer("learning_starts_batches", 0, "must be an integer >= 0")
        integer("buffer_capacity", 1, "must be an integer >= 1")
        if self.batch_size > self.buffer_capacity:
            _fail("batch_size", self.batch_size, f"must not exceed buffer_capacity={self.buffer_capacity}")
        if self.min_buffer_size > self.buffer_capacity:
            _fail("learning_starts_batches", self.learning_starts_batches,
                  f"learning_starts_batches * batch_size must not exceed buffer_capacity={self.buffer_capacity}")
        integer("rollout_size", 0, "must be an integer >= 0")
        if self.pop_size == 0 and self.rollout_size == 0:
            _fail("rollout_size", 0, "must be >= 1 when pop_size=0 (no episode would be run)")
        if not self.gammas and self.rollout_size:
            _fail("rollout_size", self.rollout_size, "must be 0 when there are no learners (gammas=())")
        number("ucb_c", 0.0, allowed="must be >= 0")
        number("value_alpha", 0.0, 1.0, "must lie in [0, 1]")
        integer("test_episodes", 1, "must be an integer >= 1")
        integer("test_every", 1, "must be an integer >= 1 (generations between tests)")
        integer("max_episode_steps", 1, "must be an integer >= 1")
