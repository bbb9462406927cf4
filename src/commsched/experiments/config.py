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

from __future__ import annotations

import dataclasses
import inspect
import typing
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import MISSING, dataclass
from typing import Any

import numpy as np

from ..channels import Channel, channel_kinds, channel_options, make_channel
from ..detection import (
    CALIBRATIONS,
    CHANGES,
    DETECTION_METHODS,
    RATE_RANGE,
    DetectionSettings,
)
from ..errors import (
    ConfigError,
    as_matrix_stack,
    check_choice,
    check_covariance,
    check_int,
    check_mean,
    check_real,
)
from ..policies import base
from ..policies.base import policy_kinds

__all__ = [
    "COMMON_POLICY_OPTIONS",
    "RESETS",
    "ChangeSection",
    "ChannelSection",
    "DetectionSection",
    "ExpectSection",
    "Frozen",
    "GaussianNoise",
    "MatricesDynamics",
    "NetworkSection",
    "PluginSection",
    "PolicySection",
    "RandomUniformDynamics",
    "Record",
    "ScenarioSection",
    "TwoLevelNoise",
    "as_table",
    "as_tables",
    "freeze",
    "parse_noise",
    "plain",
    "policy_options",
]

#: ``scenario.reset``: what a delivered message resets the error to (docs/semantics.md).
RESETS = ("noise", "zero")
#: ``expect.winners`` entries.
EXPECT_WINNERS = ("tie", "round-robin", "predictive")
#: Policy kinds whose slot budget is ``K_pred`` (they pay for a priority exchange); every
#: other kind uses ``K_per``, and ``adaptive`` both.
PREDICTIVE_BUDGET = frozenset({"predictive", "random-priority"})
BOTH_BUDGETS = frozenset({"adaptive"})
#: Factory arguments that come from ``[network]``, not from the ``[[policy]]`` table.
_NETWORK_ARGUMENTS = ("slots_periodic", "slots_predictive")


# -- plain and frozen data -------------------------------------------------------------------

class Frozen(Mapping):
    """A read-only, picklable mapping (the options of a policy or channel, views of records).

    Parameters
    ----------
    items : mapping
        Keys and values; nested dicts and lists are frozen too (into :class:`Frozen` and
        tuples).
    """

    __slots__ = ("_items",)

    def __init__(self, items: Mapping[str, Any] = ()) -> None:
        object.__setattr__(self, "_items", {k: freeze(v) for k, v in dict(items).items()})

    def __getitem__(self, key: str) -> Any:
        return self._items[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError("a Frozen mapping is read-only")

    def __reduce__(self):
        return (Frozen, (self._items,))

    def __repr__(self) -> str:
        return f"Frozen({self._items!r})"


def freeze(value: Any) -> Any:
    """A read-only copy of plain data: mappings as :class:`Frozen`, lists as tuples, arrays
    as read-only copies.

    Parameters
    ----------
    value : any
    """
    if isinstance(value, Frozen):
        return value
    if isinstance(value, Mapping):
        return Frozen(value)
    if isinstance(value, (list, tuple)):
        return tuple(freeze(v) for v in value)
    if isinstance(value, np.ndarray):
        array = np.array(value)
        array.setflags(write=False)
        return array
    return value


def plain(value: Any) -> Any:
    """``value`` as plain JSON/TOML-ready data: records and mappings become dicts, arrays and
    tuples lists, numpy scalars Python numbers (a deep copy).

    Parameters
    ----------
    value : any
    """
    if isinstance(value, Record):
        return value.to_dict()
    if isinstance(value, PluginSection):
        return value.to_dict()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, Mapping):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def as_table(field: str, value: Any) -> dict[str, Any]:
    """A TOML table as a dict, or a :class:`ConfigError` naming ``field``.

    Parameters
    ----------
    field : str
        Dotted path of the table.
    value : any
    """
    if not isinstance(value, Mapping):
        raise ConfigError(f"{field}: expected a table, got {type(value).__name__}")
    return dict(value)


def as_tables(field: str, value: Any) -> list[dict[str, Any]]:
    """An array of tables (``[[field]]``); a single table counts as one.

    Parameters
    ----------
    field : str
        Dotted path of the array.
    value : any
    """
    if isinstance(value, Mapping):
        value = [value]
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{field}: expected an array of tables ([[{field}]]), got "
                          f"{type(value).__name__}")
    return [as_table(f"{field}[{i}]", item) for i, item in enumerate(value)]


