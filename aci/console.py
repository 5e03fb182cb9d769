"""The console shows what the user can act on: filters for the known foreign warnings and log
lines of the libraries aci calls into (inductor, Ray), installed where aci calls them.

Each filter names the exact message (a regex) and its category or logger, so that every other
warning, aci's own included, still shows.
"""

from __future__ import annotations

import logging
import re
import warnings

INDUCTOR_WARNINGS = (
    (FutureWarning, r"`torch\._prims_common\.check` is deprecated"),
)
"""``(category, message regex)`` of Python warnings that inductor raises while compiling aci's
functions and that the user cannot act on: the deprecated ``check`` is inductor's own call
(``torch/_inductor/lowering.py``)."""

INDUCTOR_LOG_LINES = {
    "torch._inductor.ir": re.compile(r".* is missing a c-shim implementation, using proxy "
                                     r"executor as fallback"),
}
"""Per logger, the log records of inductor that say nothing the user can act on: with
``cpp_wrapper`` (:data:`aci.compiling.COMPILE_OPTIONS`) ops such as ``aten._linalg_solve_ex``
have no C shim and run through inductor's proxy executor (correct, only a note to torch's
developers)."""


class DropMatching(logging.Filter):
    """A logging filter that drops the records whose formatted message matches ``pattern``."""

    def __init__(self, pattern: re.Pattern):
        super().__init__()
        self.pattern = pattern

    def filter(self, record: logging.LogRecord) -> bool:
        return not self.pattern.match(record.getMessage())


def quiet(warning_filters=(), log_filters=None) -> None:
    """Filter the known foreign warnings and log lines, and only those: a ``warnings`` filter per
    ``(category, message regex)`` and a :class:`DropMatching` per logger. Idempotent; every
    other warning, aci's own included, still shows."""
    for category, message in warning_filters:
        warnings.filterwarnings("ignore", message=message, category=category)
    for name, pattern in (log_filters or {}).items():
        logger = logging.getLogger(name)
        if not any(isinstance(f, DropMatching) and f.pattern == pattern for f in logger.filters):
            logger.addFilter(DropMatching(pattern))


RAY_LOG_LINES = {
    "ray._private.authentication.authentication_token_setup": re.compile(
        r"Token authentication is enabled for this Ray cluster|Generated new authentication token"),
    "ray.tune.tune": re.compile(r"Experiment has been interrupted, but the most recent state was "
                                r"saved\.\nResume experiment with: Tuner\.restore"),
    "ray.tune.analysis.experiment_analysis": re.compile(r"Failed to fetch metrics for"),
}
"""Per Ray logger, its log lines that the user of ``aci.sweep`` cannot act on: the token of the
local cluster that Ray makes and that nobody else joins; Tune's ``Tuner.restore(...)`` advice
(aci resumes a sweep when its command is rerun, and says so); and the metrics of trials that
reported none (an unfinished trial; :func:`aci.sweep.collect` reports every trial's status)."""


def quiet_inductor() -> None:
    """Filter :data:`INDUCTOR_WARNINGS` and :data:`INDUCTOR_LOG_LINES` (before a compile)."""
    quiet(INDUCTOR_WARNINGS, INDUCTOR_LOG_LINES)


def quiet_ray() -> None:
    """Filter :data:`RAY_LOG_LINES` (before ``ray.init``)."""
    quiet((), RAY_LOG_LINES)
