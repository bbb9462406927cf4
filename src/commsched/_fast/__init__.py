"""The compiled engine for linear fleets (private; reached through ``simulate``).

``layout``
    the noise layout shared by both engines (numpy only, imported by ``LinearFleet``);
``driver``
    when the compiled engine applies, the policy table, and the calls into the kernels;
``kernels``
    the numba kernels, imported by ``driver`` only when a simulation takes the fast path,
    so that ``import commsched`` and the command line do not pay for numba;
``criterion``
    the simulation criterion's kernel for many models at once (round-robin against
    predictive triggering), built from the stages of ``kernels``; imported by
    :func:`commsched.criteria.simulation_criterion_batch` only when it runs compiled.
"""
