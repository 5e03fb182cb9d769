"""TensorBoard logging and the progress bar, read back the way TensorBoard reads them."""

from __future__ import annotations

import io
import re

import numpy as np
import pytest
from conftest import ROOT
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.hparams import plugin_data_pb2
from tensorboard.util import tensor_util

from aci.api import run
from aci.config import load_config
from aci.logger import _png_summary, custom_scalars_layout, step_unit, whole_records_end
from aci.runner import Progress
from aci.trajectory import Trajectory

SINGLE = str(ROOT / "configs" / "single_agent.yaml")
FIVE = str(ROOT / "configs" / "five_agents.yaml")
# 0.05 s in records of 0.01 s: records 0..5, chunks end at records 2, 4 and 5 (the last).
SHORT = ["solver.duration=0.05", "solver.chunk=0.02", "solver.compile=false"]
PER_AGENT = ("consensus/error_norm", "consensus/state_norm", "identifier/error_norm",
             "critic/bellman_error", "critic/gain_trace", "critic/gain_min_eigenvalue",
             "actor/weight_gap", "actor/policy", "cost/accumulated")


def accumulator(run_dir):
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0, "tensors": 0, "images": 0})
    acc.Reload()
    return acc


@pytest.fixture(scope="module")
def single_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tb") / "run"
    run(load_config(SINGLE, SHORT), out, quiet=True, figures=True)
    return out, accumulator(out)


def test_every_tag_has_every_record(single_run):
    _, acc = single_run
    scalars = set(acc.Tags()["scalars"])
    expected = {f"{group}/agent_1" for group in PER_AGENT}
    expected |= {f"critic/weights/agent_1/w0{k}" for k in (1, 2, 3)}  # M_1 = 3
    expected.add("time/simulated_s")
    assert expected <= scalars, expected - scalars
    for tag in expected:
        assert [e.step for e in acc.Scalars(tag)] == list(range(0, 60, 10)), tag
    # The step is simulated time in milliseconds.
    t = [e.value for e in acc.Scalars("time/simulated_s")]
    np.testing.assert_allclose(t, 0.01 * np.arange(6), rtol=1e-7)  # float32 in the event file
    # One speed point per chunk, at the chunk's last record.
    assert [e.step for e in acc.Scalars("perf/sim_seconds_per_wall_second")] == [20, 40, 50]


def test_logged_values_are_the_trajectory(single_run):
    out, acc = single_run
    traj = Trajectory.load(out / "trajectory.npz")
    rows = {
        "consensus/error_norm/agent_1": np.linalg.norm(traj.error[:, 0, 0], axis=-1),
        "identifier/error_norm/agent_1": traj.identifier_error[:, 0, 0],
        "critic/bellman_error/agent_1": traj.bellman_error[:, 0, 0],
        "critic/weights/agent_1/w02": traj.critic_weights[:, 0, 0, 1],
        "critic/gain_trace/agent_1": traj.critic_gain_trace[:, 0, 0],
        "actor/weight_gap/agent_1": np.linalg.norm(
            traj.actor_weights[:, 0, 0] - traj.critic_weights[:, 0, 0], axis=-1),
        "actor/policy/agent_1": traj.policy[:, 0, 0, 0],
        "cost/accumulated/agent_1": traj.cost[:, 0, 0],
    }
    for tag, expected in rows.items():
        logged = np.array([e.value for e in acc.Scalars(tag)])
        # The event file stores float32: a relative rounding of at most 6e-8.
        np.testing.assert_allclose(logged, expected, rtol=2e-7, atol=0, err_msg=tag)
    # The gain starts at 5000 I on 3 functions; its smallest eigenvalue is logged, not the
    # padded zeros (there are none for one agent) nor the trace.
    assert acc.Scalars("critic/gain_min_eigenvalue/agent_1")[0].value == 5000.0
    assert acc.Scalars("critic/gain_trace/agent_1")[0].value == 15000.0


