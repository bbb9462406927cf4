"""The JSON Schema of scenario and sweep files, generated from the scenario records.

One schema describes both formats: a sweep file is a scenario file plus a ``[sweep]``
table, so the top level is a scenario whose ``sweep`` table is optional; the definitions
``scenario_file`` and ``sweep_file`` are the two formats on their own. The schema follows
draft 07 (what TOML editors such as taplo / Even Better TOML validate against) and is
written to ``docs/scenario.schema.json``; see ``docs/scenario-schema.md``. Regenerate it
after changing a record, or registering a policy, channel or plant kind::

    python -m commsched.experiments.schema              # writes docs/scenario.schema.json
    python -m commsched.experiments.schema --check      # exit 1 if the file is stale

The schema checks structure, names and types. What relates fields (``K < N``,
``K_pred <= K_per``, lists of ``N`` values, change steps inside the horizon, the options of
kinds registered without a known signature) is checked by the loader.
"""

from __future__ import annotations

import argparse
import collections.abc
import json
import sys
import types
import typing
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..channels import channel_kinds, channel_options
from ..policies.base import policy_kinds
from .config import (
    COMMON_POLICY_OPTIONS,
    ChangeSection,
    DetectionSection,
    ExpectSection,
    GaussianNoise,
    GustSection,
    NetworkSection,
    ScenarioSection,
    SensingSection,
    TwoLevelNoise,
    policy_options,
)
from .scenario import SECTIONS, plant_kind, plant_kinds
from .sweep_table import PlotSettings, SweepSection

__all__ = ["DEFAULT_PATH", "main", "scenario_schema", "schema_text"]

#: Where the schema lives in the repository (relative to its root).
DEFAULT_PATH = Path("docs") / "scenario.schema.json"
_DRAFT = "http://json-schema.org/draft-07/schema#"
#: The built-in channels' options are all per-system probabilities (``channels.py``).
_PROBABILITY_OPTIONS = frozenset({"loss", "good_to_bad", "bad_to_good", "loss_good",
                                  "loss_bad"})
_COMMON_DOCS = {"name": "result name (default: the policy's own)",
                "slots": "own slot count instead of [network]'s (K < N; K_pred <= K_per for "
                         "predictive-type kinds)",
                "delta": "own trigger threshold instead of scenario.delta",
                "changes": "how the policy's estimators learn of a change: known (the "
                           "plant's model) or detected (the sensors' detection, [detection])"}


def _ref(name: str) -> dict[str, str]:
    return {"$ref": f"#/definitions/{name}"}


def _tagged(prefix: str, kinds: Sequence[str], default: str | None = None,
            description: str = "") -> dict[str, Any]:
    """A table whose ``kind`` selects its definition ``prefix.kind`` (if/then per kind)."""
    branches: list[dict[str, Any]] = [
        {"if": {"properties": {"kind": {"const": kind}}, "required": ["kind"]},
         "then": _ref(f"{prefix}.{kind}")} for kind in kinds]
    out: dict[str, Any] = {"type": "object", "properties": {"kind": {"enum": list(kinds)}}}
    if description:
        out["description"] = description
    if default is None:
        out["required"] = ["kind"]
    else:
        branches.append({"if": {"not": {"required": ["kind"]}},
                         "then": _ref(f"{prefix}.{default}")})
    out["allOf"] = branches
    return out


def _annotation(annotation: Any) -> dict[str, Any]:
    """The JSON Schema of a policy option from its type annotation (``{}`` when unknown)."""
    if annotation is bool:
        return {"type": "boolean"}
    if annotation is int:
        return {"type": "integer"}
    if annotation is float:
        return {"type": "number"}
    if annotation is str:
        return {"type": "string"}
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Literal:
        return {"enum": list(args)}
    if origin in (typing.Union, types.UnionType):
        options = [_annotation(a) for a in args if a is not type(None)]
        if any(not option for option in options):
            return {}
        return options[0] if len(options) == 1 else {"anyOf": options}
    if origin in (dict, collections.abc.Mapping):
        return {"type": "object"}
    if origin in (list, tuple, collections.abc.Sequence):
        items = _annotation(args[0]) if args else {}
        return {"type": "array", "items": items} if items else {"type": "array"}
    return {}


