"""The challenge classifier's own dataset: the ``full`` generator's episodes (same towns, episode length,
window stride and density) at a different base seed and far fewer runs, so that no episode, spawn or route of
the evaluation dataset (``data/full``, seed 0) is in it. The paper trains its classifier on data "collected at
least 3 months prior" for the same reason.

Every split of it is used: the classifier holds out whole episodes itself (``training.challenge``).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from core.data.generate import GenConfig

DEFAULT_SEED = 1013           # the evaluation dataset (``gen-data --config full``) uses seed 0
DEFAULT_RUNS_PER_TOWN = 3     # x 6 towns x ~96 segments per episode: ~1,700 segments


def challenge_config(seed: int = DEFAULT_SEED, runs_per_town: int = DEFAULT_RUNS_PER_TOWN) -> GenConfig:
    """``full``'s episode settings on the six training towns (Town10HD, the unseen town, left out)."""
    # imported here: the CLI reads this module's defaults to build its parser, also in the serve-only image,
    # which has no core.data (fsspec, pyarrow)
    from core.data.generate import CONFIGS, TRAIN_TOWNS

    if seed == CONFIGS["full"].seed:
        raise ValueError(f"seed {seed} is the evaluation dataset's seed: pick another")
    full = CONFIGS["full"]
    return dataclasses.replace(full, name="challenge", runs_per_town={t: runs_per_town for t in TRAIN_TOWNS},
                               seed=seed)
