"""The registry of components: schedulers (policies), channels and detection methods.

A component registers its factory where it is defined (:func:`commsched.register_policy`,
:func:`commsched.channels.register_channel`,
:func:`commsched.detection.register_detector`). Another installed package adds its own
through an entry point of the group ``commsched.policies``, ``commsched.channels`` or
``commsched.detectors``: the entry point's name is the ``kind``, its object the factory,
called with the options of the scenario's table as keyword arguments. Entry points are
read when a kind is first asked for and loaded only when that kind is used, so an
installed package's scheduler is usable from a TOML file with no import by the user::

    # the other package's pyproject.toml
    [project.entry-points."commsched.policies"]
    my-scheduler = "my_package.scheduler:make"

A factory's options are its keyword arguments (its signature), spelled once; where its
return annotation names a class, what other modules need to know about the component
before it is built (which slot budget a policy draws on, say) is read from that class.
"""

from __future__ import annotations

import inspect
import typing
from collections.abc import Callable, Iterator
from importlib.metadata import EntryPoint, entry_points
from typing import Any

from .errors import ConfigError

__all__ = ["CHANNELS", "DETECTORS", "POLICIES", "Registry"]


class Registry:
    """Factories of one kind of component, by ``kind``: registered in the package (the
    ``first`` kinds first, then in registration order), then those of the entry-point
    group (by name).

    Parameters
    ----------
    group : str
        The entry-point group (``"commsched.policies"``).
    what : str
        What a component is called in messages (``"policy"``).
    reserved : tuple of str
        Keyword arguments a factory takes from elsewhere than its table (the network's slot
        counts for a policy): not options.
    first : tuple of str
        Kinds listed before the others where registered, in this order (the paper's
        schemes), wherever their modules sit.
    """

    def __init__(self, group: str, what: str, reserved: tuple[str, ...] = (),
                 first: tuple[str, ...] = ()) -> None:
        self.group, self.what, self.reserved, self.first = group, what, reserved, first
        self._factories: dict[str, Callable[..., Any]] = {}
        self._points: dict[str, EntryPoint] | None = None
        self._loaded: set[str] = set()          # kinds whose factory came from an entry point

    def register(self, kind: str, factory: Callable[..., Any]) -> Callable[..., Any]:
        """Register ``factory`` under ``kind`` (a kind registered again is replaced)."""
        self._factories[kind] = factory
        return factory

    def decorator(self, kind: str) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
        """``@registry.decorator(kind)`` registers the function or class below it."""
        def decorate(factory: Callable[..., Any]) -> Callable[..., Any]:
            return self.register(kind, factory)
        return decorate

    def unregister(self, kind: str) -> None:
        """Forget ``kind`` (registered or loaded from an entry point)."""
        self._factories.pop(kind, None)
        self._loaded.discard(kind)

    def reload_entry_points(self) -> None:
        """Read the entry points again (after a package was installed in a running
        interpreter, or a path added), forgetting the factories loaded from the old ones."""
        for kind in self._loaded:
            self._factories.pop(kind, None)
        self._loaded.clear()
        self._points = None

    def _entry_points(self) -> dict[str, EntryPoint]:
        if self._points is None:
            self._points = {point.name: point for point in entry_points(group=self.group)}
        return self._points

    def kinds(self) -> tuple[str, ...]:
        """Every kind: the package's own (the ``first`` ones first, then in registration
        order), then the entry points' (by name)."""
        own = [k for k in self._factories if k not in self._loaded]
        lead = [k for k in self.first if k in own]
        extra = sorted(k for k in self._entry_points() if k not in own)
        return (*lead, *(k for k in own if k not in lead), *extra)

    def __contains__(self, kind: object) -> bool:
        return kind in self._factories or kind in self._entry_points()

    def __iter__(self) -> Iterator[str]:
        return iter(self.kinds())

    def factory(self, kind: str) -> Callable[..., Any]:
        """The factory of ``kind``, loading its entry point on first use.

        Raises
        ------
        ConfigError
            For an unknown kind, or an entry point that does not load.
        """
        if kind not in self._factories:
            point = self._entry_points().get(kind)
            if point is None:
                raise ConfigError(f"{self.what} kind {kind!r}: expected one of "
                                  f"{', '.join(self.kinds())}")
            try:
                loaded = point.load()
            except Exception as exc:  # a broken third-party package: say which
                raise ConfigError(f"{self.what} kind {kind!r}: its entry point "
                                  f"{point.value!r} ({self.group}) does not load: "
                                  f"{exc}") from exc
            if not callable(loaded):
                raise ConfigError(f"{self.what} kind {kind!r}: its entry point "
                                  f"{point.value!r} is not a factory")
            self._factories[kind] = loaded
            self._loaded.add(kind)
        return self._factories[kind]

    def options(self, kind: str) -> tuple[str, ...] | None:
        """The options of ``kind`` (its factory's keyword arguments other than the
        reserved ones), or None when it takes any keyword."""
        parameters = inspect.signature(self.factory(kind)).parameters.values()
        if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters):
            return None
        return tuple(p.name for p in parameters
                     if p.kind in (inspect.Parameter.KEYWORD_ONLY,
                                   inspect.Parameter.POSITIONAL_OR_KEYWORD)
                     and p.name not in (*self.reserved, "self"))

    def defaults(self, kind: str) -> dict[str, Any]:
        """The options of ``kind`` that have defaults, with them."""
        return {p.name: p.default
                for p in inspect.signature(self.factory(kind)).parameters.values()
                if p.default is not inspect.Parameter.empty and p.name not in self.reserved}

    def component(self, kind: str) -> type | None:
        """The class a factory of ``kind`` builds: the factory itself if it is a class,
        else its return annotation if that is a class (None otherwise)."""
        factory = self.factory(kind)
        if inspect.isclass(factory):
            return factory
        try:
            target = typing.get_type_hints(factory).get("return")
        except Exception:  # an annotation that does not resolve: nothing is known
            return None
        return target if inspect.isclass(target) else None

    def fact(self, kind: str, name: str, default: Any) -> Any:
        """A property ``name`` of the component of ``kind`` (:meth:`component`), or
        ``default`` where the class does not say."""
        target = self.component(kind)
        return getattr(target, name, default) if target is not None else default


#: Schedulers: ``[[policy]] kind``; factories take ``slots_periodic``, ``slots_predictive``
#: and ``delta`` from the scenario and the table's options.
POLICIES = Registry("commsched.policies", "policy",
                    reserved=("slots_periodic", "slots_predictive"),
                    first=("round-robin", "predictive", "adaptive"))
#: Channels: ``[channel] kind``; factories take the table's options.
CHANNELS = Registry("commsched.channels", "channel")
#: Detection methods: ``[detection] method``; factories take the method's own options.
DETECTORS = Registry("commsched.detectors", "detection method")
