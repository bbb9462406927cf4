"""Kernels specialised to what a run uses, compiled on first use and cached on disk.

A run's :class:`Configuration` says which stages its kernels need (the state dimension,
the noise, the shapes of its policies, its channels, detection). For each configuration
used, :func:`kernels` writes a copy of the template package :mod:`commsched._fast.pipeline`
into a cache folder, with the configuration's flags in place of ``flags.py``, and imports
it; numba drops the stages whose flags are False before it compiles, so each kernel holds
only what its runs use and compiles in seconds. numba's own on-disk cache then applies to
the written files, so a configuration compiles once per machine.

One mechanism keeps that cache honest. numba's cache notices edits of a kernel's own file
only, not of the stages it inlines from other modules. The written packages therefore live
in a folder named after :func:`sources_digest`, the SHA-256 of every source a kernel may
inline (:func:`linked_sources`: the template and every module of :mod:`commsched._fast` it
imports, and the modules outside it that those import from); an edit of any of them gives
a new folder, whose kernels are compiled from the edited sources.

The folder: ``$NUMBA_CACHE_DIR/commsched-kernels`` when numba's cache folder is set,
else ``$COMMSCHED_CACHE_DIR/kernels``, else ``$XDG_CACHE_HOME/commsched/kernels`` (or
``~/.cache/commsched/kernels``); a temporary folder when none is writable.

Compiling takes one core. Where a simulation will need kernels besides its own (the
simulation criterion's, which an adaptive policy re-evaluates between steps), another
process can compile those into the same cache while this one compiles its own
(:func:`compile_elsewhere`). No two processes compile the same kernel of a configuration
at once (:func:`compiling`, a lock file beside the written package's folder): the second
waits and then loads what the first compiled.
"""

from __future__ import annotations

import ast
import atexit
import contextlib
import hashlib
import importlib.util
import json
import os
import sys
import tempfile
from collections.abc import Iterator, Sequence
from functools import cache
from pathlib import Path
from types import ModuleType
from typing import Any, NamedTuple

__all__ = ["Configuration", "cache_root", "cached", "compile_elsewhere", "compiling", "digest",
           "kernels", "linked_sources", "sources_digest"]

_FAST = Path(__file__).resolve().parent
_PACKAGE = _FAST.parent
_TEMPLATE = _FAST / "pipeline"
#: The modules of the template package, written for each configuration.
_MODULES = ("__init__", "flags", "noise", "sweep", "replicates", "blocks")


class Configuration(NamedTuple):
    """Which stages a run's kernels contain (the template's ``flags``, in lower case).

    A stage whose branches are cheap and predictable goes with a related one (a full noise
    factor with a noise mean and with residuals drawn by numpy; the walk over a cyclic
    row's ranges with cyclic tables; both lossy channels), so that the configurations
    runs use, each compiled once per machine, stay few.
    """

    #: The state dimension is 4 (the vectors in registers); else loops over any ``n``.
    state_dim_4: bool = True
    #: Some phase has a full noise factor or a noise mean, or some chunks read residuals
    #: drawn by numpy (the simulation criterion's full covariances); else every phase's
    #: noise is isotropic and centred.
    noise_general: bool = False
    #: Some plan row is a cyclic table (one range of systems per row, or several).
    cyclic: bool = False
    #: Some plan row is a top-K.
    top_k: bool = False
    #: Some plan row ranks by the age or an age-indexed table (the ages are tracked).
    ages: bool = False
    #: Some plan row ranks by random-priority keys.
    random_priority: bool = False
    #: Some plan row is random access (contention).
    random_access: bool = False
    #: Some phase's channel loses messages (independently, or a Markov medium).
    lossy: bool = False
    #: Some policy detects changes.
    detecting: bool = False
    #: The simulation has gusts (their residuals' stage; the ages and each run's mean
    #: at every step are kept).
    gusts: bool = False

    @property
    def key(self) -> str:
        """A short name of the configuration (the written package's)."""
        bits = "".join("1" if value else "0" for value in self)
        return f"k{int(bits, 2):05x}"

    def describe(self) -> str:
        """The stages present, in words."""
        present = [name.replace("_", " ") for name, value in zip(self._fields, self)
                   if value and name != "state_dim_4"]
        dimension = "n = 4" if self.state_dim_4 else "any n"
        return ", ".join([dimension, *present])

    def flags_source(self) -> str:
        """The text of ``flags.py`` for this configuration."""
        lines = [f'"""The configuration of these kernels: {self.describe()}.\n\n'
                 f'Written by commsched._fast.specialise from the template\'s flags.py."""',
                 ""]
        lines += [f"{name.upper()} = {bool(value)!r}" for name, value in
                  zip(self._fields, self)]
        lines += ["", "# Stages that go with another (see Configuration).",
                  "NOISE_FULL = NOISE_MEAN = GIVEN_NOISE = NOISE_GENERAL",
                  "RANGES = CYCLIC", "SCORED = AGES or RANDOM_PRIORITY",
                  "INDEPENDENT_LOSS = MARKOV_LOSS = LOSSY",
                  "LOOK_AHEAD = TOP_K or SCORED or RANDOM_ACCESS", ""]
        return "\n".join(lines)


