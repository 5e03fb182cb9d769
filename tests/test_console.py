"""The console shows what the user can act on (issue 30): the known foreign warnings and log lines
of inductor and Ray are filtered where aci calls into them, and nothing else is.

The messages below are those torch 2.13 and Ray 2.60 print (seen in an ``rk4_fused`` run and a
sweep); each filter is tested against its message and against a neighbour it must let through.
"""

from __future__ import annotations

import logging
import warnings

import pytest
import torch

from aci.compiling import compiled
from aci.console import INDUCTOR_LOG_LINES, RAY_LOG_LINES, quiet, quiet_inductor

PRIMS = ("`torch._prims_common.check` is deprecated and will be removed in the future. Please use "
         "`torch._check*` functions instead.")
C_SHIM = "%s is missing a c-shim implementation, using proxy executor as fallback"


def shown(logger: str, message: str, *args, level=logging.WARNING) -> bool:
    """Whether ``logger``'s filters let a record of ``message % args`` through."""
    record = logging.LogRecord(logger, level, __file__, 1, message, args, None)
    return bool(logging.getLogger(logger).filter(record))


def test_the_inductor_warnings_are_filtered_and_aci_s_own_still_show():
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        quiet_inductor()
        warnings.warn(PRIMS, FutureWarning, stacklevel=1)
        warnings.warn("agent 1: the critic's rate can reach eta_c / nu", UserWarning, stacklevel=1)
        # the same words in another category, or another deprecation, are not inductor's note
        warnings.warn(PRIMS, UserWarning, stacklevel=1)
        warnings.warn("`aci.something` is deprecated", FutureWarning, stacklevel=1)
    assert [(w.category, str(w.message)) for w in caught] == [
        (UserWarning, "agent 1: the critic's rate can reach eta_c / nu"), (UserWarning, PRIMS),
        (FutureWarning, "`aci.something` is deprecated")]
    assert not shown("torch._inductor.ir", C_SHIM, "aten._linalg_solve_ex.default")
    assert shown("torch._inductor.ir", "another inductor warning")
    assert shown("aci", C_SHIM, "aten._linalg_solve_ex.default")  # only inductor's logger


@pytest.mark.parametrize("logger, message, filtered", [
    ("ray._private.authentication.authentication_token_setup",
     "Token authentication is enabled for this Ray cluster. Set RAY_AUTH_MODE=disabled to opt out. "
     "For more information, see https://docs.ray.io/en/latest/ray-security/token-auth.html", True),
    ("ray._private.authentication.authentication_token_setup",
     "Generated new authentication token and saved to /root/.ray/auth_token", True),
    ("ray._private.authentication.authentication_token_setup",
     "Token authentication is disabled for this Ray cluster. Anyone with network access ...", False),
    ("ray.tune.tune", "Experiment has been interrupted, but the most recent state was saved.\n"
                      'Resume experiment with: Tuner.restore(path="/tmp/s/ray", trainable=...)', True),
    ("ray.tune.tune", "Total run time: 12.00 seconds (11.00 seconds for the tuning loop).", False),
    ("ray.tune.analysis.experiment_analysis",
     "Failed to fetch metrics for 2 trial(s):\n- run_trial_1: ValueError()", True),
    ("aci.sweep", "Failed to fetch metrics for 2 trial(s)", False),
])
def test_the_known_ray_log_lines_are_filtered_and_no_others(logger, message, filtered):
    quiet((), RAY_LOG_LINES)
    quiet((), RAY_LOG_LINES)  # idempotent: one filter per logger
    assert shown(logger, message) is not filtered
    assert all(len(logging.getLogger(name).filters) == 1 for name in RAY_LOG_LINES)


@pytest.mark.slow
def test_a_compiled_call_prints_no_inductor_notes(capfd, monkeypatch, tmp_path):
    """End to end: a function whose compile (cpp_wrapper) hits both notes (``linalg.solve`` has no
    C shim; ``diagonal``'s lowering calls the deprecated check), on an empty inductor cache so that
    it is lowered. ~20-50 s on 2 busy cores. Without the filters both notes appear (seen)."""
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    torch._dynamo.reset()
    a = torch.eye(3, dtype=torch.float64) * 2
    b = torch.ones(3, 1, dtype=torch.float64)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        x = compiled(lambda a, b: torch.linalg.solve(a, b) + torch.diagonal(a).sum())(a, b)
    torch.testing.assert_close(x, torch.full((3, 1), 6.5, dtype=torch.float64))
    assert not [w for w in caught if "_prims_common" in str(w.message)]
    err = capfd.readouterr().err
    assert "c-shim" not in err
    assert set(INDUCTOR_LOG_LINES) == {"torch._inductor.ir"}
