"""sfly campaign: cells on a real Dask LocalCluster (two worker processes), each an ordinary
run folder made by its own sfly process; resumable; failures recorded; bad input refused."""
import csv
import json
import subprocess

import pytest

from common.files import MANIFEST, is_complete
from common.links import free_port
from conftest import ROOT, SFLY
from tools.campaign import WALL_FIGURES

pytestmark = pytest.mark.xdist_group("wall_clock")       # not beside the real-time loop (test_realtime_vision)

SMALLEST = '''job = "sim"                                  # the sfly sub-command each cell runs
args = ["--vehicles", "1", "--duration", "20"]
[matrix]
seed = [1, 2, 3, 4]                          # each key becomes --<key> VALUE (or a scenario key, documented)
'''


def campaign(file, out, *extra, timeout=600):
    return subprocess.run(SFLY + ["campaign", str(file), "--out", str(out), *extra], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def rows(out):
    with open(out / "results.csv") as f:
        return list(csv.DictReader(f))


def deterministic(row):
    return {k: v for k, v in row.items() if not WALL_FIGURES.search(k) and k != "cell_wall_s"}


@pytest.fixture(scope="module")
def smallest(tmp_path_factory):
    d = tmp_path_factory.mktemp("campaign")
    (d / "c.toml").write_text(SMALLEST)
    r = campaign(d / "c.toml", d / "out", "--workers", "2")
    return d, r


def test_the_smallest_campaign_runs_as_written(smallest):
    d, r = smallest
    out = d / "out"
    assert r.returncode == 0, r.stderr + r.stdout
    assert r.stderr == ""                                        # Dask's own logging kept quiet
    assert "4 of 4 cells done" in r.stdout and r.stdout.strip().splitlines()[-1].startswith("campaign c: 4 cells, 4 run")
    got = rows(out)
    assert [x["matrix.seed"] for x in got] == ["1", "2", "3", "4"] and {x["status"] for x in got} == {"done"}
    for x in got:
        assert float(x["sim_time_s"]) == pytest.approx(20.0)
        assert float(x["vehicles.v1.max_altitude_m"]) == pytest.approx(2.0, abs=0.2)
        assert is_complete(out / "runs" / x["cell"]) == (True, "")
    # different seeds, different noise: the figures differ between cells
    assert len({x["vehicles.v1.hover.rms_horizontal_m"] for x in got}) == 4
    page = (out / "report.html").read_text()
    assert "vehicles.v1.max_altitude_m" in page and "data:image/png;base64," in page
    assert "http://" not in page and "https://" not in page and "<script" not in page    # self-contained
    assert (out / "campaign.json").is_file() and len(list((out / "cells").glob("*.json"))) == 4


def test_rerun_skips_complete_cells_and_runs_what_is_missing(smallest):
    d, _ = smallest
    out = d / "out"
    before = rows(out)
    again = campaign(d / "c.toml", out, "--workers", "2")
    assert again.returncode == 0 and "all 4 cells complete already" in again.stdout
    assert rows(out) == before
    (out / "runs" / before[2]["cell"] / MANIFEST).unlink()             # as if that run had been killed
    third = campaign(d / "c.toml", out, "--workers", "2")
    assert third.returncode == 0 and "1 run, 3 complete already" in third.stdout
    # the same campaign file and seed: the same results (wall times aside)
    assert [deterministic(x) for x in rows(out)] == [deterministic(x) for x in before]


def test_scenario_keys_parameters_a_failing_and_a_slow_cell(tmp_path):
    (tmp_path / "base.toml").write_text("duration_s = 3.0\n")
    (tmp_path / "c.toml").write_text('''job = "sim"
args = ["--duration", "3"]
scenario = "base.toml"
[matrix]
"param.MPC_XY_VEL_MAX" = [3.5]
"scenario.hil_rate_hz" = [500]
[[cells]]
"param.MPC_XY_VEL_MAX" = 4.5
"scenario.hil_rate_hz" = 1000
[[cells]]
"param.MPC_XY_VEL_MAX" = 5.5
"scenario.hil_rate_hz" = 1000
duration = "oops"
''')
    r = campaign(tmp_path / "c.toml", tmp_path / "out", "--workers", "2")
    assert r.returncode == 1, r.stdout + r.stderr
    got = {x["cell"]: x for x in rows(tmp_path / "out")}
    assert [x["status"] for x in got.values()] == ["done", "done", "failed"]
    bad = [line for line in r.stdout.splitlines() if " failed: " in line and ": cell " in line]
    assert len(bad) == 1 and "oops" in bad[0]
    cfg = json.loads((tmp_path / "out" / "runs" / next(iter(got)) / "config.json").read_text())
    assert cfg["scenario"]["hil_rate_hz"] == 500 and cfg["parameters"]["vehicle1"]["MPC_XY_VEL_MAX"] == 3.5
    # a cell over its time limit is stopped and recorded as such
    (tmp_path / "slow.toml").write_text('job = "sim"\nargs = ["--duration", "600"]\ntimeout_s = 3\n[matrix]\nseed = [1]\n')
    s = campaign(tmp_path / "slow.toml", tmp_path / "slow", "--workers", "1")
    assert s.returncode == 1 and rows(tmp_path / "slow")[0]["status"] == "timed out"


@pytest.mark.parametrize("text, message", [
    ('job = "fly-to-the-moon"\n[matrix]\nseed = [1]\n', "job = 'fly-to-the-moon': unknown"),
    ('job = "sim"\n[matrix]\ncolour = [1]\n', "matrix key 'colour': not an option"),
    ('job = "sim"\n[matrix]\n"param.NO_SUCH" = [1]\n', "NO_SUCH is not a parameter"),
    ('job = "sim"\n[matrix]\n"scenario.hil_rate_hz" = [7]\n', "hil_rate_hz"),
    ('job = "sim"\n', "an empty matrix"),
    ('job = "sim"\n[matrix]\nseed = []\n', "a non-empty list"),
    ('job = "sim"\nargs = ["--out", "x"]\n[matrix]\nseed = [1]\n', "--out is the campaign's"),
    ('job = "sim"\nsedd = 1\n[matrix]\nseed = [1]\n', "unknown key 'sedd'"),
    ('job = "sim"\n[matrix\n', "campaign file"),
])
def test_bad_campaign_files_are_one_line_before_anything_runs(tmp_path, text, message):
    (tmp_path / "c.toml").write_text(text)
    r = campaign(tmp_path / "c.toml", tmp_path / "out", timeout=60)
    assert r.returncode != 0 and message in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out" / "runs").exists()


def test_a_folder_of_another_campaign_and_an_unreachable_scheduler(smallest, tmp_path):
    d, _ = smallest
    (tmp_path / "other.toml").write_text('job = "sim"\n[matrix]\nseed = [5]\n')
    r = campaign(tmp_path / "other.toml", d / "out", timeout=60)
    assert r.returncode != 0 and "holds another campaign" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    (tmp_path / "stray").mkdir()
    (tmp_path / "stray" / "notes.txt").write_text("mine")
    r = campaign(tmp_path / "other.toml", tmp_path / "stray", timeout=60)
    assert r.returncode != 0 and "not empty" in r.stderr
    port = free_port()
    r = campaign(tmp_path / "other.toml", tmp_path / "out", "--scheduler", f"tcp://127.0.0.1:{port}", timeout=120)
    assert r.returncode != 0 and f"cannot reach the Dask scheduler at tcp://127.0.0.1:{port}" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not (tmp_path / "out" / "runs").exists()


def test_relative_paths_mean_what_they_mean_by_hand(tmp_path):
    """Run from another directory: --out, the base scenario and the cells' args are relative to it."""
    (tmp_path / "base.toml").write_text("duration_s = 2.0\n")
    (tmp_path / "c.toml").write_text('job = "sim"\nscenario = "base.toml"\n[matrix]\n"scenario.seed" = [3]\n')
    r = subprocess.run(SFLY + ["campaign", "c.toml", "--out", "out", "--workers", "1"], cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    (cell,) = rows(tmp_path / "out")
    assert cell["status"] == "done" and float(cell["sim_time_s"]) == 2.0
    assert is_complete(tmp_path / "out" / "runs" / cell["cell"]) == (True, "")
