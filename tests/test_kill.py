"""kill -9 of each process of a run at a seeded random moment: every file it wrote reads to its
last whole record (tools.runcheck: pymavlink, evo, our EuRoC reader, rerun rrd verify), and the
folder does not look complete. The parameter store survives a kill in a stream of PARAM_SETs."""
import json
import random
import subprocess

import pytest

from common.files import MANIFEST, is_complete
from conftest import ROOT, SFLY
from tools.bench.kill import kill_once, kill_params_once
from tools.runcheck import check_folder


def _records(r, suffix):
    return [n for path, n in r.records.items() if path.endswith(suffix)]


@pytest.mark.parametrize("job, seed", [("sim", 11), ("bridge", 12), ("autopilot", 13), ("fly", 14), ("record", 15)])
def test_a_killed_run_leaves_readable_files_and_no_manifest(job, seed, tmp_path):
    r = kill_once(job, tmp_path, random.Random(seed))
    assert not r.exited_first, r.note
    assert not r.folder_complete
    assert not r.unreadable, r.unreadable
    assert not (tmp_path / "run" / MANIFEST).exists()
    tlogs = _records(r, ".tlog")
    if job == "record":
        assert [n for p, n in r.records.items() if p.endswith("mav0")][0] > 0      # frames + IMU + truth rows
    else:
        assert tlogs and all(n > 0 for n in tlogs), r.records
    if job in ("sim", "bridge", "fly"):
        assert _records(r, "groundtruth.tum")[0] > 0


def test_the_parameter_store_survives_kills_mid_write(tmp_path):
    rng = random.Random(7)
    for k in range(2):
        r = kill_params_once(tmp_path / f"k{k}", rng)
        assert not r.exited_first, r.note
        assert not r.unreadable, r.unreadable
        assert r.records["param_sets"] > 10 and r.records["tmp_files_left"] <= 1


def test_a_finished_run_is_complete_and_check_says_nothing(tmp_path):
    out = tmp_path / "run"
    subprocess.run(SFLY + ["sim", "--gcs", "none", "--speed", "0", "--duration", "3", "--state-root", "none",
                           "--out", str(out)], cwd=ROOT, check=True, capture_output=True, timeout=120)
    assert is_complete(out) == (True, "")
    m = json.loads((out / MANIFEST).read_text())
    assert m["command"] == "sim" and {"hil.tlog", "groundtruth.tum", "run.rrd", "config.json"} <= set(m["files"])
    ok = subprocess.run(SFLY + ["check", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0 and ok.stdout == "" and ok.stderr == ""
    # a listed file gone: no longer complete, and said in one line
    (out / "flight.png").unlink()
    bad = subprocess.run(SFLY + ["check", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 1 and "flight.png is listed" in bad.stdout and len(bad.stdout.splitlines()) == 1
    # a corrupt file: exit 2, the file named
    (out / "config.json").write_text("{not json")
    r = check_folder(out)
    assert not r.readable and [c.path for c in r.files if not c.ok] == ["config.json"]
    worse = subprocess.run(SFLY + ["check", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert worse.returncode == 2 and "config.json (JSONDecodeError" in worse.stdout


def test_check_of_a_missing_folder_is_one_line(tmp_path):
    r = subprocess.run(SFLY + ["check", str(tmp_path / "nowhere")], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode != 0 and "no such run folder" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_a_euroc_folder_left_at_any_stage_of_its_writer_reads(tmp_path):
    """The writer's states a kill can leave: just made (no sensor yet), a camera and rows, never closed."""
    from test_euroc import CAMS, IMU_INFO, synthetic
    from companion.euroc import EurocWriter
    w = EurocWriter(tmp_path / "a" / "run", imu=IMU_INFO)
    r = check_folder(tmp_path / "a" / "run")
    assert r.readable and not r.complete and "no sensor yet" in r.files[0].note
    imu, gt, frames = synthetic(n_imu=30, n_frames=3)
    w.add_camera(CAMS[0])
    for t, img in frames["cam0"]:
        w.write_frame("cam0", t, img)
    w.write_imu(imu)
    w.write_groundtruth(gt)
    r = check_folder(tmp_path / "a" / "run")                   # never closed, as after a kill
    assert r.readable, [c.error for c in r.files]
    assert r.files[0].records == 3 + len(imu) + len(gt)
