"""Exceptions and the one validation helper family used at every public boundary.

Validation happens once, where data enters the library (constructors, the scenario loader,
the CLI); inner loops trust their inputs. Every message names the field, the value received
and what was expected, e.g. ``dynamics.A: expected a square matrix, got shape (3, 4)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = [
    "CommschedError",
    "ConfigError",
    "DetectionWarning",
    "DivergenceWarning",
    "as_matrix_stack",
    "check_bool",
    "check_choice",
    "check_covariance",
    "check_int",
    "check_mean",
    "check_real",
    "is_uniform",
]


class CommschedError(Exception):
    """Base class of every error raised by commsched."""


class ConfigError(CommschedError, ValueError):
    """Invalid user input: a scenario field, a constructor argument or a CLI option.

    The message always names the offending field (dotted path for scenario files).
    """


class DivergenceWarning(RuntimeWarning):
    """A policy's estimation errors overflowed or became NaN during a simulation."""


class DetectionWarning(RuntimeWarning):
    """A sensor postponed a re-identification: its window of data was too short or too
    poor for a well-posed least-squares fit (see :mod:`commsched.detection`)."""


def check_int(field: str, value: Any, *, minimum: int | None = None,
              maximum: int | None = None) -> int:
    """Return ``value`` as an ``int`` or raise :class:`ConfigError` naming ``field``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ConfigError(f"{field}: expected an integer, got {value!r}")
    value = int(value)
    if minimum is not None and value < minimum:
        raise ConfigError(f"{field}: expected an integer >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ConfigError(f"{field}: expected an integer <= {maximum}, got {value}")
    return value


def check_real(field: str, value: Any, *, minimum: float | None = None,
               strict: bool = False) -> float:
    """Return ``value`` as a finite ``float`` or raise :class:`ConfigError` naming ``field``.

    ``strict`` makes ``minimum`` exclusive.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(f"{field}: expected a number, got {value!r}")
    value = float(value)
    if not np.isfinite(value):
        raise ConfigError(f"{field}: expected a finite number, got {value}")
    if minimum is not None:
        if strict and value <= minimum:
            raise ConfigError(f"{field}: expected a number > {minimum}, got {value}")
        if not strict and value < minimum:
            raise ConfigError(f"{field}: expected a number >= {minimum}, got {value}")
    return value


def check_bool(field: str, value: Any) -> bool:
    """Return ``value`` as a ``bool`` if it is one, else raise :class:`ConfigError`."""
    if not isinstance(value, (bool, np.bool_)):
        raise ConfigError(f"{field}: expected true or false, got {value!r}")
    return bool(value)


def check_choice(field: str, value: Any, choices: tuple[str, ...] | list[str]) -> str:
    """Return ``value`` if it is one of ``choices``, else raise :class:`ConfigError`."""
    if value not in choices:
        listed = ", ".join(repr(c) for c in choices)
        raise ConfigError(f"{field}: expected one of {listed}, got {value!r}")
    return value


def _as_float_array(field: str, value: Any) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{field}: expected numbers, got {value!r} ({exc})") from None
    if not np.all(np.isfinite(array)):
        raise ConfigError(f"{field}: expected finite numbers, got non-finite entries")
    return array


def as_matrix_stack(field: str, value: Any, *, systems: int | None = None,
                    state_dim: int | None = None) -> np.ndarray:
    """Validate one square matrix ``(n, n)`` or a stack ``(N, n, n)`` of them.

    Returns the array unchanged in shape (a shared matrix stays 2-D).
    """
    array = _as_float_array(field, value)
    if array.ndim not in (2, 3) or array.shape[-1] != array.shape[-2]:
        raise ConfigError(
            f"{field}: expected a square matrix (n, n) or a stack (N, n, n), "
            f"got shape {array.shape}")
    if state_dim is not None and array.shape[-1] != state_dim:
        raise ConfigError(
            f"{field}: expected state dimension {state_dim}, got matrices of shape "
            f"{array.shape[-2:]}")
    if array.ndim == 3 and systems is not None and array.shape[0] != systems:
        raise ConfigError(f"{field}: expected {systems} matrices (one per system), "
                          f"got {array.shape[0]}")
    return array


