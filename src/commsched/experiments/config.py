"""Typed, frozen records of the scenario format, one per section, parsed once at the boundary.

Each section of a scenario file becomes one immutable record: ``[scenario]``
(:class:`ScenarioSection`), ``[dynamics]`` (:class:`RandomUniformDynamics`,
:class:`MatricesDynamics`, or :class:`PluginSection` for plant kinds registered by other
modules), ``[noise]`` (:class:`GaussianNoise`, :class:`TwoLevelNoise`), ``[[change]]``
(:class:`ChangeSection`), ``[network]`` (:class:`NetworkSection`), ``[channel]``
(:class:`ChannelSection`), ``[[policy]]`` (:class:`PolicySection`) and ``[expect]``
(:class:`ExpectSection`). :class:`~commsched.experiments.scenario.Scenario` holds them.

A record field declares its value type (:class:`Integer`, :class:`Real`, :class:`Numbers`,
...) in its metadata. The one declaration does two jobs: it checks the file's value, with a
message that names the field by dotted path (``scenario.runs: expected an integer >= 1, got
0``), and it gives the field's JSON Schema (:mod:`commsched.experiments.schema`). Checks that
relate fields (``K_pred <= K_per``, a list of ``N`` values, a change step inside the horizon)
are in each record's ``parse``. Unknown keys are refused everywhere with the list of valid
ones.

Policies and channels are open registries: a ``[[policy]]`` table holds the options of its
kind (the keyword arguments of the kind's factory, found by introspection, see
:func:`policy_options`), and a ``[channel]`` table the options of its channel kind
(:func:`commsched.channels.channel_options`). The options every policy shares (``name``,
``slots``, ``delta``) are typed here; the kind's own options are checked by the policy's
constructor when the scenario is loaded.
"""

from ..pipeline import RESETS
from . import components, records, sections
from .components import *  # noqa: F403 (this module gathers the three)
from .records import *  # noqa: F403
from .sections import *  # noqa: F403

__all__ = ["RESETS", *records.__all__, *sections.__all__, *components.__all__]