def test_hyperparameters_metrics_and_figures(single_run):
    out, acc = single_run
    (text,) = acc.Tensors("hyperparameters/text_summary")
    table = tensor_util.make_ndarray(text.tensor_proto).item().decode()
    assert table.startswith("|parameter|value|\n|-|-|\n")
    assert "|solver.step_size|0.0005|" in table and "|agents.1.critic.eta_c|2.0|" in table
    content = acc.PluginTagToContent("hparams")
    start = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/session_start_info"])
    assert start.session_start_info.hparams["agents.1.critic.eta_c"].number_value == 2.0
    for tag in ("final/state_norm/agent_1", "final/cost/agent_1", "final/diverged"):
        assert len(acc.Scalars(tag)) == 1, tag
    assert acc.Scalars("final/diverged")[0].value == 0.0
    assert set(acc.Tags()["images"]) == {f"figures/{name}" for name in (
        "topology", "states", "consensus", "controls", "learning_errors", "value_weights")}
    # TensorBoard holds the run directory's PNG files as they are (drawn once), with their size.
    import matplotlib.image

    for tag in acc.Tags()["images"]:
        (image,) = acc.Images(tag)
        png = (out / f"{tag.removeprefix('figures/')}.png").read_bytes()
        assert image.encoded_image_string == png, tag
        height, width = matplotlib.image.imread(out / f"{tag.removeprefix('figures/')}.png").shape[:2]
        assert (image.width, image.height) == (width, height), tag


def test_log_every_and_five_agent_tags(tmp_path):
    cfg = load_config(FIVE, ["solver.duration=0.04", "solver.chunk=0.02", "solver.compile=false",
                             "log.every=2"])
    run(cfg, tmp_path, quiet=True, figures=False)
    acc = accumulator(tmp_path)
    scalars = set(acc.Tags()["scalars"])
    # Each agent logs one weight per basis function: M = 6, 3, 10, 10, 10.
    for agent, n_basis in zip(range(1, 6), (6, 3, 10, 10, 10), strict=True):
        weights = {t for t in scalars if t.startswith(f"critic/weights/agent_{agent}/")}
        assert weights == {f"critic/weights/agent_{agent}/w{k:02d}"
                           for k in range(1, n_basis + 1)}
        for group in PER_AGENT:
            assert [e.step for e in acc.Scalars(f"{group}/agent_{agent}")] == [0, 20, 40], group
    # The padded block of agent 2's gain is not its smallest eigenvalue: gamma(0) = g I on its 3
    # functions, so the logged minimum at t = 0 is g itself.
    assert acc.Scalars("critic/gain_min_eigenvalue/agent_2")[0].value == \
        cfg.agents[1].critic.initial_gain


def test_log_can_be_switched_off(tmp_path):
    run(load_config(SINGLE, [*SHORT, "log.tensorboard=false"]), tmp_path, quiet=True,
        figures=False)
    assert not list(tmp_path.glob("events.out.tfevents.*"))


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_progress_bar_shows_time_rate_and_eta():
    stream = _Terminal()
    bar = Progress(2.0, stream=stream)
    bar.update(0.5, "max|x| = 1.0e+00")
    bar.update(1.0)
    bar.close()
    text = stream.getvalue()
    assert "t = 1.00/2.00 s" in text  # simulated time
    assert "sim s/s" in text  # simulated seconds per wall second
    assert "<" in text and "max|x| = 1.0e+00" in text  # elapsed<remaining (ETA), postfix


def test_progress_bar_is_quiet_off_a_terminal_or_when_asked():
    for stream, quiet in ((io.StringIO(), False), (_Terminal(), True)):
        bar = Progress(2.0, quiet=quiet, stream=stream)
        bar.update(1.0)
        bar.close()
        assert stream.getvalue() == "" and not bar.enabled


