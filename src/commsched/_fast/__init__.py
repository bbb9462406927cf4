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

import hashlib
from pathlib import Path


def source_digest(name: str) -> str:
    """The SHA-256 of ``_fast/<name>`` (line ends as ``\n``).

    numba's cache of a kernel notices edits of the kernel's own file only, not of the
    stages it inlines from another one. So a kernel's module records the digest of the
    module it inlines (``LINKED_SOURCES_DIGEST``), :func:`refuse_stale` compares, and
    updating the record, which edits the kernel's file, makes numba compile it again.
    """
    source = (Path(__file__).parent / name).read_bytes().replace(b"\r\n", b"\n")
    return hashlib.sha256(source).hexdigest()


def refuse_stale(owner: str, linked: str, recorded: str) -> None:
    """Raise if ``linked`` changed since ``owner`` recorded its digest ``recorded`` (an
    edit in a checkout; an installed package is always consistent)."""
    digest = source_digest(linked)
    if digest != recorded:
        raise RuntimeError(
            f"commsched/_fast/{linked} changed since its digest was recorded in "
            f"commsched/_fast/{owner}, so numba's cache may hold kernels built from the old "
            f"stages; set LINKED_SOURCES_DIGEST in {owner} to \"{digest}\" (which makes "
            f"numba compile them again)")