def is_uniform(array: np.ndarray) -> bool:
    """Whether every entry along the first axis of ``array`` is the same (e.g. all systems
    share one covariance). A broadcast view (stride 0) answers at once, without a pass."""
    array = np.asarray(array)
    if array.ndim == 0 or array.shape[0] <= 1 or array.strides[0] == 0:
        return True
    return bool(np.all(array == array[:1]))


def check_covariance(field: str, value: Any, *, systems: int, state_dim: int) -> np.ndarray:
    """Return a ``(N, n, n)`` stack of symmetric positive semi-definite covariances.

    Accepts a variance (scalar, ``Sigma = v I``), a list of ``N`` variances, one ``(n, n)``
    matrix (shared) or a stack of ``N`` matrices. A covariance shared by all systems (a
    scalar variance, one matrix) is checked once and returned as a read-only broadcast view,
    so its memory and cost do not grow with ``N``.
    """
    array = _as_float_array(field, value)
    eye = np.eye(state_dim)
    if array.ndim <= 1:
        # Variances: Sigma = v I is symmetric, and positive semi-definite iff v >= 0, so
        # the checks of full matrices below (an eigen-decomposition per system) are not
        # needed.
        if array.ndim == 1 and array.shape[0] != systems:
            raise ConfigError(f"{field}: expected a variance or a list of {systems} variances, "
                              f"got a list of {array.shape[0]}")
        variances = np.broadcast_to(array, (systems,))
        if np.any(array < 0):
            system = int(np.flatnonzero(variances < 0)[0])
            raise ConfigError(
                f"{field}: expected a positive semi-definite covariance (a variance >= 0), "
                f"got smallest eigenvalue {float(variances[system]):.3g} for system {system}")
        if array.ndim == 0:
            return np.broadcast_to(float(array) * eye, (systems, state_dim, state_dim))
        return variances[:, None, None] * eye
    array = as_matrix_stack(field, array, systems=systems, state_dim=state_dim)
    shared = array.ndim == 2
    stack = np.array(array[None] if shared else array, dtype=float)
    if not np.allclose(stack, np.swapaxes(stack, -1, -2), rtol=1e-10, atol=1e-12):
        raise ConfigError(f"{field}: expected a symmetric covariance matrix, got a "
                          "non-symmetric one")
    eigenvalues = np.linalg.eigvalsh(stack)
    scale = np.maximum(1.0, np.abs(eigenvalues).max(axis=-1))
    bad = eigenvalues.min(axis=-1) < -1e-10 * scale
    if np.any(bad):
        system = int(np.flatnonzero(bad)[0])
        raise ConfigError(
            f"{field}: expected a positive semi-definite covariance (a variance >= 0), "
            f"got smallest eigenvalue {eigenvalues[system].min():.3g} for system {system}")
    if shared:
        return np.broadcast_to(stack[0], (systems, state_dim, state_dim))
    return stack


def check_mean(field: str, value: Any, *, systems: int, state_dim: int) -> np.ndarray:
    """Return a ``(N, n)`` noise mean from a scalar, an ``n``-vector or an ``(N, n)`` array.

    A mean shared by all systems (a scalar, an ``n``-vector) is a read-only broadcast view.
    """
    array = _as_float_array(field, value)
    if array.ndim == 0:
        return np.broadcast_to(np.full(state_dim, float(array)), (systems, state_dim))
    if array.ndim == 1 and array.shape[0] == state_dim:
        return np.broadcast_to(array.copy(), (systems, state_dim))
    if array.shape == (systems, state_dim):
        return array.copy()
    raise ConfigError(f"{field}: expected a vector of length {state_dim} or an array of shape "
                      f"({systems}, {state_dim}), got shape {array.shape}")
