"""Config values and their errors: ConfigError, the error collector and the checks of one value.

The bottom of the package: the config's loader, its check pass and each concept's own checks
(:func:`aci.graph.graph_arrays`, :func:`aci.basis.basis_size`, ...) raise :class:`ConfigError`
from here, so that no concept module imports :mod:`aci.config` (docs/architecture.md).
"""

from __future__ import annotations

import contextlib
import math

import numpy as np


class ConfigError(ValueError):
    """An invalid configuration. Each message names the field and what is wrong.

    One error carries one message; a config with several independent errors raises one
    ``ConfigError`` whose ``messages`` lists them all (its text is one message per line), so that
    a user fixes them in one round, not one per run.
    """

    def __init__(self, *messages: str):
        self.messages = [m for msg in messages for m in str(msg).split("\n") if m]
        super().__init__("\n".join(self.messages))


def format_config_error(err: ConfigError, prog: str) -> str:
    """``prog: invalid config: ...``, one line per independent error."""
    if len(err.messages) == 1:
        return f"{prog}: invalid config: {err.messages[0]}"
    return f"{prog}: invalid config ({len(err.messages)} errors):\n" + "\n".join(
        f"  {m}" for m in err.messages)


class Errors:
    """Collects the :class:`ConfigError` messages of independent checks.

    ``with errors.check(): ...`` runs one check and keeps its messages; later checks still run.
    ``raise_any()`` raises them all as one :class:`ConfigError`.
    """

    def __init__(self):
        self.messages: list[str] = []

    @contextlib.contextmanager
    def check(self):
        try:
            yield
        except ConfigError as err:
            self.messages.extend(m for m in err.messages if m not in self.messages)

    def __bool__(self) -> bool:
        return bool(self.messages)

    def raise_any(self) -> None:
        if self.messages:
            raise ConfigError(*self.messages)


def as_array(value, where, ndim):
    if value is None:
        raise ConfigError(f"{where}: missing")
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError, OverflowError):
        raise ConfigError(f"{where}: expected a matrix of numbers, got {value!r}") from None
    if a.ndim != ndim:
        raise ConfigError(f"{where}: expected a {ndim}-d array, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{where}: entries must be finite, got {value!r}")
    return a


def is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def number_text(value):
    """``"1e-3"`` as 0.001: PyYAML (YAML 1.1) reads a number without a dot as a string."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def matrix(value, size: int, where: str) -> np.ndarray:
    """A scalar (times the identity) or a nested list, as a (size, size) array."""
    value = number_text(value)
    if is_number(value):
        if not math.isfinite(value):
            raise ConfigError(f"{where}: must be finite, got {value!r}")
        a = float(value) * np.eye(size)
    else:
        a = as_array(value, where, 2)
    if a.shape != (size, size):
        raise ConfigError(f"{where}: expected a {size} x {size} matrix, got shape {a.shape}")
    return a


def spd_matrix(value, size: int, where: str) -> np.ndarray:
    a = matrix(value, size, where)
    if not np.allclose(a, a.T, rtol=0, atol=1e-12 * max(1.0, np.abs(a).max())):
        raise ConfigError(f"{where}: must be symmetric, got {a.tolist()}")
    eig = np.linalg.eigvalsh(a)
    if eig.min() <= 0:
        raise ConfigError(
            f"{where}: must be positive definite; got {a.tolist()}, whose smallest eigenvalue is "
            f"{eig.min():.4g}"
        )
    return a


def positive(value, where, allow_zero=False, allow_inf=False):
    """``value > 0`` (or ``>= 0``), finite unless ``allow_inf``: gains the theory needs positive."""
    need = "non-negative" if allow_zero else "positive"
    if not allow_inf and math.isinf(value):
        raise ConfigError(f"{where}: must be finite and {need}, got {value!r}")
    if not (value > 0 or (allow_zero and value == 0)) or math.isnan(value):
        raise ConfigError(f"{where}: must be {need}, got {value!r}")


def finite(value, where):
    if not math.isfinite(value):
        raise ConfigError(f"{where}: must be finite, got {value!r}")


def weights_vector(value, size: int, where: str) -> np.ndarray:
    """A scalar (every entry) or a list of exactly ``size`` numbers."""
    value = number_text(value)
    if is_number(value):
        finite(value, where)
        return np.full(size, float(value))
    a = as_array(value, where, 1)
    if a.shape != (size,):
        raise ConfigError(
            f"{where}: the basis has {size} functions, so give {size} weights or one scalar; "
            f"got {a.size}"
        )
    return a


def probe_amplitudes(value, n_agents: int) -> np.ndarray:
    """``probe.amplitude`` as one amplitude per agent (a scalar applies to every agent)."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        a = np.full(n_agents, float(value))
    else:
        a = as_array(value, "probe.amplitude", 1)
        if a.shape != (n_agents,):
            raise ConfigError(f"probe.amplitude: give one scalar or {n_agents} amplitudes (one per "
                              f"agent), got {a.size}")
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"probe.amplitude: must be finite, got {value!r}")
    return a