def _policy(kind: str) -> dict[str, Any]:
    properties: dict[str, Any] = {"kind": {"const": kind}}
    options = policy_options(kind)
    if options is None:  # a factory without a known signature checks its own options
        return {"type": "object", "properties": properties, "required": ["kind"]}
    for name, annotation in options.items():
        if name in _COMMON_DOCS:
            properties[name] = {**COMMON_POLICY_OPTIONS[name].schema(),
                                "description": _COMMON_DOCS[name]}
        else:
            properties[name] = _annotation(annotation)
    return {"title": f"[[policy]] kind = {kind!r}", "type": "object",
            "properties": properties, "required": ["kind"], "additionalProperties": False}


def _channel(kind: str) -> dict[str, Any]:
    properties: dict[str, Any] = {"kind": {"const": kind}}
    for option in channel_options(kind):
        properties[option] = _ref("probabilities") if option in _PROBABILITY_OPTIONS else {}
    return {"title": f"[channel] kind = {kind!r}", "type": "object",
            "properties": properties, "additionalProperties": False}


def _plugin_dynamics(kind: str) -> dict[str, Any]:
    # Kinds registered with their own validate(): their fields are theirs to check.
    return {"title": f"[dynamics] kind = {kind!r} (fields checked by the plant kind)",
            "type": "object", "properties": {"kind": {"const": kind}}, "required": ["kind"]}


def _section_properties() -> dict[str, Any]:
    return {
        "scenario": _ref("scenario"),
        "dynamics": _ref("dynamics"),
        "noise": _ref("noise"),
        "sensing": _ref("sensing"),
        "change": {"type": "array", "items": _ref("change")},
        "gust": {"type": "array", "items": _ref("gust"),
                 "description": "transient disturbances, one after another in time"},
        "network": _ref("network"),
        "channel": _ref("channel"),
        "policy": {"type": "array", "items": _ref("policy"),
                   "description": "the policies compared, in order (default: round-robin, "
                                  "predictive and both adaptive ones)"},
        "detection": _ref("detection"),
        "expect": _ref("expect"),
    }


def _with_plugin_sections(schema: dict[str, Any], kinds: Sequence[str]) -> dict[str, Any]:
    """For plant kinds that resolve their own [noise] and [[change]], those are open; the
    other kinds' are the linear fleet's."""
    if not kinds:
        return schema
    own = {"dynamics": {"properties": {"kind": {"enum": list(kinds)}}, "required": ["kind"]}}
    return {**schema, "allOf": [{
        "if": {"properties": own, "required": ["dynamics"]},
        "then": {"properties": {"noise": {"type": "object"},
                                "change": {"type": "array", "items": {"type": "object"}}}},
        "else": {"properties": {"noise": _ref("noise.linear"),
                                "change": {"type": "array", "items": _ref("change.linear")}}},
    }]}


