"""aci.check's warning on a step that the start's linearised loop cannot take.

An admissible start can still diverge from the first steps when a mode of its linearised loop
lies outside the explicit method's stability region at the configured step: the cooperative
start on a deep graph has modes of several hundred per second (the benchmark's random graph 6:
|lambda| = 700 /s, where RK4 at 0.01 s multiplies a mode by 61 a step). The known answers are the
stability polynomials ``R(z) = sum_{k <= s} z^k / k!`` of the explicit ``s``-stage methods of
order ``s``: Euler's interval on the negative real axis is 2, the second-order methods' 2, the
third-order ones' 2.5127, RK4's 2.7853, and RK4 holds on the imaginary axis up to ``2 sqrt 2``
(``|R(iy)|^2 = 1 - y^6 / 72 + y^8 / 576``).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from conftest import ROOT

from aci.check import amplification, largest_stable_step, linearised_eigenvalues, start_step_warnings
from aci.check import main as check_main
from aci.config import load_config
from aci.solver import METHODS, method_class

EXTRAPOLATION = ROOT / "configs" / "five_agents_extrapolation.yaml"

# the real stability intervals, to 1e-9 (roots of |R(-x)| = 1, the numbers torchdiffeq's
# methods in aci.solvers carry as stability_interval to four or five digits)
REAL_INTERVAL = {1: 2.0, 2: 2.0, 3: 2.512745326618, 4: 2.785293563405}


@pytest.mark.parametrize("stages", [1, 2, 3, 4])
@pytest.mark.parametrize("rate", [1.0, 250.0])
def test_the_largest_stable_step_of_a_real_mode_is_the_stability_interval(stages, rate):
    h = largest_stable_step(stages, [-rate])
    assert h * rate == pytest.approx(REAL_INTERVAL[stages], rel=1e-9, abs=0)
    assert amplification(stages, -rate * h) == pytest.approx(1.0, abs=1e-9)
    assert amplification(stages, -rate * h * 1.001) > 1.0


def test_known_boundaries_off_the_real_axis():
    # Euler, lambda = -1 + i: |1 + h lambda|^2 = (1 - h)^2 + h^2 <= 1 iff h <= 1
    assert largest_stable_step(1, [-1 + 1j]) == pytest.approx(1.0, rel=1e-9)
    # RK4 next to the imaginary axis: |R(iy)| <= 1 iff |y| <= 2 sqrt 2
    assert largest_stable_step(4, [-1e-12 + 1j]) == pytest.approx(2 * math.sqrt(2), rel=1e-6)
    # the smallest over the modes; modes with a non-negative real part are not its business
    assert largest_stable_step(4, [-1.0, -10.0, 0.5, 0.0]) == pytest.approx(REAL_INTERVAL[4] / 10, rel=1e-9)
    assert largest_stable_step(4, [0.5, 2j]) == math.inf


def test_a_growing_mode_or_a_nan_does_not_hide_a_stable_mode_the_step_destabilises():
    cfg = load_config(EXTRAPOLATION)
    # RK4 at 0.01 s: |R(0.5)| = 1.65 for the growing mode, |R(-3)| = 1.375 for the stable one
    for eig in ([50.0, -300.0], [complex("nan"), -300.0]):
        (text,) = start_step_warnings(_with_step(cfg, 0.01), np.array(eig, dtype=complex))
        assert "lambda = -300+0j" in text and "|R(h lambda)| = 1.375" in text
    assert start_step_warnings(_with_step(cfg, 0.01), np.array([50.0, -100.0])) == []


def test_the_polynomial_is_refused_beyond_four_stages():
    with pytest.raises(ValueError, match="stages = 5"):
        amplification(5, -1.0)
    with pytest.raises(ValueError, match="stages = 0"):
        largest_stable_step(0, [-1.0])


def test_every_registered_method_names_its_stages_and_they_match_its_interval():
    for name in METHODS:
        cls = method_class(name)
        assert cls.state_stages in (1, 2, 3, 4), name
        if cls.stability_interval is not None:  # the critic's warning's number, to its digits
            assert cls.stability_interval == pytest.approx(REAL_INTERVAL[cls.state_stages], abs=5e-5)


def _with_step(cfg, step):
    return dataclasses.replace(cfg, solver=dataclasses.replace(cfg.solver, step_size=step))


def test_the_warning_fires_just_above_the_largest_stable_step_and_not_below():
    cfg = load_config(EXTRAPOLATION)
    eig = linearised_eigenvalues(cfg)
    h = largest_stable_step(4, eig)
    assert 1e-3 < h < 10  # the config's 1e-3 step holds
    assert start_step_warnings(cfg, eig) == []
    assert start_step_warnings(_with_step(cfg, 0.99 * h), eig) == []
    (text,) = start_step_warnings(_with_step(cfg, 1.01 * h), eig)
    fastest = eig[np.argmax(amplification(4, 1.01 * h * eig))]
    assert f"|lambda| = {abs(fastest):.4g} /s" in text
    printed = float(text.split("use solver.step_size <= ")[1].split(",")[0])
    assert printed <= h < printed * 1.01  # rounded down to 3 digits: the step it names holds
    assert start_step_warnings(_with_step(cfg, printed), eig) == []
    assert abs(fastest) == pytest.approx(np.abs(eig).max())  # here the fastest mode is the first to go


def test_check_names_the_step_in_its_report(capsys):
    h = largest_stable_step(4, linearised_eigenvalues(load_config(EXTRAPOLATION)))
    assert 0.05 < h < 0.1  # so that 0.1 s is above it and 0.05 s below, both on the config's grids
    grid = ["--set", "solver.record_every=0.1"]
    assert check_main([str(EXTRAPOLATION), "--set", "solver.step_size=0.1", *grid]) == 0  # a warning, not a refusal
    out = capsys.readouterr().out
    assert "warning: the start's linearised loop has a mode" in out and "no warnings" not in out
    assert check_main([str(EXTRAPOLATION), "--set", "solver.step_size=0.05", *grid]) == 0
    assert "start's linearised loop has a mode" not in capsys.readouterr().out


def test_the_random_graph_benchmark_picks_a_step_the_start_can_take():
    """experiments/random_graphs.py --step auto: the largest 0.01 / 2^k within half the start's
    stable step. On graph 6 (the fastest start, |lambda| = 700 /s) RK4's stable step is
    2.785 / 700 ~ 4e-3: 0.01 and 0.005 exceed half of it, 2.5e-3 does too, 1.25e-3 does not."""
    import importlib.util
    import sys

    sys.path.insert(0, str(ROOT / "experiments"))
    spec = importlib.util.spec_from_file_location("random_graphs_experiment",
                                                  ROOT / "experiments" / "random_graphs.py")
    rg = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(rg)
    from aci.config import from_dict

    for k, expected in ((6, 1.25e-3), (14, 0.01)):
        cfg = from_dict(rg.config_dict(rg.graph_of(k), "extrapolation", starts=1, duration=1.0, step=None,
                                       record_every=0.1))
        eig = linearised_eigenvalues(cfg)
        step = rg.auto_step(cfg, eig, cap=rg.AUTO_STEP_CAP)
        assert step == expected
        assert step <= 0.5 * largest_stable_step(4, eig) < 2 * step or step == rg.AUTO_STEP_CAP
        assert start_step_warnings(_with_step(cfg, step), eig) == []
        # the benchmark's first tables ran every graph at 0.01 s: graph 6 cannot take it
        assert (start_step_warnings(_with_step(cfg, 0.01), eig) != []) == (k == 6)
