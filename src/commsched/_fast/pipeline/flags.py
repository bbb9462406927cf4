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
#: Some phase has a full noise factor (else every phase's noise is isotropic).
NOISE_FULL = True
#: Some phase's noise has a mean.
NOISE_MEAN = True
#: Some chunks read residuals drawn by numpy (the simulation criterion's full covariances).
GIVEN_NOISE = True
#: Some plan row is a cyclic table; some cyclic row has several ranges of systems.
CYCLIC = True
RANGES = True
#: Some plan row is a top-K shape; some ranks by a score other than the squared error.
TOP_K = True
SCORED = True
#: Some plan row ranks by the age or an age-indexed table (the ages are tracked).
AGES = True
#: Some plan row ranks by random-priority keys.
RANDOM_PRIORITY = True
#: Some plan row is random access (contention).
RANDOM_ACCESS = True
#: Some phase's channel loses messages independently; some is a Markov medium.
INDEPENDENT_LOSS = True
MARKOV_LOSS = True
#: Some policy detects changes (announcements, estimators' own models, the detectors).
DETECTING = True

# Derived: some channel loses messages; a large fleet's pass counts for the next step.
LOSSY = INDEPENDENT_LOSS or MARKOV_LOSS
LOOK_AHEAD = TOP_K or SCORED or RANDOM_ACCESS
