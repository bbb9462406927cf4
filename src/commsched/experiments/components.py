"""The records of the sections that name a component, whose options come from the
component's registered factory: ``[channel]``, ``[[policy]]`` and ``[detection]``."""

from __future__ import annotations

import dataclasses
import inspect
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from ..channels import Channel, make_channel
from ..detection import (
    CALIBRATIONS,
    CHANGES,
    RATE_RANGE,
    DetectionSettings,
    detection_methods,
)
from ..errors import (
    ConfigError,
    check_choice,
    check_int,
)
from ..policies.base import policy_budget, policy_kinds
from ..registry import DETECTORS, POLICIES
from .records import (
    Boolean,
    Choice,
    Frozen,
    Integer,
    Real,
    Record,
    Text,
    Value,
    article,
    as_table,
    entry,
    plain,
    refuse_unknown,
)

__all__ = ["COMMON_POLICY_OPTIONS", "AutoOrCount", "ChannelSection", "DetectionSection",
           "NetworkSection", "PolicySection", "policy_options"]

@dataclass(frozen=True, kw_only=True, eq=False)
class NetworkSection(Record):
    """``[network]``: the slots per step of each scheme.

    Attributes
    ----------
    slots_periodic : int
        ``K_per``: slots of the schedulers without a priority exchange (round-robin).
    slots_predictive : int
        ``K_pred <= K_per``: slots left after predictive triggering's priority exchange.
    """

    slots_periodic: int = entry(Integer(minimum=1), doc="K_per: slots per step of periodic "
                                                         "schedulers (K_per < N)")
    slots_predictive: int = entry(Integer(minimum=1),
                                  doc="K_pred: slots per step left after the priority "
                                      "exchange (K_pred <= K_per)")

    def checked(self, field: str, *, systems: int, policies: Sequence[PolicySection],
                **fleet: Any) -> NetworkSection:
        """``K < N`` where one of the scenario's ``policies`` uses the value, and
        ``K_pred <= K_per``."""
        for key in ("slots_periodic", "slots_predictive"):
            users = sorted({p.kind for p in policies if key in p.network_slots()})
            value = getattr(self, key)
            if users and value >= systems:
                raise ConfigError(f"{field}.{key}: expected fewer slots than systems (K < N = "
                                  f"{systems}) for {', '.join(users)}, got {value}")
        if self.slots_predictive > self.slots_periodic:
            raise ConfigError(
                f"{field}.slots_predictive: expected at most {field}.slots_periodic = "
                f"{self.slots_periodic} (priorities cost bandwidth, K_pred <= K_per), got "
                f"{self.slots_predictive}")
        return self


#: Options every ``[[policy]]`` table may give, whatever its kind.
COMMON_POLICY_OPTIONS: dict[str, Value] = {"name": Text(), "slots": Integer(minimum=1),
                                           "delta": Real(minimum=0.0),
                                           "changes": Choice(CHANGES)}


@dataclass(frozen=True, eq=False)
class ChannelSection(Record):
    """``[channel]``: whether a transmitted message is delivered (docs/semantics.md).

    Attributes
    ----------
    kind : str
        A registered channel kind (:func:`commsched.channels.channel_kinds`).
    options : Frozen
        The kind's fields, resolved (defaults filled in, as the channel describes itself).
    """

    kind: str = "ideal"
    options: Frozen = dataclasses.field(default_factory=Frozen)

    @classmethod
    def parse(cls, field: str, table: Any, *, systems: int) -> ChannelSection:
        """Build the channel once (values, unknown options) and lower it for ``N`` systems
        (lengths of per-system lists).

        Parameters
        ----------
        field : str
            ``"channel"`` or ``"change[j].channel"``.
        table : any
        systems : int
            ``N``.
        """
        table = as_table(field, table)
        kind = table.pop("kind", "ideal")
        channel = make_channel(kind, field_name=field, **table)
        try:
            channel.lower(systems)
        except ConfigError as exc:
            message = str(exc)
            if field != "channel" and message.startswith("channel."):
                raise ConfigError(field + message[len("channel"):]) from None
            raise
        described = channel.describe()
        options = {**table, **{k: v for k, v in described.items() if k != "kind"}}
        return cls(kind=kind, options=Frozen(plain(options)))

    def build(self) -> Channel:
        """The :class:`~commsched.channels.Channel`."""
        return make_channel(self.kind, **plain(self.options))

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, **plain(self.options)}

    def lookup(self, key: str) -> Any:
        if key == "kind":
            return self.kind
        return self.options[key]

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return ("kind",)


def _hints(function: Callable[..., Any]) -> dict[str, Any]:
    try:
        return typing.get_type_hints(function)
    except Exception:  # an annotation that does not resolve: no types, names still known
        return {}