def test_one_event_file_and_the_step_keeps_its_meaning(tmp_path):
    # Records of 5 ms logged every 2nd and records of 10 ms: the same simulated times get the
    # same steps (milliseconds), and each run writes one event file, hparams included.
    steps = {}
    for name, overrides in (("coarse", []), ("fine", ["solver.record_every=0.005", "log.every=2"])):
        out = tmp_path / name
        run(load_config(SINGLE, [*SHORT, *overrides]), out, quiet=True, figures=False)
        assert len(list(out.glob("events.out.tfevents.*"))) == 1, name
        assert not [p for p in out.rglob("*") if p.is_dir()], name  # no hparams subfolder
        acc = accumulator(out)
        steps[name] = [e.step for e in acc.Scalars("consensus/state_norm/agent_1")]
        t = [e.value for e in acc.Scalars("time/simulated_s")]
        np.testing.assert_allclose(t, np.asarray(steps[name]) * 1e-3, rtol=1e-7, atol=1e-12)
        assert "_hparams_/session_start_info" in acc.PluginTagToContent("hparams")
    assert steps["coarse"] == steps["fine"] == [0, 10, 20, 30, 40, 50]


def test_step_unit():
    assert step_unit(0.01) == step_unit(0.001) == step_unit(1.0) == 1e-3
    assert step_unit(5e-4) == step_unit(0.0125) == 1e-6


def test_custom_scalars_overlay_every_agent(single_run):
    out, acc = single_run
    from tensorboard.plugins.custom_scalar import layout_pb2

    (event,) = acc.Tensors("custom_scalars__config__")
    layout = layout_pb2.Layout.FromString(tensor_util.make_ndarray(event.tensor_proto).item())
    charts = {c.title: list(c.multiline.tag) for cat in layout.category for c in cat.chart}
    tags = set(acc.Tags()["scalars"])
    # Every per-agent quantity has one chart whose patterns match its tag of every agent.
    for group in PER_AGENT:
        matching = [t for t in charts.values() if any(re.match(p, f"{group}/agent_1") for p in t)]
        assert len(matching) == 1, group
    assert any(re.match(p, "critic/weights/agent_1/w03") for p in charts["Wc_1 (agent 1)"])
    assert {f"{g}/agent_1" for g in PER_AGENT} <= tags
    big = custom_scalars_layout(12)
    pattern = big["consensus"]["||e_i||, local consensus error"][1][0]
    assert all(re.match(pattern, f"consensus/error_norm/agent_{i}") for i in (1, 9, 12))
    assert not re.match(pattern, "consensus/error_norm/agent_1/x")


def test_whole_records_end_cuts_a_half_written_record(tmp_path):
    out = tmp_path / "run"
    run(load_config(SINGLE, [*SHORT, "log.every=5"]), out, quiet=True, figures=False)
    (events,) = out.glob("events.out.tfevents.*")
    data = events.read_bytes()
    assert whole_records_end(events) == len(data)
    for cut in (1, 11, 13, len(data) - 1):  # inside a header, its CRC, the data, the last CRC
        partial = tmp_path / f"cut{cut}"
        partial.write_bytes(data[:cut])
        end = whole_records_end(partial)
        assert end < cut
        # what is left is whole records: cut there, the file reads to its end
        partial.write_bytes(data[:end])
        assert whole_records_end(partial) == end
    # the first record is 12 + length + 4 bytes; a cut after it keeps it
    first = 16 + int.from_bytes(data[:8], "little")
    (tmp_path / "one").write_bytes(data[:first + 5])
    assert whole_records_end(tmp_path / "one") == first
    corrupt = bytearray(data)
    corrupt[-1] ^= 0xFF  # the last record's data CRC
    (tmp_path / "corrupt").write_bytes(bytes(corrupt))
    assert 0 < whole_records_end(tmp_path / "corrupt") < len(data)


def test_png_summary_refuses_other_bytes():
    with pytest.raises(ValueError, match="not PNG bytes"):
        _png_summary("figures/x", b"GIF89a" + bytes(30))