def _refuse_unknown(field: str, table: Mapping, allowed: Sequence[str],
                    what: str = "unknown field") -> None:
    for key in table:
        if key not in allowed:
            raise ConfigError(f"{field}.{key}: {what}; expected one of {', '.join(allowed)}")


def _article(kind: str) -> str:
    return f"an {kind!r}" if kind[:1] in "aeiou" else f"a {kind!r}"


# -- value types: one check and one JSON Schema per kind of value ---------------------------

class Value:
    """How one field's value is read: a check naming the field, and its JSON Schema."""

    def check(self, field: str, value: Any) -> Any:
        """Return the value, converted, or raise :class:`ConfigError` naming ``field``."""
        return value

    def schema(self) -> dict[str, Any]:
        """The JSON Schema of the value."""
        return {}


@dataclass(frozen=True)
class Integer(Value):
    """An integer (not a bool, not a float), optionally bounded."""

    minimum: int | None = None
    maximum: int | None = None

    def check(self, field: str, value: Any) -> int:
        return check_int(field, value, minimum=self.minimum, maximum=self.maximum)

    def schema(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": "integer"}
        if self.minimum is not None:
            out["minimum"] = self.minimum
        if self.maximum is not None:
            out["maximum"] = self.maximum
        return out


@dataclass(frozen=True)
class Real(Value):
    """A finite number (an integer is accepted and converted), optionally bounded below."""

    minimum: float | None = None
    strict: bool = False

    def check(self, field: str, value: Any) -> float:
        return check_real(field, value, minimum=self.minimum, strict=self.strict)

    def schema(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": "number"}
        if self.minimum is not None:
            out["exclusiveMinimum" if self.strict else "minimum"] = self.minimum
        return out


class Fraction(Value):
    """A number in [0, 1]."""

    def check(self, field: str, value: Any) -> float:
        value = check_real(field, value, minimum=0.0)
        if value > 1:
            raise ConfigError(f"{field}: expected a fraction in [0, 1], got {value}")
        return value

    def schema(self) -> dict[str, Any]:
        return {"type": "number", "minimum": 0, "maximum": 1}


class Boolean(Value):
    """``true`` or ``false``."""

    def check(self, field: str, value: Any) -> bool:
        if not isinstance(value, (bool, np.bool_)):
            raise ConfigError(f"{field}: expected true or false, got {value!r}")
        return bool(value)

    def schema(self) -> dict[str, Any]:
        return {"type": "boolean"}


class Text(Value):
    """A string."""

    def check(self, field: str, value: Any) -> str:
        if not isinstance(value, str):
            raise ConfigError(f"{field}: expected a string, got {value!r}")
        return value

    def schema(self) -> dict[str, Any]:
        return {"type": "string"}


@dataclass(frozen=True)
class Choice(Value):
    """One of fixed strings (or of a registry's names: ``choices`` may be a callable)."""

    choices: tuple[str, ...] | Callable[[], Sequence[str]]

    def options(self) -> tuple[str, ...]:
        """The allowed values now."""
        return tuple(self.choices() if callable(self.choices) else self.choices)

    def check(self, field: str, value: Any) -> str:
        return check_choice(field, value, self.options())

    def schema(self) -> dict[str, Any]:
        options = self.options()
        return {"const": options[0]} if len(options) == 1 else {"enum": list(options)}


def _numeric(value: Any) -> bool:
    if isinstance(value, (bool, np.bool_)):
        return False
    if isinstance(value, (int, float, np.integer, np.floating)):
        return True
    if isinstance(value, np.ndarray):
        return value.dtype.kind in "iuf"
    if isinstance(value, (list, tuple)):
        return all(_numeric(v) for v in value)
    return False


class Numbers(Value):
    """A number or a (nested) list of numbers: a variance, a matrix, a stack of them.

    Returns a ``float`` or a read-only float array; shapes are checked by the record.
    """

    def check(self, field: str, value: Any) -> float | np.ndarray:
        if not _numeric(value):
            raise ConfigError(f"{field}: expected a number or a (nested) list of numbers, "
                              f"got {value!r}")
        try:
            array = np.array(value, dtype=float)
        except ValueError:
            raise ConfigError(f"{field}: expected a rectangular array of numbers (rows of "
                              f"equal length), got {value!r}") from None
        if not np.all(np.isfinite(array)):
            raise ConfigError(f"{field}: expected finite numbers, got {value!r}")
        if array.ndim == 0:
            return float(array)
        array.setflags(write=False)
        return array

    def schema(self) -> dict[str, Any]:
        return {"$ref": "#/definitions/numbers"}


class Indices(Value):
    """A non-empty list of 0-based system indices (range checked by the record)."""

    def check(self, field: str, value: Any) -> tuple[int, ...]:
        if (not isinstance(value, (list, tuple)) or not value
                or not all(isinstance(i, (int, np.integer)) and not isinstance(i, bool)
                           for i in value)):
            raise ConfigError(f"{field}: expected a non-empty list of 0-based system "
                              f"indices, got {value!r}")
        return tuple(int(i) for i in value)

    def schema(self) -> dict[str, Any]:
        return {"type": "array", "items": {"type": "integer", "minimum": 0}, "minItems": 1}


@dataclass(frozen=True)
class ListOf(Value):
    """A list whose entries are each of one value type."""

    item: Value

    def check(self, field: str, value: Any) -> tuple[Any, ...]:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{field}: expected a list, got {value!r}")
        return tuple(self.item.check(f"{field}[{i}]", v) for i, v in enumerate(value))

    def schema(self) -> dict[str, Any]:
        return {"type": "array", "items": self.item.schema()}


@dataclass(frozen=True)
class Table(Value):
    """A table whose keys are checked elsewhere (e.g. a channel update); a :class:`Frozen`."""

    json_schema: Callable[[], dict[str, Any]] | None = None

    def check(self, field: str, value: Any) -> Frozen:
        return Frozen(as_table(field, value))

    def schema(self) -> dict[str, Any]:
        return self.json_schema() if self.json_schema else {"type": "object"}


#: Options every policy kind may share, typed here; a kind's other options are checked by
#: its constructor.
COMMON_POLICY_OPTIONS: dict[str, Value] = {"name": Text(), "slots": Integer(minimum=1),
                                           "delta": Real(minimum=0.0),
                                           "changes": Choice(CHANGES)}


def entry(value: Value, default: Any = MISSING, *, doc: str, missing: str | None = None
          ) -> Any:
    """A record field: its value type, default (none: required) and one-line description.

    Parameters
    ----------
    value : Value
        How the field is checked and what its JSON Schema is.
    default : any, optional
        The default; without one the field is required.
    doc : str
        One line for the JSON Schema's ``description``.
    missing : str, optional
        The whole message for a missing required field (default: ``required field is
        missing``).
    """
    metadata = {"value": value, "doc": doc, "missing": missing}
    return dataclasses.field(default=default, metadata=metadata)


# -- records ---------------------------------------------------------------------------------

class Record:
    """Base of the section records: frozen dataclasses whose fields declare a :class:`Value`.

    Subclasses are ``@dataclass(frozen=True, kw_only=True, eq=False)``; a field whose
    default is ``None`` is optional and left out of :meth:`to_dict` when unset.
    """

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        """The keys of the section, in file order."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def read(cls, field: str, table: Any) -> dict[str, Any]:
        """Type-check one table: unknown keys, required keys, each value's type.

        Parameters
        ----------
        field : str
            Dotted path of the table (``"network"``, ``"change[0]"``).
        table : any
            The parsed TOML table.

        Returns
        -------
        dict
            The given fields, converted (absent ones are left to the defaults).
        """
        table = as_table(field, table)
        _refuse_unknown(field, table, cls.field_names())
        values: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            if f.name not in table or (table[f.name] is None and f.default is None):
                if f.default is MISSING:
                    raise ConfigError(f.metadata.get("missing")
                                      or f"{field}.{f.name}: required field is missing")
                continue
            values[f.name] = f.metadata["value"].check(f"{field}.{f.name}", table[f.name])
        return values

    def to_dict(self) -> dict[str, Any]:
        """The record as plain data, unset optional fields left out."""
        return {f.name: plain(getattr(self, f.name)) for f in dataclasses.fields(self)
                if getattr(self, f.name) is not None}

    def lookup(self, key: str) -> Any:
        """The value of the field ``key`` (``None`` if unset); ``KeyError`` if no such field."""
        if key not in self.field_names():
            raise KeyError(key)
        return getattr(self, key)

    @classmethod
    def schema(cls) -> dict[str, Any]:
        """The JSON Schema of the section's table."""
        properties, required = {}, []
        for f in dataclasses.fields(cls):
            prop = dict(f.metadata["value"].schema())
            prop["description"] = f.metadata["doc"]
            if f.default is MISSING:
                required.append(f.name)
            elif f.default is not None and f.name != "kind":
                prop["default"] = plain(f.default)
            properties[f.name] = prop
        out: dict[str, Any] = {"title": (cls.__doc__ or "").split("\n")[0],
                               "type": "object", "properties": properties,
                               "additionalProperties": False}
        if required:
            out["required"] = required
        return out


@dataclass(frozen=True, kw_only=True, eq=False)
class ScenarioSection(Record):
    """``[scenario]``: the fleet's size, the horizon, the Monte-Carlo settings, the threshold.

    Attributes
    ----------
    name, description : str
    systems : int
        ``N`` (at least 2).
    state_dim : int
        ``n``.
    steps, runs, seed : int
        Horizon ``T``, Monte-Carlo replicates ``R``, seed of everything random.
    delta : float
        Trigger threshold (paper eq. 4) of every policy without its own ``delta``.
    per_system : bool
        Keep per-system statistics.
    reset : {"noise", "zero"}
        What a delivered message resets the error to: the noise ``v(k)`` (the paper) or zero
        (the message carries the state at reception); see docs/semantics.md.
    """

    name: str | None = entry(Text(), None, doc="name of the scenario (output folder, titles)")
    description: str = entry(Text(), "", doc="free text, copied into summary.json")
    systems: int = entry(Integer(minimum=2), doc="number of systems N")
    state_dim: int = entry(Integer(minimum=1), doc="state dimension n")
    steps: int = entry(Integer(minimum=1), 300, doc="horizon T (steps per run)")
    runs: int = entry(Integer(minimum=1), 200, doc="Monte-Carlo runs")
    seed: int = entry(Integer(minimum=0), 1, doc="seed of everything random")
    delta: float = entry(Real(minimum=0.0), doc="trigger threshold on the squared error")
    per_system: bool = entry(Boolean(), False, doc="keep per-system statistics")
    reset: str = entry(Choice(RESETS), "noise",
                       doc="a delivered message resets the error to the noise v(k) (paper) "
                           "or to zero")

    @classmethod
    def parse(cls, field: str, table: Any) -> ScenarioSection:
        """Read and check the ``[scenario]`` table.

        Parameters
        ----------
        field : str
            Its dotted path, ``"scenario"``.
        table : any
        """
        return cls(**cls.read(field, table))


# -- dynamics --------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True, eq=False)
class RandomUniformDynamics(Record):
    """``[dynamics] kind = "random-uniform"``: entries of A drawn i.i.d. from U[low, high].

    Attributes
    ----------
    kind : str
    low, high : float
        Range of the entries.
    shared : bool
        One matrix for all systems, or one per system.
    stable : bool
        Redraw until the spectral radius is below 1.
    spectral_radius : float, optional
        Rescale each drawn matrix to this spectral radius.
    """

    kind: str = entry(Choice(("random-uniform",)), "random-uniform", doc="plant kind")
    low: float = entry(Real(), -1.0, doc="lower end of the entries' range")
    high: float = entry(Real(), 1.0, doc="upper end of the entries' range (> low)")
    shared: bool = entry(Boolean(), True, doc="one matrix shared by all systems")
    stable: bool = entry(Boolean(), False,
                         doc="redraw until the spectral radius is below 1")
    spectral_radius: float | None = entry(Real(minimum=0.0, strict=True), None,
                                          doc="rescale A to exactly this spectral radius")

    @classmethod
    def parse(cls, field: str, table: Any, *, systems: int, state_dim: int
              ) -> RandomUniformDynamics:
        """Read and check the table.

        Parameters
        ----------
        field : str
            ``"dynamics"``.
        table : any
        systems, state_dim : int
            ``N`` and ``n`` (unused: the draw has the right shape by construction).
        """
        record = cls(**cls.read(field, table))
        if not record.high > record.low:
            raise ConfigError(f"{field}.high: expected a number > {field}.low = {record.low}, "
                              f"got {record.high}")
        return record


@dataclass(frozen=True, kw_only=True, eq=False)
class MatricesDynamics(Record):
    """``[dynamics] kind = "matrices"``: A given, one matrix (shared) or one per system.

    Attributes
    ----------
    kind : str
    A : ndarray, shape (n, n) or (N, n, n)
    """

    kind: str = entry(Choice(("matrices",)), doc="plant kind")
    A: np.ndarray = entry(Numbers(), doc="one n x n matrix (shared) or a list of N matrices",
                          missing="dynamics.A: expected a matrix or a list of N matrices, "
                                  "got nothing")

    @classmethod
    def parse(cls, field: str, table: Any, *, systems: int, state_dim: int
              ) -> MatricesDynamics:
        """Read and check the table (square matrices of size ``n``, ``N`` of them if a list).

        Parameters
        ----------
        field : str
            ``"dynamics"``.
        table : any
        systems, state_dim : int
            ``N`` and ``n``.
        """
        values = cls.read(field, table)
        A = as_matrix_stack(f"{field}.A", values["A"], systems=systems, state_dim=state_dim)
        return cls(kind="matrices", A=freeze(A))


@dataclass(frozen=True, eq=False)
class PluginSection(Mapping):
    """A section resolved by a plant kind registered with its own ``validate`` (e.g. the
    cart-poles): read-only, indexed like the file's table.

    Attributes
    ----------
    data : Frozen
        The resolved table.
    """

    data: Frozen

    def __getitem__(self, key: str) -> Any:
        return self.data[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self.data)

    def __len__(self) -> int:
        return len(self.data)

    def lookup(self, key: str) -> Any:
        """The value of ``key``; ``KeyError`` if absent."""
        return self.data[key]

    def to_dict(self) -> dict[str, Any]:
        """The table as plain data."""
        return plain(self.data)


# -- noise -----------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True, eq=False)
class GaussianNoise(Record):
    """``[noise] kind = "gaussian"``: v_i(k) ~ N(mean_i, Sigma_i).

    Attributes
    ----------
    kind : str
    variance : float or ndarray, optional
        ``Sigma = variance I``: one variance, a list of ``N``, an (n, n) matrix or ``N`` of
        them (as given; 1.0 when neither this nor ``covariance`` is given).
    covariance : ndarray, shape (n, n) or (N, n, n), optional
        One covariance shared by all systems or ``N`` of them, as given (exclusive with
        ``variance``).
    mean : float or ndarray, optional
        A scalar, an ``n``-vector or an (N, n) array (as given).
    """

    kind: str = entry(Choice(("gaussian",)), "gaussian", doc="noise kind")
    variance: float | np.ndarray | None = entry(
        Numbers(), None, doc="variance (Sigma = variance I): a number, a list of N, an n x n "
                             "matrix or N of them (default 1)")
    covariance: np.ndarray | None = entry(
        Numbers(), None, doc="covariance: an n x n matrix or N of them (instead of variance)")
    mean: float | np.ndarray | None = entry(
        Numbers(), None, doc="noise mean: a number, a vector of n or an N x n array")

    @classmethod
    def parse(cls, field: str, table: Mapping, *, systems: int, state_dim: int
              ) -> GaussianNoise:
        """Read and check the table against the fleet's ``N`` and ``n``.

        Parameters
        ----------
        field : str
            ``"noise"``.
        table : mapping
        systems, state_dim : int
            ``N`` and ``n``.
        """
        values = cls.read(field, table)
        if "variance" in values and "covariance" in values:
            raise ConfigError(f"{field}: expected one of {field}.variance or "
                              f"{field}.covariance, got both")
        if "covariance" in values:
            check_covariance(f"{field}.covariance", values["covariance"], systems=systems,
                             state_dim=state_dim)
            # Kept as given (one shared matrix stays one): the fleet resolves it.
            values["covariance"] = freeze(np.asarray(values["covariance"], dtype=float))
        else:
            values.setdefault("variance", 1.0)
            check_covariance(f"{field}.variance", values["variance"], systems=systems,
                             state_dim=state_dim)
        if "mean" in values:
            check_mean(f"{field}.mean", values["mean"], systems=systems, state_dim=state_dim)
        return cls(**values)

    def covariance_argument(self, systems: int) -> float | np.ndarray:
        """What :class:`~commsched.LinearFleet` takes as ``covariance``.

        Parameters
        ----------
        systems : int
            ``N`` (unused; the same signature as :meth:`TwoLevelNoise.covariance_argument`).
        """
        return np.array(self.covariance) if self.covariance is not None else \
            np.asarray(self.variance, dtype=float)


@dataclass(frozen=True, kw_only=True, eq=False)
class TwoLevelNoise(Record):
    """``[noise] kind = "two-level"``: the last ``round(fraction N)`` systems have their
    variance multiplied by ``ratio``.

    Attributes
    ----------
    kind : str
    variance : float
        Variance of the nominal systems.
    ratio : float
        Factor of the disturbed systems' variance.
    fraction : float
        Fraction of disturbed systems, in [0, 1].
    mean : float or ndarray, optional
    """

    kind: str = entry(Choice(("two-level",)), doc="noise kind")
    variance: float = entry(Real(minimum=0.0), 0.01, doc="variance of the nominal systems")
    ratio: float = entry(Real(minimum=0.0), 10.0,
                         doc="factor on the variance of the disturbed systems")
    fraction: float = entry(Fraction(), 0.1,
                            doc="fraction of disturbed systems (the last round(fraction N))")
    mean: float | np.ndarray | None = entry(
        Numbers(), None, doc="noise mean: a number, a vector of n or an N x n array")

    @classmethod
    def parse(cls, field: str, table: Mapping, *, systems: int, state_dim: int
              ) -> TwoLevelNoise:
        """Read and check the table.

        Parameters
        ----------
        field : str
            ``"noise"``.
        table : mapping
        systems, state_dim : int
            ``N`` and ``n``.
        """
        record = cls(**cls.read(field, table))
        if record.mean is not None:
            check_mean(f"{field}.mean", record.mean, systems=systems, state_dim=state_dim)
        return record

    def covariance_argument(self, systems: int) -> np.ndarray:
        """The ``N`` variances, for :class:`~commsched.LinearFleet`'s ``covariance``.

        Parameters
        ----------
        systems : int
            ``N``.
        """
        variances = np.full(systems, self.variance)
        disturbed = int(round(self.fraction * systems))
        variances[systems - disturbed:] *= self.ratio
        return variances


NOISE_KINDS: dict[str, type[GaussianNoise] | type[TwoLevelNoise]] = {
    "gaussian": GaussianNoise, "two-level": TwoLevelNoise}


def parse_noise(field: str, table: Any, *, systems: int, state_dim: int
                ) -> GaussianNoise | TwoLevelNoise:
    """The ``[noise]`` record of a linear fleet, by its ``kind`` (default ``"gaussian"``).

    Parameters
    ----------
    field : str
        ``"noise"``.
    table : any
    systems, state_dim : int
        ``N`` and ``n``.
    """
    table = as_table(field, table)
    kind = check_choice(f"{field}.kind", table.get("kind", "gaussian"), tuple(NOISE_KINDS))
    return NOISE_KINDS[kind].parse(field, {**table, "kind": kind}, systems=systems,
                                   state_dim=state_dim)


# -- changes ---------------------------------------------------------------------------------

def _channel_update_schema() -> dict[str, Any]:
    options: list[str] = []
    for kind in channel_kinds():
        options += [o for o in channel_options(kind) if o not in options]
    properties: dict[str, Any] = {"kind": {"enum": list(channel_kinds()),
                                           "description": "channel kind from this step on"}}
    properties.update({o: {"$ref": "#/definitions/probabilities"} for o in options})
    return {"type": "object", "properties": properties, "additionalProperties": False,
            "description": "fields of [channel] that change (a new kind starts afresh)"}


@dataclass(frozen=True, kw_only=True, eq=False)
class ChangeSection(Record):
    """``[[change]]`` of a linear fleet: new values from ``step`` on, for some or all systems.

    Attributes
    ----------
    step : int
        In ``1 .. steps - 1``.
    systems : tuple of int, optional
        The systems that change (all when omitted).
    variance, covariance, mean, A : float or ndarray, optional
        New values, as for :class:`~commsched.Change`.
    channel : Frozen, optional
        Fields of ``[channel]`` that change from ``step`` on (for every system).
    """

    step: int = entry(Integer(), doc="first step with the new values, in 1..steps-1")
    systems: tuple[int, ...] | None = entry(Indices(), None,
                                            doc="0-based indices of the changing systems "
                                                "(default: all)")
    variance: float | np.ndarray | None = entry(Numbers(), None,
                                                doc="new variance (one, or one per changing "
                                                    "system)")
    covariance: np.ndarray | None = entry(Numbers(), None, doc="new covariance")
    mean: float | np.ndarray | None = entry(Numbers(), None, doc="new noise mean")
    A: np.ndarray | None = entry(Numbers(), None,
                                 doc="new A: one matrix or one per changing system")
    channel: Frozen | None = entry(Table(_channel_update_schema), None,
                                   doc="channel fields that change from this step on")

    @classmethod
    def parse(cls, field: str, table: Any, *, systems: int, state_dim: int, steps: int
              ) -> ChangeSection:
        """Read and check one change table.

        Parameters
        ----------
        field : str
            ``"change[j]"``.
        table : any
        systems, state_dim, steps : int
            ``N``, ``n`` and ``T``.
        """
        values = cls.read(field, table)
        step = values["step"]
        if not 0 < step < steps:
            raise ConfigError(f"{field}.step: expected a step in 1..{steps - 1} (inside the "
                              f"horizon scenario.steps = {steps}), got {step}")
        indices = values.get("systems")
        if indices is not None:
            bad = [i for i in indices if not 0 <= i < systems]
            if bad:
                raise ConfigError(f"{field}.systems: expected indices in 0..{systems - 1}, "
                                  f"got {bad[0]}")
        count = systems if indices is None else len(indices)
        if "variance" in values and "covariance" in values:
            raise ConfigError(f"{field}: expected one of variance or covariance, got both")
        for key in ("variance", "covariance"):
            if key in values:
                check_covariance(f"{field}.{key}", values[key], systems=count,
                                 state_dim=state_dim)
        if "mean" in values:
            check_mean(f"{field}.mean", values["mean"], systems=count, state_dim=state_dim)
        if "A" in values:
            A = as_matrix_stack(f"{field}.A", values["A"], state_dim=state_dim)
            if A.ndim == 3 and A.shape[0] != count:
                raise ConfigError(f"{field}.A: expected {count} matrices, one per changed "
                                  f"system, got {A.shape[0]}")
        return cls(**values)


# -- network, channel, policies, expectations -----------------------------------------------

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

    @classmethod
    def parse(cls, field: str, table: Any, *, systems: int,
              policies: Sequence[PolicySection]) -> NetworkSection:
        """Read the table and check ``K < N`` where a policy uses the value, ``K_pred <= K_per``.

        Parameters
        ----------
        field : str
            ``"network"``.
        table : any
        systems : int
            ``N``.
        policies : sequence of PolicySection
            The scenario's policies (which of them use which slot count).
        """
        record = cls(**cls.read(field, table))
        for key in ("slots_periodic", "slots_predictive"):
            users = sorted({p.kind for p in policies if key in p.network_slots()})
            value = getattr(record, key)
            if users and value >= systems:
                raise ConfigError(f"{field}.{key}: expected fewer slots than systems (K < N = "
                                  f"{systems}) for {', '.join(users)}, got {value}")
        if record.slots_predictive > record.slots_periodic:
            raise ConfigError(
                f"{field}.slots_predictive: expected at most {field}.slots_periodic = "
                f"{record.slots_periodic} (priorities cost bandwidth, K_pred <= K_per), got "
                f"{record.slots_predictive}")
        return record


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


def _factory(kind: str) -> Callable[..., Any]:
    # The policy registry has no public accessor for its factories (only make_policy).
    return base._REGISTRY[kind]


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
    factory = _factory(kind)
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
             and name not in (*_NETWORK_ARGUMENTS, "self")]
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
            _refuse_unknown(field, table, ("kind", *allowed),
                            f"unknown option of {_article(kind)} policy")
        given = {key: table.pop(key) for key in COMMON_POLICY_OPTIONS if key in table}
        common = {key: COMMON_POLICY_OPTIONS[key].check(f"{field}.{key}", value)
                  for key, value in given.items() if value is not None}
        return cls(kind=kind, **common, options=Frozen(table))

    def network_slots(self) -> tuple[str, ...]:
        """The ``[network]`` fields this policy's slot budget comes from."""
        if self.kind in BOTH_BUDGETS:
            return ("slots_periodic", "slots_predictive")
        if self.slots is not None:
            return ()
        return ("slots_predictive",) if self.kind in PREDICTIVE_BUDGET else ("slots_periodic",)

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
        if self.kind in PREDICTIVE_BUDGET and self.slots > network.slots_periodic:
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


@dataclass(frozen=True, kw_only=True, eq=False)
class DetectionSection(Record):
    """``[detection]``: how the sensors of policies with ``changes = "detected"`` detect
    changes and re-identify their models (docs/semantics.md).

    Attributes: those of :class:`~commsched.detection.DetectionSettings`.
    """

    method: str = entry(Choice(DETECTION_METHODS), "cusum",
                        doc="the detector: a two-sided CUSUM on the normalised squared "
                            "residual of the sensor's model")
    false_alarm_rate: float = entry(
        Real(minimum=0.0, strict=True), 1e-3,
        doc=f"alarms per system per step while the model holds, in [{RATE_RANGE[0]:g}, "
            f"{RATE_RANGE[1]:g}] (calibrated by the chi-square distribution)")
    window: int = entry(Integer(minimum=1), 50,
                        doc="transitions of data after an alarm for the re-identification")
    shift: float = entry(Real(minimum=1.0, strict=True), 2.0,
                         doc="covariance ratio (up and down) the CUSUM is tuned to")
    test_level: float = entry(Real(minimum=0.0, strict=True), 0.01,
                              doc="level of each test that decides whether the model "
                                  "changed (Wilks' test of A, scale, mean)")
    announcement: str | int = entry(
        AutoOrCount(), "auto",
        doc="messages a new model takes in place of states: auto (n numbers a message; "
            "a new scale rides on a state message) or a fixed count (0: free)")
    refine_window: int = entry(Integer(minimum=0), 0,
                               doc="0, or the steps after an alarm from which a "
                                   "re-identified model is estimated once more (> window)")
    calibration: str = entry(Choice(CALIBRATIONS), "chi-square",
                             doc="thresholds and test distributions from the chi-square "
                                 "distribution, or from simulated runs of the plant "
                                 "without its changes")

    @classmethod
    def parse(cls, field: str, table: Any) -> DetectionSection:
        """Read the table; relations between the fields are checked by the settings.

        Parameters
        ----------
        field : str
            ``"detection"``.
        table : any
        """
        record = cls(**cls.read(field, table))
        record.build()
        return record

    def build(self) -> DetectionSettings:
        """The :class:`~commsched.detection.DetectionSettings`."""
        return DetectionSettings(**self.to_dict())


@dataclass(frozen=True, kw_only=True, eq=False)
class ExpectSection(Record):
    """``[expect]``: the paper's claim about the scenario, checked after a run.

    Attributes
    ----------
    winners : tuple of str
        Per phase ``"tie"``, ``"round-robin"`` or ``"predictive"``.
    tie_tolerance : float
        Relative difference below which the schemes count as close.
    claim : str
        The claim in words.
    """

    winners: tuple[str, ...] = entry(ListOf(Choice(EXPECT_WINNERS)),
                                     doc="expected winner per phase")
    tie_tolerance: float = entry(Real(minimum=0.0), 0.1,
                                 doc="relative difference below which the schemes tie")
    claim: str = entry(Text(), "", doc="the claim in words")

    @classmethod
    def parse(cls, field: str, table: Any, *, phases: int) -> ExpectSection | None:
        """Read the table (``None`` for an empty one); one winner per phase.

        Parameters
        ----------
        field : str
            ``"expect"``.
        table : any
        phases : int
            Number of phases of the scenario.
        """
        table = as_table(field, table)
        if not table:
            return None
        if not isinstance(table.get("winners"), (list, tuple)) or \
                len(table["winners"]) != phases:
            raise ConfigError(f"{field}.winners: expected a list of {phases} entries (one per "
                              f"phase), got {table.get('winners')!r}")
        return cls(**cls.read(field, table))
