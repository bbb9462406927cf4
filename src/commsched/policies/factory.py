"""Policies from scenario values: :func:`make_policy` builds a registered kind with its
options, with detected changes for any kind."""

from __future__ import annotations

import inspect
from typing import Any

from ..errors import ConfigError, check_choice, check_real
from ..registry import POLICIES
from .base import CHANGES, Policy, policy_kinds, policy_options
from .detected import detected

__all__ = ["make_policy"]


def make_policy(kind: str, *, slots_periodic: int, slots_predictive: int, delta: float,
                field_name: str = "policy.kind", **options: Any) -> Policy:
    """Build a registered policy from scenario values and its own options.

    An option named like a scenario value (``delta``; ``slots`` for the policy's own slot
    count) overrides it for this policy. ``changes = "detected"`` works for every kind:
    a kind whose factory takes ``changes`` (the adaptive policy) handles it; any other
    policy is wrapped by :func:`~commsched.policies.detected.detected` (its estimators learn
    changes by detection; ``"<name>-detected"`` unless a ``name`` is given).

    Parameters
    ----------
    kind : str
        A registered kind (:func:`policy_kinds`).
    slots_periodic, slots_predictive : int
        The network's ``K_per`` and ``K_pred``.
    delta : float
        Trigger threshold.
    field_name : str
        Dotted path named in error messages.
    **options
        The policy's own options from its ``[[policy]]`` table.

    Raises
    ------
    ConfigError
        For an unknown kind, an unknown option (the message lists the valid ones) or an
        invalid value.
    """
    check_choice(field_name, kind, policy_kinds())
    table = field_name.rsplit(".", 1)[0]
    changes = check_choice(f"{table}.changes", options.pop("changes", "known"), CHANGES)
    factory = POLICIES.factory(kind)
    if "changes" in inspect.signature(factory).parameters:
        options["changes"] = changes
    allowed = policy_options(kind)
    if allowed is not None:
        for key in options:
            if key not in allowed:
                raise ConfigError(f"{table}.{key}: unknown option of a {kind!r} policy; "
                                  f"expected one of: kind, {', '.join(allowed)}")
    if "delta" in options:
        delta = check_real(f"{table}.delta", options.pop("delta"), minimum=0.0)
    try:
        policy = factory(slots_periodic=slots_periodic, slots_predictive=slots_predictive,
                         delta=delta, **options)
    except TypeError as exc:  # an option the factory does not take
        raise ConfigError(f"{table}: invalid options for a {kind!r} policy ({exc})") from None
    if changes == "detected" and getattr(policy, "changes", "known") != "detected":
        policy = detected(policy, name=options.get("name"))
    return policy