def policy_options(kind: str) -> dict[str, Any] | None:
    """The options a ``[[policy]]`` table of ``kind`` may give, with their annotations.

    The options are the keyword arguments of the kind's registered factory other than the
    ``[network]`` slot counts; a factory that forwards ``**options`` to the policy class it
    returns (its return annotation) takes that class's constructor arguments. ``delta`` is
    always an option (the scenario supplies it otherwise). ``None`` when the options cannot
    be known (the factory's own checks then apply).

    Parameters
    ----------
    kind : str
        A registered policy kind (:func:`commsched.policies.policy_kinds`).

    Returns
    -------
    dict or None
        Option name -> annotation (``typing.Any`` where none), ``name``, ``slots`` and
        ``delta`` first.
    """
    factory = POLICIES.factory(kind)
    sources: list[Callable[..., Any]] = [factory]
    parameters = dict(inspect.signature(factory).parameters)
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values()):
        target = _hints(factory).get("return")
        if not inspect.isclass(target):
            return None
        sources.append(target.__init__)
        parameters.update(inspect.signature(target.__init__).parameters)
    hints: dict[str, Any] = {}
    for source in reversed(sources):
        hints.update(_hints(source))
    names = [name for name, p in parameters.items()
             if p.kind in (inspect.Parameter.KEYWORD_ONLY,
                           inspect.Parameter.POSITIONAL_OR_KEYWORD)
             and name not in (*POLICIES.reserved, "self")]
    for common in ("delta", "changes"):
        if common not in names:
            names.append(common)
    ordered = [n for n in COMMON_POLICY_OPTIONS if n in names] + \
        [n for n in names if n not in COMMON_POLICY_OPTIONS]
    return {name: hints.get(name, Any) for name in ordered}


@dataclass(frozen=True, eq=False)
class PolicySection(Record):
    """``[[policy]]``: one policy, by kind, with its options.

    Attributes
    ----------
    kind : str
        A registered policy kind (:func:`commsched.policies.policy_kinds`).
    name : str, optional
        Result name (the policy's default otherwise).
    slots : int, optional
        Own slot count, instead of ``network.slots_periodic`` (or ``slots_predictive`` for
        predictive-type kinds); ``K < N``, and ``<= network.slots_periodic`` for those.
    delta : float, optional
        Own trigger threshold instead of ``scenario.delta``.
    changes : {"known", "detected"}, optional
        How the policy's estimators learn of a change: the plant's model (default) or by
        the sensors' detection and re-identification (``[detection]``).
    options : Frozen
        The kind's own options (checked by its constructor when the scenario loads).
    """

    kind: str
    name: str | None = None
    slots: int | None = None
    delta: float | None = None
    changes: str | None = None
    options: Frozen = dataclasses.field(default_factory=Frozen)

    @classmethod
    def parse(cls, field: str, table: Any) -> PolicySection:
        """Read one policy table: its kind, unknown options, the shared options' types.

        Parameters
        ----------
        field : str
            ``"policy[j]"``.
        table : any
        """
        table = as_table(field, table)
        kinds = policy_kinds()
        if "kind" not in table:
            raise ConfigError(f"{field}.kind: required field is missing; expected one of "
                              f"{', '.join(kinds)}")
        kind = check_choice(f"{field}.kind", table.pop("kind"), kinds)
        allowed = policy_options(kind)
        if allowed is not None:
            refuse_unknown(field, table, ("kind", *allowed),
                            f"unknown option of {article(kind)} policy")
        given = {key: table.pop(key) for key in COMMON_POLICY_OPTIONS if key in table}
        common = {key: COMMON_POLICY_OPTIONS[key].check(f"{field}.{key}", value)
                  for key, value in given.items() if value is not None}
        return cls(kind=kind, **common, options=Frozen(table))

    def network_slots(self) -> tuple[str, ...]:
        """The ``[network]`` fields this policy's slot budget comes from."""
        budget = policy_budget(self.kind)
        if len(budget) > 1:
            return budget
        return () if self.slots is not None else budget

    def check_slots(self, field: str, *, systems: int, network: NetworkSection) -> None:
        """An own ``slots`` obeys what ``[network]`` does: ``K < N``, and ``K_pred <= K_per``
        for predictive-type kinds.

        Parameters
        ----------
        field : str
            ``"policy[j]"``.
        systems : int
            ``N``.
        network : NetworkSection
        """
        if self.slots is None:
            return
        if self.slots >= systems:
            raise ConfigError(f"{field}.slots: expected fewer slots than systems (K < N = "
                              f"{systems}), got {self.slots}")
        if policy_budget(self.kind) == ("slots_predictive",) and \
                self.slots > network.slots_periodic:
            raise ConfigError(
                f"{field}.slots: expected at most network.slots_periodic = "
                f"{network.slots_periodic} (priorities cost bandwidth, K_pred <= K_per), got "
                f"{self.slots}")

    def factory_options(self) -> dict[str, Any]:
        """Keyword arguments for the kind's factory besides the slot counts and ``delta``."""
        given = {key: getattr(self, key) for key in ("name", "slots", "changes")
                 if getattr(self, key) is not None}
        return {**given, **plain(self.options)}

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"kind": self.kind}
        out.update({key: getattr(self, key) for key in COMMON_POLICY_OPTIONS
                    if getattr(self, key) is not None})
        out.update(plain(self.options))
        return out

    def lookup(self, key: str) -> Any:
        if key in ("kind", *COMMON_POLICY_OPTIONS):
            return getattr(self, key)
        return self.options[key]

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return ("kind", *COMMON_POLICY_OPTIONS)


