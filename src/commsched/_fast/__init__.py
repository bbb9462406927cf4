"""The compiled engine for linear fleets (private; reached through ``simulate``).

``layout``
    the noise layout shared by both engines (numpy only, imported by ``LinearFleet``);
``codes``, ``records``
    the codes and the named records the driver hands to the kernels (numpy only);
``driver``
    when the compiled engine applies, the policies' plan, the calls into the kernels, and
    the simulation criterion's batch on the same kernels;
``specialise``
    kernels specialised to the stages a run uses, written per configuration into a cache
    folder and compiled on first use (one digest of every inlined source keeps numba's
    cache of them current);
``rng``, ``selection``, ``stages``, ``detection``
    the kernels' building blocks (numba): random numbers, the top-K selection, the step
    pipeline's stages for one system, change detection's stages;
``pipeline``
    the template of the kernels: the pipeline of one policy over a range of systems and
    the replicate- and block-parallel drivers.

Only ``driver`` reaches the numba modules, and only when a simulation takes the fast path,
so that ``import commsched`` and the command line do not pay for numba.
"""
