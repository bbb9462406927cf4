"""The codes the driver and the kernels share (numpy only; no numba).

A policy reaches the kernels as a plan over steps (:class:`commsched._fast.records.Schedule`):
row ``j`` of ``plan`` at step ``k`` is ``(shape, slots, index, score)`` with the codes below.
The names are the shapes' own (:mod:`commsched.policies.shapes`, :mod:`commsched.channels`);
:func:`check_codes` (run by the test suite) keeps :data:`SCORE_CODES` in step with
:data:`commsched.policies.shapes.SCORES`.
"""

from __future__ import annotations

from ..policies.shapes import SCORES

# Columns of a plan row.
PLAN_SHAPE, PLAN_SLOTS, PLAN_INDEX, PLAN_SCORE = 0, 1, 2, 3
PLAN_COLUMNS = 4

# Shapes (``plan[..., PLAN_SHAPE]``): a cyclic slot table (``index``: the table), the top
# ``slots`` of a score, random access on ``slots`` channels.
CYCLIC = 0
TOP_K = 1
RANDOM_ACCESS = 2

# Scores of a top-K shape (``plan[..., PLAN_SCORE]``), in the order of ``shapes.SCORES``.
SCORE_SQUARED = 0      # the squared error
SCORE_AGE = 1          # the age
SCORE_LOOKUP = 2       # lookup[index, system, age]
SCORE_RANDOM = 3       # the random-priority key
SCORE_CODES = {"squared_error": SCORE_SQUARED, "age": SCORE_AGE,
               "age_lookup": SCORE_LOOKUP, "random_priority": SCORE_RANDOM}

# Channels (the channel stage's shape in a phase).
CHANNEL_IDEAL = 0
CHANNEL_INDEPENDENT = 1
CHANNEL_MARKOV = 2

# Decision modes of one policy in one run at one step (what its shape decided).
WINDOW = 0       # systems low .. high - 1 hold the slots (a cyclic row of one range)
THRESHOLD = 1    # top-K: above the threshold, ties at it up to a quota
EVERYONE = 2     # top-K with K >= N
NOBODY = 3       # top-K when the K-th largest value is NaN
RANGES = 4       # a cyclic table's row of several ranges, walked by a cursor
CONTEND = 5      # random access: each triggered system draws whether and where to send


def check_codes() -> None:
    """Raise if :data:`SCORE_CODES` does not number ``shapes.SCORES`` in order."""
    expected = {name: code for code, name in enumerate(SCORES)}
    if SCORE_CODES != expected:
        raise AssertionError(f"the kernels' score codes {SCORE_CODES} do not match "
                             f"commsched.policies.shapes.SCORES {SCORES}")
