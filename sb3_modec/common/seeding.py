"""Seeded torch draws in a block, leaving the caller's global RNG as it was."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch as th


@contextmanager
def seeded_torch(seed: int) -> Iterator[None]:
    """
    Run the block with torch's global CPU RNG seeded to ``seed``, then restore the state it had before.

    The random-modules selector draws its masks from the global RNG (:func:`~sb3_modec.nets.masks.random_mask`
    without a generator). An evaluation cell or a calibration seeded this way gives the same numbers whatever drew
    from that RNG before it in the process (another cell, another seed's evaluation, a training), e.g. in a fresh
    Ray worker and in the driver alike.

    :param seed: The seed
    """
    with th.random.fork_rng(devices=[]):
        th.manual_seed(seed)
        yield
