"""How the solvers use ``torch.compile``: options, and skipping guards in steady state."""

from __future__ import annotations

import torch

COMPILE_OPTIONS = {"cpp.simdlen": 1, "cpp_wrapper": True}
"""Inductor options of ``compile``, both measured on a 2-core CPU:

- scalar C++ (``cpp.simdlen`` 1) for CPU kernels: the closed loop's innermost axes are tiny
  (n = 2, M <= 21), where masked vector loops lose; scalar kernels were 1.5x faster (five
  agents with 256 scenarios; 1000 agents) and compiled sooner. GPU (Triton) kernels ignore it.
- the C++ wrapper (``cpp_wrapper``): the code that allocates buffers and launches the kernels
  runs in C++ instead of Python; for one five-agent scenario, where that code is most of the
  cost, a compiled split step took 0.55-0.6 ms instead of 0.7 ms.
"""


def compiled(fn):
    """``torch.compile`` as the solvers use it: static shapes, :data:`COMPILE_OPTIONS`."""
    return torch.compile(fn, dynamic=False, options=dict(COMPILE_OPTIONS))


def steady_state():
    """A context that skips re-checking ``torch.compile``'s guards (only those that tell
    compiled versions apart still run).

    The solvers enter it only for inputs whose shape, dtype and device they have already
    integrated through the same compiled function, in a loop where nothing else changes: the
    guards would only confirm the version they already chose, at ~50 us a call.
    """
    return torch.compiler.set_stance("default", skip_guard_eval_unsafe=True)
