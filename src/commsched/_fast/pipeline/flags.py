"""The configuration of this package's kernels: which stages they contain.

The kernels of :mod:`commsched._fast.pipeline` read these names as constants, and numba
drops every stage whose flag is False before it compiles (its dead-branch pruning), so a
kernel contains only what a run uses. :mod:`commsched._fast.specialise` writes a copy of
the package for each configuration a run needs, with this file replaced by that
configuration's values (:class:`commsched._fast.specialise.Configuration` documents each
flag). The values here are one configuration, every stage present, ``n = 4``: the package
in place is the template, and the kernels are never compiled from it.
"""

#: The state dimension is 4 (the vectors in registers); else loops over any ``n``.
STATE_DIM_4 = True
#: Some phase has a full noise factor or a mean, or some chunks read residuals drawn by
#: numpy (the simulation criterion's full covariances).
NOISE_GENERAL = True
#: Some plan row is a cyclic table (of one range per row, or several).
CYCLIC = True
#: Some plan row is a top-K shape.
TOP_K = True
#: Some plan row ranks by the age or an age-indexed table (the ages are tracked).
AGES = True
#: Some plan row ranks by random-priority keys.
RANDOM_PRIORITY = True
#: Some plan row is random access (contention).
RANDOM_ACCESS = True
#: Some phase's channel loses messages (independently or a Markov medium).
LOSSY = True
#: Some policy detects changes (announcements, estimators' own models, the detectors).
DETECTING = True
#: The simulation has gusts (their residuals' stage, the ages and per-run records).
GUSTS = True

# Stages that go with another (commsched._fast.specialise.Configuration says why).
NOISE_FULL = NOISE_MEAN = GIVEN_NOISE = NOISE_GENERAL
RANGES = CYCLIC
SCORED = AGES or RANDOM_PRIORITY
INDEPENDENT_LOSS = MARKOV_LOSS = LOSSY
# Derived: a large fleet's pass counts for the next step.
LOOK_AHEAD = TOP_K or SCORED or RANDOM_ACCESS