def scenario_schema() -> dict[str, Any]:
    """The JSON Schema (draft 07) of scenario and sweep files, from the records and the
    registered plant, policy and channel kinds.

    Returns
    -------
    dict
        JSON-ready; deterministic for the same registries.
    """

    plants = {kind: plant_kind(kind) for kind in plant_kinds()}
    builtin = {kind: plant.record for kind, plant in plants.items() if plant.record}
    own_noise = [kind for kind, plant in plants.items() if not plant.linear_noise]
    definitions: dict[str, Any] = {
        "numbers": {"description": "a number or a (nested) list of numbers",
                    "anyOf": [{"type": "number"},
                              {"type": "array", "items": _ref("numbers"), "minItems": 1}]},
        "probabilities": {"description": "a probability, or a list of N (one per system)",
                          "anyOf": [{"type": "number", "minimum": 0, "maximum": 1},
                                    {"type": "array", "minItems": 1,
                                     "items": {"type": "number", "minimum": 0,
                                               "maximum": 1}}]},
        "scenario": ScenarioSection.schema(),
        "dynamics": _tagged("dynamics", list(plants), "random-uniform",
                            "[dynamics]: the plant kind and its fields"),
        "noise.linear": _tagged("noise", ["gaussian", "two-level"], "gaussian",
                                "[noise] of a linear fleet"),
        "noise.gaussian": GaussianNoise.schema(),
        "noise.two-level": TwoLevelNoise.schema(),
        "sensing": SensingSection.schema(),
        "change.linear": ChangeSection.schema(),
        "gust": GustSection.schema(),
        "network": NetworkSection.schema(),
        "channel": _tagged("channel", channel_kinds(), "ideal",
                           "[channel]: whether a transmitted message is delivered"),
        "policy": _tagged("policy", policy_kinds(), None, "[[policy]]: one policy"),
        "detection": DetectionSection.schema(),
        # An empty [expect] table is the same as none (what a scenario without one writes).
        "expect": {"anyOf": [{"type": "object", "maxProperties": 0},
                             ExpectSection.schema()]},
        "sweep": SweepSection.schema(),
        "sweep.plot": PlotSettings.schema(),
    }
    for kind in plants:
        definitions[f"dynamics.{kind}"] = (builtin[kind].schema() if kind in builtin
                                           else _plugin_dynamics(kind))
    for kind in channel_kinds():
        definitions[f"channel.{kind}"] = _channel(kind)
    for kind in policy_kinds():
        definitions[f"policy.{kind}"] = _policy(kind)
    # Without plant kinds of their own noise, [noise] and [[change]] are always the linear ones.
    definitions["noise"] = {"type": "object"} if own_noise else _ref("noise.linear")
    definitions["change"] = {"type": "object"} if own_noise else _ref("change.linear")
    definitions["sweep"]["properties"]["plot"] = {
        **_ref("sweep.plot"), "description": "what the phase diagram shows"}

    sections = _section_properties()
    required = ["scenario", "network"]
    definitions["scenario_file"] = _with_plugin_sections({
        "title": "commsched scenario file", "type": "object", "properties": sections,
        "required": required, "additionalProperties": False}, own_noise)
    definitions["sweep_file"] = _with_plugin_sections({
        "title": "commsched sweep file (a scenario plus [sweep])", "type": "object",
        "properties": {**sections, "sweep": _ref("sweep")},
        "required": [*required, "sweep"], "additionalProperties": False}, own_noise)
    assert set(sections) == set(SECTIONS), "every scenario section has a schema"
    return _with_plugin_sections({
        "$schema": _DRAFT,
        "title": "commsched scenario or sweep file",
        "description": (
            "A scenario for `commsched run --config`, `commsched advise` and, with a [sweep] "
            "table, `commsched sweep`. Generated by `python -m commsched.experiments.schema`; "
            "do not edit. The loader also checks what relates fields (K < N, K_pred <= K_per, "
            "lists of N values, change steps inside the horizon)."),
        "type": "object",
        "properties": {**sections, "sweep": _ref("sweep")},
        "required": required,
        "additionalProperties": False,
        "definitions": definitions,
    }, own_noise)


def schema_text() -> str:
    """:func:`scenario_schema` as the text of ``docs/scenario.schema.json``."""
    return json.dumps(scenario_schema(), indent=2) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Write (or with ``--check`` compare) the schema file; return the exit code.

    Parameters
    ----------
    argv : sequence of str, optional
        Command-line arguments (default: ``sys.argv[1:]``).
    """
    parser = argparse.ArgumentParser(prog="python -m commsched.experiments.schema",
                                     description="Write the JSON Schema of scenario files.")
    parser.add_argument("path", nargs="?", default=str(DEFAULT_PATH),
                        help=f"output file [default: {DEFAULT_PATH}]")
    parser.add_argument("--check", action="store_true",
                        help="exit 1 if the file differs from the generated schema")
    args = parser.parse_args(argv)
    path, text = Path(args.path), schema_text()
    if args.check:
        current = path.read_text() if path.exists() else None
        if current != text:
            print(f"{path}: out of date; run python -m commsched.experiments.schema",
                  file=sys.stderr)
            return 1
        return 0
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
