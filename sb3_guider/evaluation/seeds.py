"""The one place where the scenario seed ranges of the project are written down.

Every scenario seed is a non-negative integer passed to ``generate_scenario`` (``np.random.default_rng(seed)``).
The ranges below are disjoint, so no test scenario can coincide with a scenario seen in training or in the
evolution of the risk function:

============================  ==========================  ====================================================
use                           range (half-open)            notes
============================  ==========================  ====================================================
training scenario streams     ``[0, 1_000_000)``           master seeds of ``MultiRobotVecEnv``/``BatchedWorld``
evolution (fitness episodes)  ``[1_000_000, 2_000_000)``   the risk-level function's evolutionary search
evaluation protocols          ``[2_000_000, 2**31)``       ``zoo_configs/eval/*.yml``; blocks listed below
tuning (``guider tune``)      ``[2**31, 2**31+1M)``        scenarios scoring the trials of a study (Eq. 5)
tuning held-out re-check      ``[2**31+1M, 2**31+2M)``     re-scores a study's best trials on unseen scenarios
============================  ==========================  ====================================================

The tuning ranges lie above the evaluation ones (which run to ``2**31``) so that no existing range moves; seeds are
arbitrary non-negative Python integers for ``np.random.default_rng``, so ``2**31`` and above are as good as any.
Tuning picks hyperparameters on its own scenarios and checks the winners on a second, unseen set, so neither the
choice nor its check ever sees a test scenario.

Training worlds draw from ``SeedSequence(master).spawn(...)`` children, whose spawn keys differ from the plain
``SeedSequence(seed)`` that an explicit scenario seed gives, so even equal integers would not give equal streams;
the ranges keep the integers apart as well, which is what a reader checks.

Evaluation blocks: each protocol owns a block of 100,000 seeds and each of its conditions a sub-block of 1,000
(``block + 1000 * robots``), so a condition can grow to 1,000 trials without touching another. The evaluations
during training (``GuiderEvalCallback``, which also picks the best model) have a block of their own,
:data:`VALIDATION_BLOCK`, so model selection never sees a test protocol's scenarios.
"""

from __future__ import annotations

#: Master seeds of training scenario streams.
TRAINING_SEEDS = range(0, 1_000_000)
#: Seeds of the episodes used to score candidates in the risk-function evolution.
EVOLUTION_SEEDS = range(1_000_000, 2_000_000)
#: Seeds of evaluation protocols (held-out test scenarios).
EVALUATION_SEEDS = range(2_000_000, 2**31)
#: Seeds of the scenarios that score the trials of a hyperparameter study (``guider tune``).
TUNING_SEEDS = range(2**31, 2**31 + 1_000_000)
#: Seeds of the held-out re-check of a study's best trials (never seen while the study chooses).
TUNING_HELDOUT_SEEDS = range(2**31 + 1_000_000, 2**31 + 2_000_000)

#: First seed of each shipped protocol's block.
MARITIME_BLOCK = 2_100_000
TERRESTRIAL_BLOCK = 2_200_000
QUICK_BLOCK = 2_900_000
QUICK_TERRESTRIAL_BLOCK = 2_700_000
#: First seed of the in-training evaluations (validation scenarios, used for model selection).
VALIDATION_BLOCK = 2_800_000
#: Seeds reserved per condition inside a block.
CONDITION_BLOCK = 1_000

#: Ranges an evaluation seed must not fall into, with their names (for error messages).
RESERVED_SEEDS: dict[str, range] = {
    "training": TRAINING_SEEDS,
    "evolution": EVOLUTION_SEEDS,
    "tuning": TUNING_SEEDS,
    "tuning held-out": TUNING_HELDOUT_SEEDS,
}
#: Every named range of this module (they are pairwise disjoint; the tests check it).
ALL_SEED_RANGES: dict[str, range] = {**RESERVED_SEEDS, "evaluation": EVALUATION_SEEDS}


def condition_seeds(block: int, robots: int, trials: int) -> range:
    """
    The seed range of a condition of a shipped protocol.

    :param block: First seed of the protocol's block (e.g. :data:`MARITIME_BLOCK`).
    :param robots: Number of robots of the condition (selects the sub-block).
    :param trials: Number of seeds wanted (at most :data:`CONDITION_BLOCK`).
    :return: ``range(block + 1000 * robots, block + 1000 * robots + trials)``.
    """
    if not 0 < trials <= CONDITION_BLOCK:
        raise ValueError(f"trials must be in [1, {CONDITION_BLOCK}], got {trials}")
    start = block + CONDITION_BLOCK * robots
    return range(start, start + trials)


def reserved_overlap(seeds: range) -> str | None:
    """
    Name of the reserved range (training, evolution or tuning) that ``seeds`` overlaps, or ``None``.

    :param seeds: A candidate range of evaluation seeds.
    """
    for name, reserved in RESERVED_SEEDS.items():
        if seeds.start < reserved.stop and reserved.start < seeds.stop:
            return name
    return None
