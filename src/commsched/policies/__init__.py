"""Schedulers and triggers: who transmits at each step (docs/semantics.md)."""

from .adaptive import Adaptive, AdaptiveState, simulation_criterion
from .base import Policy, PolicyContext, check_policy, make_policy, policy_kinds, register_policy
from .schedulers import Predictive, RoundRobin, round_robin_block, top_k_mask

__all__ = [
    "Adaptive",
    "AdaptiveState",
    "Policy",
    "PolicyContext",
    "Predictive",
    "RoundRobin",
    "check_policy",
    "make_policy",
    "policy_kinds",
    "register_policy",
    "round_robin_block",
    "simulation_criterion",
    "top_k_mask",
]
