"""experiments/faults.py: the survival criteria and the bisections, against a stand-in for the runs
whose survival threshold is known (no simulation: each probe's counts come from the threshold)."""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def faults():
    sys.path.insert(0, str(ROOT / "experiments"))
    spec = importlib.util.spec_from_file_location("faults_experiment", ROOT / "experiments" / "faults.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _row(method, label, consensus, diverged=0):
    return {"method": method, "fault": label, "count": 21, "consensus": consensus, "lasting": consensus,
            "diverged": diverged, "wall_s": 1.0}


def test_survival_criteria(faults):
    base = _row("seed", "none", 14)
    assert faults.survives(_row("seed", "loss", 12), base)
    assert not faults.survives(_row("seed", "loss", 11), base)
    assert faults.survives(_row("extrapolation", "loss", 19), None)
    assert not faults.survives(_row("extrapolation", "loss", 18), None)
    assert not faults.survives(_row("extrapolation", "loss", 20, diverged=1), None)


@pytest.mark.parametrize("kind, threshold, resolution", [("loss", 0.63, 0.025), ("loss", 0.1, 0.025),
                                                         ("delay", 0.27, 0.01), ("delay", 0.03, 0.01)])
@pytest.mark.parametrize("method", ["extrapolation", "seed"])
def test_bisection_brackets_the_threshold(faults, monkeypatch, tmp_path, kind, threshold, resolution, method):
    """A stand-in survives exactly the values up to ``threshold``: the bisection must report a
    largest surviving value within one resolution below it and a failing one above it."""
    def fake_evaluate(m, label, overrides, args):
        if label == "none":
            return _row(m, label, 21 if m == "extrapolation" else 14)
        if label in ("loss", "delay"):  # the table's rows: 20% loss, 5 periods of delay
            value = 0.2 if label == "loss" else 5 * faults.PERIOD
        else:
            value = float(label.split("=")[1]) if kind == "loss" else int(label[6:9]) * faults.PERIOD
        ok = value <= threshold + 1e-12
        full = 21 if m == "extrapolation" else 14
        return _row(m, label, full if ok else full - 3)

    monkeypatch.setattr(faults, "evaluate", fake_evaluate)
    args = argparse.Namespace(out=tmp_path, max_delay_periods=160)
    result = faults.bisect(kind, method, args)
    good, bad = result["largest_surviving"], result["smallest_failing"]
    assert good <= threshold + 1e-12 < bad
    assert bad - good <= resolution + 1e-9
    logged = json.loads((tmp_path / f"bisect_{kind}_{method}.json").read_text())
    assert logged["done"] and len(logged["probes"]) == len(result["probes"]) >= 2