# -- the sources a kernel inlines ----------------------------------------------------------

def _module_file(name: str) -> Path | None:
    """The source file of module ``commsched.<...>`` named ``name`` (None outside)."""
    parts = name.split(".")
    if parts[0] != "commsched":
        return None
    base = _PACKAGE.joinpath(*parts[1:])
    for candidate in (base.with_suffix(".py"), base / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _module_name(path: Path) -> str:
    relative = path.relative_to(_PACKAGE.parent).with_suffix("")
    parts = list(relative.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> list[str]:
    """The modules (absolute names) that ``path`` imports from."""
    tree = ast.parse(path.read_bytes(), filename=str(path))
    package = _module_name(path)
    if path.name != "__init__.py":
        package = package.rpartition(".")[0]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.append(name)
            # ``from package import module``: the submodules too.
            found += [f"{name}.{alias.name}" for alias in node.names]
        elif isinstance(node, ast.Import):
            found += [alias.name for alias in node.names]
    return found


@cache
def linked_sources() -> tuple[Path, ...]:
    """Every source a kernel may inline, sorted: the template package, every module of
    :mod:`commsched._fast` it reaches by imports, and the modules outside
    :mod:`commsched._fast` that those import from (the kernels take constants from them,
    defined there)."""
    seen: set[Path] = set()
    pending = [_TEMPLATE / f"{name}.py" for name in _MODULES]
    while pending:
        path = pending.pop()
        if path in seen:
            continue
        seen.add(path)
        inside = _FAST in path.parents
        if not inside:
            continue            # a module outside _fast: its own file, not its imports
        for name in _imports(path):
            found = _module_file(name)
            if found is not None and found not in seen:
                pending.append(found)
    return tuple(sorted(seen))


def digest(paths: Sequence[Path], root: Path) -> str:
    """The SHA-256 of the files ``paths`` (their names relative to ``root`` and their
    contents, line ends as ``\\n``)."""
    hashed = hashlib.sha256()
    for path in paths:
        hashed.update(str(path.relative_to(root)).replace(os.sep, "/").encode())
        hashed.update(b"\0")
        hashed.update(path.read_bytes().replace(b"\r\n", b"\n"))
        hashed.update(b"\0")
    return hashed.hexdigest()


@cache
def sources_digest() -> str:
    """The SHA-256 of :func:`linked_sources` (:func:`digest`)."""
    return digest(linked_sources(), _PACKAGE)


# -- the written packages ------------------------------------------------------------------

def _writable(folder: Path) -> bool:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=folder, delete=True)
        probe.close()
        return True
    except OSError:
        return False


@cache
def cache_root() -> Path:
    """The folder of the written kernel packages (see the module docstring)."""
    candidates = []
    if os.environ.get("NUMBA_CACHE_DIR"):
        candidates.append(Path(os.environ["NUMBA_CACHE_DIR"]) / "commsched-kernels")
    if os.environ.get("COMMSCHED_CACHE_DIR"):
        candidates.append(Path(os.environ["COMMSCHED_CACHE_DIR"]) / "kernels")
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    candidates.append(Path(base) / "commsched" / "kernels")
    for folder in candidates:
        if _writable(folder):
            return folder
    _temporary_root[0] = True
    return Path(tempfile.mkdtemp(prefix="commsched-kernels-"))


#: Whether :func:`cache_root` fell back to a temporary folder of this process.
_temporary_root = [False]


def _write(configuration: Configuration, target: Path) -> None:
    """Write the package of ``configuration`` into ``target`` (atomically: a folder
    renamed into place, so a process never imports a half-written one)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}-", dir=target.parent))
    for name in _MODULES:
        text = (configuration.flags_source() if name == "flags"
                else (_TEMPLATE / f"{name}.py").read_text(encoding="utf-8"))
        (staging / f"{name}.py").write_text(text, encoding="utf-8")
    try:
        staging.rename(target)
    except OSError:
        # Another process wrote it first: the same text; keep theirs.
        for child in staging.iterdir():
            child.unlink()
        staging.rmdir()


_loaded: dict[Configuration, ModuleType] = {}


def _folder(configuration: Configuration) -> Path:
    """The folder of the written package of ``configuration``."""
    return cache_root() / sources_digest()[:20] / configuration.key


@contextlib.contextmanager
def compiling(configuration: Configuration, kernel: str) -> Iterator[None]:
    """Hold the lock on compiling ``kernel`` of ``configuration``: a process that compiles
    it meanwhile finishes first (then numba's cache holds it). Where file locks are not
    available (not POSIX), nothing is locked."""
    try:
        # POSIX only: elsewhere two processes may compile the same kernel at once.
        import fcntl
    except ImportError:
        yield
        return
    # Beside the package's folder, not in it (that folder is renamed into place whole).
    folder = _folder(configuration).parent
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / f".{configuration.key}-{kernel}.lock", "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def kernels(configuration: Configuration) -> ModuleType:
    """The package of kernels for ``configuration``: ``.replicates.advance_replicates``
    and ``.blocks.advance_blocks`` (written and imported on first use in the process)."""
    package = _loaded.get(configuration)
    if package is not None:
        return package
    digest = sources_digest()[:20]
    folder = _folder(configuration)
    if not (folder / "blocks.py").is_file():
        _write(configuration, folder)
    name = f"commsched_kernels_{digest}_{configuration.key}"
    spec = importlib.util.spec_from_file_location(
        name, folder / "__init__.py", submodule_search_locations=[str(folder)])
    package = importlib.util.module_from_spec(spec)
    sys.modules[name] = package
    spec.loader.exec_module(package)
    for module in ("flags", "sweep", "replicates", "blocks"):
        setattr(package, module, importlib.import_module(f"{name}.{module}"))
    _loaded[configuration] = package
    return package


# -- numba's cache -------------------------------------------------------------------------

def cached(kernel: Any, signature: tuple) -> bool | None:
    """Whether numba's disk cache holds ``kernel`` for ``signature`` (None: cannot tell).

    Reads the cache index the way numba's own loader does; numba keeps this API private,
    so any failure means "cannot tell".
    """
    try:
        cache_impl = kernel._cache
        key = cache_impl._index_key(signature, kernel.targetctx.codegen())
        return cache_impl._cache_file._load_index().get(key) is not None
    except Exception:  # noqa: BLE001
        return None


# -- compiling in another process --------------------------------------------------------------

#: The processes compiling kernels for this one (:func:`compile_elsewhere`).
_elsewhere: list[Any] = []
_stopping_registered = [False]
_RUNNER = ("import importlib, json, sys\n"
           "for module, function, arguments in json.loads(sys.argv[1]):\n"
           "    getattr(importlib.import_module(module), function)(*arguments)\n")


def compile_elsewhere(jobs: Sequence[tuple[str, str, tuple]]) -> bool:
    """Start one process that calls each job's ``module.function(*arguments)`` in turn
    (JSON-serialisable arguments), to compile kernels into this process's cache while it
    compiles others. Returns whether it started (not with a temporary cache folder, which
    the other process would not share, nor for no jobs).

    The process inherits the environment, with this package first on its path; its output
    is discarded; if it fails, this process compiles what it needed itself. Each kernel
    is compiled under :func:`compiling`, so neither process compiles one the other is
    compiling; the process is stopped when this one exits.
    """
    if not jobs:
        return False
    cache_root()
    if _temporary_root[0]:
        return False
    # Loaded here: subprocess loads fcntl, which `import commsched` leaves out.
    import subprocess
    environment = dict(os.environ)
    environment["PYTHONPATH"] = os.pathsep.join(
        [str(_PACKAGE.parent), *filter(None, [environment.get("PYTHONPATH")])])
    try:
        process = subprocess.Popen(
            [sys.executable, "-c", _RUNNER, json.dumps([list(job) for job in jobs])],
            env=environment, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL)
    except OSError:
        return False
    if not _stopping_registered[0]:
        atexit.register(_stop_elsewhere)
        _stopping_registered[0] = True
    _elsewhere.append(process)
    return True


def _stop_elsewhere() -> None:
    """At exit: stop what still compiles (numba writes each cache entry whole)."""
    for process in _elsewhere:
        if process.poll() is None:
            process.terminate()
    _elsewhere.clear()
