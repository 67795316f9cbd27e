"""The one place random generators are made (after Gymnasium's ``utils/seeding.py``).

Every random draw in the project takes a :class:`numpy.random.Generator` built here from the
configured seed and a tuple of integer stream keys, so each stream (one robot's downlink, its
uplink, its odometry noise, ...) is independent of the others and reproducible on its own:
adding a robot or drawing more numbers on one stream never shifts another stream.
"""

from __future__ import annotations

import numpy as np

#: Stream key of a robot's controller -> robot link (second key after the robot id).
DOWNLINK = 0
#: Stream key of a robot's robot -> controller link.
UPLINK = 1
#: Stream key of a robot's odometry noise.
ODOMETRY = 2
#: Stream key of a robot's report-cycle phase in a virtual run (fleet-stress).
REPORT_PHASE = 3


def make_rng(seed: int, *keys: int) -> np.random.Generator:
    """Return a generator for stream ``keys`` of run ``seed``.

    Parameters
    ----------
    seed : int
        The configured seed, non-negative.
    *keys : int
        Stream keys, non-negative, e.g. ``(robot_id, DOWNLINK)``.

    Returns
    -------
    numpy.random.Generator
        ``default_rng(SeedSequence([seed, *keys]))``: same arguments, same sequence.
    """
    return np.random.default_rng(np.random.SeedSequence([seed, *keys]))
