"""The typed-record framework of the scenario format: frozen data, value types that
check a file's value and give its JSON Schema, and :class:`Record`, a section's record
(the sections themselves: :mod:`.sections`, :mod:`.components`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import MISSING, dataclass
from typing import Any, Self

import numpy as np

from ..errors import (
    ConfigError,
    check_bool,
    check_choice,
    check_int,
    check_real,
)

__all__ = ["Boolean", "Choice", "Fraction", "Frozen", "Indices", "Integer", "ListOf", "Numbers",
           "PluginSection", "Real", "Record", "Table", "Text", "Value", "article", "as_table",
           "as_tables", "entry", "freeze", "plain", "refuse_unknown"]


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
        return (type(self), (self._items,))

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


def refuse_unknown(field: str, table: Mapping, allowed: Sequence[str],
                    what: str = "unknown field") -> None:
    for key in table:
        if key not in allowed:
            raise ConfigError(f"{field}.{key}: {what}; expected one of {', '.join(allowed)}")


def article(kind: str) -> str:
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
        return check_bool(field, value)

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
    def _entries(cls) -> list[dataclasses.Field]:
        """The fields that are the section's keys (each declared by :func:`entry`)."""
        names = cls.field_names()
        return [f for f in dataclasses.fields(cls) if f.name in names]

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
        refuse_unknown(field, table, cls.field_names())
        values: dict[str, Any] = {}
        for f in cls._entries():
            if f.name not in table or (table[f.name] is None and f.default is None):
                if f.default is MISSING:
                    raise ConfigError(f.metadata.get("missing")
                                      or f"{field}.{f.name}: required field is missing")
                continue
            values[f.name] = f.metadata["value"].check(f"{field}.{f.name}", table[f.name])
        return values

    @classmethod
    def parse(cls, field: str, table: Any, **fleet: Any) -> Self:
        """Read one table (:meth:`read`) and check the record (:meth:`checked`).

        Parameters
        ----------
        field : str
            Dotted path of the table, for messages.
        table : any
            The parsed TOML table.
        **fleet
            What the section's checks compare its values with: ``systems`` (``N``),
            ``state_dim`` (``n``), ``steps`` (``T``), ``phases``, as the section needs.
        """
        return cls(**cls.read(field, table)).checked(field, **fleet)

    @classmethod
    def parse_optional(cls, field: str, table: Any, **fleet: Any) -> Self | None:
        """:meth:`parse`, or ``None`` for an empty or absent table (a section that may be
        left out, and then means "none")."""
        table = as_table(field, table)
        return cls.parse(field, table, **fleet) if table else None

    def checked(self, field: str, **fleet: Any) -> Self:
        """The record after the checks that relate its fields to each other or to the
        fleet (a :class:`~commsched.errors.ConfigError` naming the field otherwise); a
        check may return a converted copy. The base checks nothing."""
        return self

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
        for f in cls._entries():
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


class PluginSection(Frozen):
    """A section resolved by a plant kind registered with its own ``validate`` (e.g. the
    cart-poles): read-only, indexed like the file's table.

    Parameters
    ----------
    items : mapping
        The resolved table.
    """

    __slots__ = ()

    def lookup(self, key: str) -> Any:
        """The value of ``key``; ``KeyError`` if absent."""
        return self[key]

    def to_dict(self) -> dict[str, Any]:
        """The table as plain data."""
        return {key: plain(value) for key, value in self.items()}
