"""The kernels' template: the step pipeline and its two drivers, per configuration.

``flags``
    the configuration: which stages the kernels contain;
``noise``
    the residuals of a step, drawn once per run for every policy;
``sweep``
    the pipeline of one policy over a range of systems;
``replicates``
    small fleets, threads take groups of chunks of whole runs;
``blocks``
    large fleets, every step a parallel pass over blocks of systems.

:mod:`commsched._fast.specialise` writes a copy of this package for each configuration a
run uses (only ``flags`` differs) and imports the kernels from there; this package in place
is never compiled.
"""