class AutoOrCount(Value):
    """``"auto"`` or an integer >= 0."""

    def check(self, field: str, value: Any) -> str | int:
        if isinstance(value, str):
            return check_choice(field, value, ("auto",))
        return check_int(field, value, minimum=0)

    def schema(self) -> dict[str, Any]:
        return {"anyOf": [{"const": "auto"}, {"type": "integer", "minimum": 0}]}


#: The defaults of ``[detection]``: those of the settings it builds.
_DETECTION = {f.name: f.default for f in dataclasses.fields(DetectionSettings)
              if f.default is not dataclasses.MISSING}


@dataclass(frozen=True, kw_only=True, eq=False)
class DetectionSection(Record):
    """``[detection]``: how the sensors of policies with ``changes = "detected"`` detect
    changes and re-identify their models (docs/semantics.md).

    Attributes: those of :class:`~commsched.detection.DetectionSettings` (and its
    defaults); a method's own options sit in the table beside them.
    """

    method: str = entry(Choice(detection_methods), _DETECTION["method"],
                        doc="the detection method (cusum: a two-sided CUSUM on the "
                            "normalised squared residual of the sensor's model)")
    false_alarm_rate: float = entry(
        Real(minimum=0.0, strict=True), _DETECTION["false_alarm_rate"],
        doc=f"alarms per system per step while the model holds, in [{RATE_RANGE[0]:g}, "
            f"{RATE_RANGE[1]:g}] (calibrated by the chi-square distribution)")
    window: int = entry(Integer(minimum=1), _DETECTION["window"],
                        doc="transitions of data after an alarm for the re-identification")
    shift: float = entry(Real(minimum=1.0, strict=True), _DETECTION["shift"],
                         doc="covariance ratio (up and down) the CUSUM is tuned to")
    test_level: float = entry(Real(minimum=0.0, strict=True), _DETECTION["test_level"],
                              doc="level of each test that decides whether the model "
                                  "changed (Wilks' test of A, scale, mean)")
    announcement: str | int = entry(
        AutoOrCount(), _DETECTION["announcement"],
        doc="messages a new model takes in place of states: auto (n numbers a message; "
            "a new scale rides on a state message) or a fixed count (0: free)")
    refine_window: int = entry(Integer(minimum=0), _DETECTION["refine_window"],
                               doc="0, or the steps after an alarm from which a "
                                   "re-identified model is estimated once more (> window)")
    provisional: bool = entry(Boolean(), _DETECTION["provisional"],
                              doc="whether the estimators take a provisional model at an "
                                  "alarm with strong evidence (the covariance rescaled by "
                                  "the alarm step's own) until the window re-identifies")
    calibration: str = entry(Choice(CALIBRATIONS), _DETECTION["calibration"],
                             doc="thresholds and test distributions from the chi-square "
                                 "distribution, or from simulated runs of the plant "
                                 "without its changes")
    options: Frozen = dataclasses.field(default_factory=Frozen)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(name for name in super().field_names() if name != "options")

    @classmethod
    def parse(cls, field: str, table: Any) -> DetectionSection:
        """Read the table (the method's own options are the keys besides the fields);
        relations between the fields, and the method's options, are checked by the
        settings.

        Parameters
        ----------
        field : str
            ``"detection"``.
        table : any
        """
        table = as_table(field, table)
        method = table.get("method", _DETECTION["method"])
        own = {key: table.pop(key) for key in list(table) if key not in cls.field_names()}
        if own:
            check_choice(f"{field}.method", method, detection_methods())
            options = DETECTORS.options(method)
            if options is not None:
                refuse_unknown(field, own, [*cls.field_names(),
                                            *(o for o in options if o != "shift")])
        record = cls(**cls.read(field, table), options=Frozen(own))
        record.build()
        return record

    def build(self) -> DetectionSettings:
        """The :class:`~commsched.detection.DetectionSettings`."""
        fixed = {name: getattr(self, name) for name in self.field_names()}
        return DetectionSettings(**fixed, options=plain(self.options))

    def to_dict(self) -> dict[str, Any]:
        return {**{name: plain(getattr(self, name)) for name in self.field_names()},
                **plain(self.options)}

    def lookup(self, key: str) -> Any:
        if key in self.field_names():
            return getattr(self, key)
        return self.options[key]

    @classmethod
    def schema(cls) -> dict[str, Any]:
        out = {**super().schema()}
        properties = {k: v for k, v in out["properties"].items() if k != "options"}
        # The registered methods' own options (any value: the method checks it).
        for kind in detection_methods():
            for option in DETECTORS.options(kind) or ():
                properties.setdefault(option, {"description": f"an option of the {kind!r} "
                                                              f"detection method"})
        out["properties"] = properties
        return out
