"""Schedulers and triggers: who transmits at each step (docs/semantics.md).

A scheduler lowers itself to a shape both engines implement (:mod:`.shapes`): subclass
:class:`ShapedPolicy` and return a :class:`CyclicTable` or a :class:`TopK` (see
``docs/extending.md``), or subclass :class:`Policy` for a numpy-only scheduler.

The adaptive policy, which simulates its candidates to choose among them, sits above the
engine and the criteria: :mod:`commsched.policies.adaptive` (and ``commsched.Adaptive``).
"""

from .age import MaxAge, Whittle, age_costs, whittle_index
from .base import (
    Policy,
    PolicyContext,
    ShapedPolicy,
    ShapedState,
    check_policy,
    check_slots,
    policy_budget,
    policy_kinds,
    policy_options,
    register_policy,
)
from .contention import Aloha
from .detected import detected
from .factory import make_policy
from .periodic import OptimisedPeriodic, PeriodicSchedule, optimise_schedule
from .priority import RandomPriority
from .schedulers import ORDERS, Predictive, RoundRobin, round_robin_block
from .shapes import (
    SCORES,
    CyclicTable,
    RandomAccess,
    Segment,
    TopK,
    exponentials,
    priority_keys,
    top_k_mask,
)
from .variance import VarianceBased

__all__ = [
    "ORDERS",
    "SCORES",
    "MaxAge",
    "OptimisedPeriodic",
    "PeriodicSchedule",
    "Whittle",
    "Aloha",
    "CyclicTable",
    "Policy",
    "PolicyContext",
    "Predictive",
    "RandomAccess",
    "RandomPriority",
    "RoundRobin",
    "Segment",
    "ShapedPolicy",
    "ShapedState",
    "TopK",
    "VarianceBased",
    "age_costs",
    "check_policy",
    "check_slots",
    "detected",
    "exponentials",
    "make_policy",
    "optimise_schedule",
    "policy_budget",
    "policy_kinds",
    "policy_options",
    "priority_keys",
    "register_policy",
    "round_robin_block",
    "top_k_mask",
    "whittle_index",
]
