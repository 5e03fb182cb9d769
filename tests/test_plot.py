"""python -m aci.plot regenerates a run's figures from trajectory.npz and config.yaml."""

from __future__ import annotations

from conftest import ROOT

from aci.api import run
from aci.config import load_config
from aci.plot import main

SINGLE = str(ROOT / "configs" / "single_agent.yaml")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
FIGURES = ("topology.png", "states.png", "consensus.png", "controls.png", "learning_errors.png",
           "value_weights.png")


def test_plot_regenerates_every_figure(tmp_path, capsys):
    cfg = load_config(SINGLE, ["solver.duration=0.03", "solver.compile=false",
                               "log.tensorboard=false"])
    run(cfg, tmp_path / "run", quiet=True, figures=False)
    assert not list((tmp_path / "run").glob("*.png"))
    assert main([str(tmp_path / "run"), "--out", str(tmp_path / "figs")]) == 0
    printed = capsys.readouterr().out.split()
    assert sorted(printed) == sorted(str(tmp_path / "figs" / f) for f in FIGURES)
    for name in FIGURES:
        assert (tmp_path / "figs" / name).read_bytes()[:8] == PNG_MAGIC, name
    assert not list((tmp_path / "figs").glob(".*.tmp"))  # written atomically


def test_plot_of_a_directory_that_is_no_run(tmp_path, capsys):
    assert main([str(tmp_path)]) == 2
    assert "trajectory.npz" in capsys.readouterr().err
