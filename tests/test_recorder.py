"""The run's records streamed to their files: bounded memory, the same figures as the whole
record, and files a killed writer leaves readable (whole lines, evo's reader)."""
import dataclasses

import numpy as np
import pytest
from evo.tools import file_interface

from common.config import Scenario
from common.files import PAGE_BYTES
from tools.recorder import FIGURE_ROWS, HoverStats, Rows, TumWriter, VehicleRecord, read_tum
from tools.sim import Simulation, hover_stats


def test_rows_with_a_cap_stay_evenly_spaced_and_bounded():
    r = Rows(2, cap=16)
    for i in range(1000):
        r.append((i, -i))
        assert len(r) < 16
    a = np.asarray(r)
    step = np.diff(a[:, 0])
    assert np.all(step == step[0]) and a[0, 0] == 0 and step[0] == r.stride
    assert 1000 - a[-1, 0] <= r.stride and np.all(a[:, 1] == -a[:, 0])
    whole = Rows(2)
    for i in range(1000):
        whole.append((i, -i))
    assert len(whole) == 1000
    with pytest.raises(ValueError):
        Rows(2, cap=1)


def _streamed_hover(truth, setpoints, lag_rows=0):
    """HoverStats fed as Simulation feeds it: truth first, each setpoint reaching it lag_rows later."""
    h = HoverStats()
    sp = list(setpoints)
    k = 0
    for i, row in enumerate(truth):
        h.truth(row[0], row[1:4])
        while k < len(sp) and sp[k][0] <= truth[max(0, i - lag_rows)][0]:
            h.setpoint(sp[k][0], sp[k][1:4])
            k += 1
    for s in sp[k:]:
        h.setpoint(s[0], s[1:4])
    return h.result()


@pytest.mark.parametrize("seed", range(6))
def test_hover_stats_as_they_come_equal_the_whole_record(seed):
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, 120.0, 0.01)
    truth = np.column_stack([t, rng.normal(0, 0.05, (len(t), 3)), np.ones(len(t)), np.zeros((len(t), 3))])
    # setpoints at 20 Hz in a few holds of random lengths, a moving stretch between them
    ts = np.arange(0.0, 120.0, 0.05)
    sp = np.zeros((len(ts), 4))
    sp[:, 0] = ts
    change = np.sort(rng.choice(len(ts), 5, replace=False))
    target = np.zeros(3)
    for i in range(len(ts)):
        if i in change:
            target = rng.normal(0, 3, 3)
        sp[i, 1:4] = target if rng.random() > 0.02 * (seed % 2) else target + 1.0   # odd seeds: glitches
    want = hover_stats(truth, sp)
    for lag in (0, 3):
        got = _streamed_hover(truth, sp, lag)
        if want is None:
            assert got is None
            continue
        assert {k: got[k] for k in ("from_s", "to_s", "target_ned_m")} == \
               {k: want[k] for k in ("from_s", "to_s", "target_ned_m")}
        assert got["rms_horizontal_m"] == pytest.approx(want["rms_horizontal_m"], rel=1e-9)
        assert got["rms_vertical_m"] == pytest.approx(want["rms_vertical_m"], rel=1e-9)


def test_hover_stats_without_setpoints_or_a_long_enough_hold():
    h = HoverStats()
    assert h.result() is None
    h.setpoint(0.0, (0, 0, -2))
    for i in range(700):
        h.truth(i * 0.01, (0, 0, -2))
    h.setpoint(7.0, (0, 0, -2))
    assert h.result() is None                       # 4 s after the 3 s settle: under 5 s


def test_tum_lines_never_cross_a_page_and_every_cut_at_a_page_reads(tmp_path):
    rng = np.random.default_rng(3)
    w = TumWriter(tmp_path / "t.tum")
    n = 5000
    rows = np.column_stack([np.arange(n) * 0.01, rng.normal(0, 300, (n, 3)), rng.normal(0, 1, (n, 4))])
    for i, row in enumerate(rows):
        w.add(row)
        if i % 37 == 0:
            w.flush()
    w.close()
    data = (tmp_path / "t.tum").read_bytes()
    starts = np.cumsum([0] + [len(x) + 1 for x in data.split(b"\n")[:-1]])
    for a, b in zip(starts[:-1], starts[1:]):
        line = data[a:b]
        if not line.startswith(b"#"):
            assert a // PAGE_BYTES == (b - 1) // PAGE_BYTES, "a data line across a page"
    back = read_tum(tmp_path / "t.tum")
    assert back.shape == (n, 8) and w.rows == n
    assert np.allclose(back, rows, atol=1e-6)
    # a writer killed inside a write(2) leaves the file cut at a page boundary: still evo's
    for cut in range(PAGE_BYTES, len(data), PAGE_BYTES * 7):
        p = tmp_path / "cut.tum"
        p.write_bytes(data[:cut])
        traj = file_interface.read_tum_trajectory_file(str(p))
        assert traj.num_poses == len(read_tum(p)) > 0


def test_a_record_streams_to_its_files_and_keeps_a_bounded_copy(tmp_path):
    from conftest import rerun_verify_and_list
    from tools.recorder import RunRecording
    rec = RunRecording(tmp_path / "run.rrd")
    r = VehicleRecord(1, 6, folder=tmp_path, recording=rec, offset_ned_m=(1.0, 2.0, 0.0))
    n = 3 * FIGURE_ROWS
    for i in range(n):
        t = i * 0.01
        r.add_truth(t, (np.sin(t), np.cos(t), -2.0), (1.0, 0.0, 0.0, 0.0))
        if i % 2 == 0:
            r.add_motors(t, [0.5] * 6)
        if i % 5 == 0:
            r.add_setpoint(t, (0.0, 0.0, -2.0))
    # the file has had everything up to the last whole second before close
    assert len(read_tum(tmp_path / "groundtruth.tum")) >= n - 100
    r.close()
    rec.close()
    assert len(r.truth) <= FIGURE_ROWS and len(r.motors) <= FIGURE_ROWS and len(r.setpoints) <= FIGURE_ROWS
    truth = r.truth_array()
    assert len(truth) == n and np.allclose(truth[:, 1], np.sin(np.arange(n) * 0.01), atol=1e-6)
    assert r.max_altitude_m == 2.0 and r.final_altitude_m == 2.0
    assert r.hover.result()["rms_vertical_m"] == pytest.approx(0.0)
    listing = rerun_verify_and_list(tmp_path / "run.rrd")
    for entity in ("/world/vehicle1", "/world/setpoint1", "/world/path1", "/vehicle1/motors/m6"):
        assert entity in listing, entity


def test_a_streamed_run_folder_holds_the_same_flight_as_memory(tmp_path):
    sc = dataclasses.replace(Scenario(), duration_s=8.0)
    runs = []
    for out in (tmp_path / "a", None):
        sim = Simulation(sc, gcs_url=None, out_dir=out, speed=0)
        sim.run(sc.duration_s)
        runs.append((sim.vehicles[0].record.truth_array(), sim.finish()))
    (streamed, s1), (memory, s2) = runs
    assert streamed.shape == memory.shape
    assert np.allclose(streamed, memory, atol=2e-6)
    for k in ("max_altitude_m", "final_altitude_m", "hover"):
        assert s1["vehicles"][0][k] == s2["vehicles"][0][k]
