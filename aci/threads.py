"""The torch thread count of a run: chosen by measurement, set by ``python -m aci.train`` and
:func:`aci.run` (not by ``import aci``, which leaves a user's process as it was).

The agents' tensors are small (a few to a few hundred numbers per agent), so a step is a long
chain of small operations; a second thread adds synchronisation to each of them and saves
little. ``benchmarks/threads.py`` times 1 and 2 threads, eager and compiled, for N = 5, 7 and 50
(docs/guide.md#threads has its table); :func:`default_threads` is the rule chosen from it.
"""

from __future__ import annotations

import os

DEFAULT_THREADS = 1
"""The default torch thread count of a run, for every network size and both eager and compiled
steps: in ``benchmarks/threads.py`` two threads were slower than one in every setting, N = 5, 7
and 50, eager and compiled (1.1x to 92x the time per step; docs/guide.md#threads)."""


def check_threads(threads) -> int | None:
    """``threads`` validated: ``None`` (the default rule) or a whole number >= 1."""
    if threads is None:
        return None
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be a whole number >= 1 (or None for the default, "
                         f"{DEFAULT_THREADS}), got {threads!r}")
    return threads


def default_threads(n_agents: int, compiled: bool) -> int:
    """The thread count of a run of ``n_agents`` agents, eager or compiled, when neither the
    call nor ``OMP_NUM_THREADS`` names one: :data:`DEFAULT_THREADS` for every size and mode
    (the measurement found no setting where two threads paid)."""
    return DEFAULT_THREADS


def run_threads(threads: int | None, n_agents: int, compiled: bool) -> tuple[int, str]:
    """The thread count a run uses, and why (for the run's notes).

    ``threads`` given: that. Otherwise ``OMP_NUM_THREADS`` when set (the user's choice for the
    process, which torch has read), else :func:`default_threads`.
    """
    threads = check_threads(threads)
    if threads is not None:
        return threads, f"threads: {threads} (asked for)"
    env = os.environ.get("OMP_NUM_THREADS", "").strip()
    if env.isdigit() and int(env) >= 1:
        return int(env), f"threads: {int(env)} (OMP_NUM_THREADS)"
    chosen = default_threads(n_agents, compiled)
    return chosen, (f"threads: {chosen} (the default for {n_agents} agents, "
                    f"{'compiled' if compiled else 'eager'}; benchmarks/threads.py)")
