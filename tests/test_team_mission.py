"""`sfly mission` (tools/mission.py, groundstation/live.py): the team explores on vision, the
ground station maps and localises live over the ground link (real TCP on loopback, each vehicle
and the ground station a process of its own), CAO places the team, they fly there and land.

One mission (one vehicle round its pad: the same processes, links and stages as three
over the area, which tools.bench.mission and the slow test below fly) is run once for the
module, its ground station and its vehicle in network namespaces of their own joined by a
virtual Ethernet pair when this machine lets the test make them (root), on loopback otherwise;
the checks read its folder: the layout, the frames, the figures of summary.json, the report in
headless Chromium, the Rerun recording."""
import contextlib
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from tools.mission import MissionError, MissionOptions, check_options, run_mission, schedule

pytestmark = [pytest.mark.xdist_group("mission"), pytest.mark.timeout(2400)]


def test_bad_input_is_one_line_before_anything_flies(tmp_path):
    with pytest.raises(MissionError, match="take-off pads"):
        check_options(MissionOptions(vehicles=9))
    with pytest.raises(MissionError, match="--survey"):
        check_options(MissionOptions(survey="everywhere"))
    from groundstation.link import LinkError
    with pytest.raises(LinkError, match="expected tcpin"):
        check_options(MissionOptions(ground_listen="udp:127.0.0.1:5"))
    with pytest.raises(MissionError, match="exists"):
        (tmp_path / "mav1").mkdir()
        run_mission(tmp_path, MissionOptions(vehicles=1, survey="short"))


def test_schedule_is_a_function_of_the_options():
    a, b = schedule(MissionOptions(survey="short", seed=4)), schedule(MissionOptions(survey="short", seed=4))
    assert a.explore_s == b.explore_s and a.plan_due_s == b.plan_due_s
    assert a.plan_due_s > a.explore_end_s > max(a.explore_s)


@contextlib.contextmanager
def namespaces():
    """Two network namespaces (ground, vehicles) joined by a veth pair on a /24 of their own, or
    None where they cannot be made."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        yield None
        return
    n = os.getpid()
    g, v = f"sfly-g{n}", f"sfly-v{n}"
    net = f"10.{(n >> 8) & 255}.{n & 255}"
    cmds = [["ip", "netns", "add", g], ["ip", "netns", "add", v],
            ["ip", "link", "add", f"sg{n % 100000}", "type", "veth", "peer", "name", f"sv{n % 100000}"],
            ["ip", "link", "set", f"sg{n % 100000}", "netns", g], ["ip", "link", "set", f"sv{n % 100000}", "netns", v],
            ["ip", "-n", g, "addr", "add", f"{net}.1/24", "dev", f"sg{n % 100000}"],
            ["ip", "-n", v, "addr", "add", f"{net}.2/24", "dev", f"sv{n % 100000}"],
            ["ip", "-n", g, "link", "set", f"sg{n % 100000}", "up"], ["ip", "-n", v, "link", "set", f"sv{n % 100000}", "up"],
            ["ip", "-n", g, "link", "set", "lo", "up"], ["ip", "-n", v, "link", "set", "lo", "up"]]
    try:
        for c in cmds:
            if subprocess.run(c, capture_output=True).returncode != 0:
                yield None
                return
        # `hosts` for three processes a vehicle: the simulator halves on the ground's host (as a HIL
        # bench's PC), the FCUs and companions on the other: the HIL and frame links cross the veth pair
        yield {"ground": g, "vehicles": v, "ground_ip": f"{net}.1",
               "prefix": lambda part: ["ip", "netns", "exec", g if part == "ground" or part.endswith(":bridge") else v],
               "hosts": lambda part: f"{net}.1" if part.endswith(":bridge") else None}
    finally:
        for ns in (g, v):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


GCS_LISTENER = """
import json, os, sys, time
from pymavlink import mavutil
m = mavutil.mavlink_connection(sys.argv[1], source_system=255)
seen, kind = {}, None
t_end = time.monotonic() + float(sys.argv[3])
while time.monotonic() < t_end:
    msg = m.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
    if msg is not None and msg.get_srcComponent() == 1:
        seen[msg.get_srcSystem()] = seen.get(msg.get_srcSystem(), 0) + 1
        kind = msg.type
        open(sys.argv[2] + ".part", "w").write(json.dumps({"heartbeats": seen, "type": kind}))
        os.replace(sys.argv[2] + ".part", sys.argv[2])
"""


@pytest.fixture(scope="module")
def mission(tmp_path_factory):
    """The mission, with a GCS (pymavlink, as MAVProxy listens) on the vehicles' UDP port beside it."""
    import sys
    from conftest import free_port
    root = tmp_path_factory.mktemp("mission")
    out = root / "run"
    port = free_port()
    o = MissionOptions(vehicles=1, survey="pads", gcs_url=f"udpout:127.0.0.1:{port}", map_time_s=10.0, hold_s=4.0,
                       build_every_s=30.0)
    with namespaces() as ns:
        pre = ns["prefix"]("vehicle:1") if ns is not None else []
        gcs = subprocess.Popen(pre + [sys.executable, "-c", GCS_LISTENER, f"udpin:127.0.0.1:{port}",
                                      str(root / "gcs.json"), "1500"])
        try:
            if ns is not None:
                s = run_mission(out, o, prefix=ns["prefix"], listen=f"tcpin:{ns['ground_ip']}:0")
            else:
                s = run_mission(out, o)
        finally:
            gcs.kill()
            gcs.wait()
    return out, s, ns


def test_a_gcs_on_udp_sees_the_vehicle_during_the_mission(mission):
    out, _, _ = mission
    got = json.loads((out.parent / "gcs.json").read_text())
    assert got["heartbeats"].get("1", 0) >= 30, got          # one a second over the whole mission
    assert got["type"] == 13                                    # MAV_TYPE_HEXAROTOR


def test_the_parts_ran_in_namespaces_of_their_own(mission):
    out, s, ns = mission
    if ns is None:
        pytest.skip("network namespaces need root and iproute2: the mission ran on loopback")
    log = (out / "logs" / "ground.log").read_text()
    assert f"listening on tcp:{ns['ground_ip']}:" in log
    assert s["failures"] == {} and s["per_vehicle"]["mav1"]["localised"] >= 10


def test_the_mission_completes_with_every_vehicle_at_its_pose(mission):
    out, s, _ = mission
    assert s["failures"] == {}
    pv = s["per_vehicle"]["mav1"]
    assert pv["landed"] and pv["aligned"], pv
    assert pv["localised"] >= 10
    assert pv["ekf_resets"] == 0                              # the climbs included (EkfConfig.depth_walk_*)
    assert pv["cao_pose_error_m"] < 0.3, pv["cao_pose_error_m"]
    assert s["all_at_cao_poses"] and s["global_pose_error_rms_m"] < 0.2
    assert s["map"]["components"] == [["mav1"]]
    assert s["cao"]["visible_share"] > s["cao"]["start_visible_share"]
    gs = s["ground_station"]
    assert [b["error"] for b in gs["builds"]] == [None] * len(gs["builds"]) and len(gs["builds"]) >= 2
    events = [e for _, e in pv["events"]]
    assert "flying plan 1" in events and "landing" in events


def test_the_folder_holds_what_the_issue_names(mission):
    out, s, _ = mission
    for name in ("mav1",):
        for f in ("groundtruth.tum", "estimate.tum", "hil.tlog", "gcs.tlog", "companion.tlog", "config.json", "run.rrd"):
            assert (out / name / f).is_file(), f"{name}/{f}"
    for f in ("map/map.sqlite", "map/heightmap.npy", "map/mesh.obj", "map/fig18_merged.png", "cao/poses.json",
              "summary.json", "report.html", "mission.rrd"):
        assert (out / f).is_file(), f
    assert json.loads((out / "summary.json").read_text())["vehicles"] == 1
    # the ground station's inbox is a EuRoC folder the offline tools read
    from companion.euroc import EurocReader
    r = EurocReader(out / "map" / "received" / "mav1")
    assert {"cam0", "cam1", "cam2"} <= set(r.cameras) and len(list(r.frames("cam1"))) >= 10


def test_frames_one_world_one_map(mission):
    """groundtruth.tum in the world frame, estimate.tum in the map's: one rigid alignment brings the
    estimate onto the truth; the map frame is the vehicle's first keyframe's (near its pad)."""
    from tools.recorder import read_tum
    out, s, _ = mission
    g = read_tum(out / "mav1" / "groundtruth.tum")
    assert np.allclose(g[0, 1:3], [0.0, 0.0], atol=0.05)
    R = np.asarray(s["map_to_world"]["R"])
    assert abs(np.linalg.det(R) - 1.0) < 1e-6 and abs(s["map_to_world"]["yaw_deg"]) < 5.0
    assert np.linalg.norm(s["map_to_world"]["t"]) < 3.0
    assert s["per_vehicle"]["mav1"]["global_pose_error_rms_m"] < 0.2


@pytest.mark.skipif(shutil.which("chromium") is None, reason="chromium is not installed (bash tools/go test installs it)")
def test_report_renders_in_headless_chromium_with_all_its_figures(mission, tmp_path):
    out, _, _ = mission
    page = out / "report.html"
    text = page.read_text()
    assert "src=\"http" not in text and text.count("data:image/png;base64,") >= 7
    dom = subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--dump-dom",
                          "--virtual-time-budget=5000", page.as_uri()], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-500:]
    assert dom.stdout.count("<img") >= 7 and "global pose error" in dom.stdout.lower()
    shot = tmp_path / "report.png"
    subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", f"--screenshot={shot}",
                    "--window-size=1100,2400", page.as_uri()], capture_output=True, timeout=120)
    assert shot.is_file() and shot.stat().st_size > 20_000
    # every image decoded: their natural sizes as the page reports them
    js = tmp_path / "sizes.html"
    js.write_text(text.replace("</body>", "<script>document.title = Array.from(document.images)"
                                          ".map(i => i.naturalWidth > 0).every(x => x) ? 'ALL-OK' : 'BROKEN';"
                                          "</script></body>"))
    dom = subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--dump-dom",
                          "--virtual-time-budget=5000", js.as_uri()], capture_output=True, text=True, timeout=120)
    assert "<title>ALL-OK</title>" in dom.stdout


def test_the_recording_is_a_valid_rerun_file(mission):
    out, _, _ = mission
    rerun = Path(shutil.which("rerun") or Path(__import__("sys").executable).parent / "rerun")
    r = subprocess.run([str(rerun), "rrd", "verify", str(out / "mission.rrd")], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr[-500:]


@pytest.mark.slow
def test_three_vehicles_with_a_fault_each(tmp_path):
    """The team over the short survey with the three faults of the issue at once: vehicle 1's
    ground link cut for 20 s in the exploration (it flies on its own estimate and rejoins),
    vehicle 2's rotor 3 cut (its FCU's redundancy or failsafe), vehicle 3's companion stopped
    (its FCU's failsafe lands it); CAO places the vehicles that remain."""
    from common.config import load_scenario
    p = tmp_path / "faults.toml"
    p.write_text('[[faults]]\nkind = "ground_link_cut"\nvehicle = 1\nt_s = 35.0\nduration_s = 20.0\n'
                 '[[faults]]\nkind = "rotor"\nvehicle = 2\nt_s = 45.0\nmotor = 3\n'
                 '[[faults]]\nkind = "companion_stop"\nvehicle = 3\nt_s = 50.0\n')
    o = MissionOptions(vehicles=3, survey="short", gcs_url=None, scenario=load_scenario(p), processes_per_vehicle=3)
    s = run_mission(tmp_path / "run", o)
    pv = s["per_vehicle"]
    ev1 = [e for _, e in pv["mav1"]["events"]]
    assert "ground link cut" in ev1 and "ground link back" in ev1
    rows = json.loads((tmp_path / "run" / "map" / "ground.json").read_text())["localisations_rows"]["mav1"]
    assert any(ok and t > 56.0 for t, ok, _, _ in rows)          # localised again after the cut
    assert not any(35.5 < t < 55.0 for t, _, _, _ in rows)         # nothing reached the ground in the cut
    assert pv["mav1"]["cao_pose_error_m"] < 0.3
    assert pv["mav3"]["landed"] and "companion stopped" in [e for _, e in pv["mav3"]["events"]]
    assert "mav3" not in json.loads((tmp_path / "run" / "cao" / "poses.json").read_text())["vehicle_names"]
    assert pv["mav2"]["landed"] is not None


def _same_files(a: Path, b: Path, names) -> list[str]:
    return [n for n in names if (a / n).read_bytes() != (b / n).read_bytes()]


@pytest.mark.slow
def test_the_same_seed_flies_the_same_mission_on_a_busy_machine(mission, tmp_path):
    """The module's mission again, on loopback, with two processes spinning on the cores beside
    it: the truth, the estimates, the map's keyframes and the CAO result are the same to the byte
    (the mission decides in simulation time only; the test's own mission ran in namespaces, with a
    GCS listening: neither touches a decision)."""
    import sys
    from conftest import free_port
    first, s1, _ = mission
    o = MissionOptions(vehicles=1, survey="pads", gcs_url=f"udpout:127.0.0.1:{free_port()}", map_time_s=10.0,
                       hold_s=4.0, build_every_s=30.0)
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        s2 = run_mission(tmp_path / "run", o)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    second = tmp_path / "run"
    assert s2["wall_time_s"] > 0 and s2["failures"] == {}
    files = ["mav1/groundtruth.tum", "mav1/estimate.tum", "mav1/estimate_local.tum", "map/keyframes/mav1.tum"]
    assert _same_files(first, second, files) == []
    c1, c2 = (json.loads((d / "cao" / "poses.json").read_text()) for d in (first, second))
    c1.pop("seconds"), c2.pop("seconds")                            # the solver's wall time
    assert c1 == c2
    g1, g2 = (json.loads((d / "map" / "ground.json").read_text()) for d in (first, second))
    assert g1["localisations_rows"] == g2["localisations_rows"]
    assert s1["per_vehicle"]["mav1"]["cao_pose_error_m"] == s2["per_vehicle"]["mav1"]["cao_pose_error_m"]


def test_a_killed_companion_process_is_landed_by_its_fcu(tmp_path):
    """The companion_stop fault in three processes: the companion's process is killed (SIGKILL)
    in flight; its FCU reports it gone once and flies on alone, its vision failsafe lands the
    vehicle, and the run folder says what happened (the faster cousin of the slow faults test)."""
    from common.config import load_scenario
    p = tmp_path / "kill.toml"
    p.write_text('[[faults]]\nkind = "companion_stop"\nvehicle = 1\nt_s = 10.0\n')
    o = MissionOptions(vehicles=1, survey="pads", gcs_url=None, ground=False, scenario=load_scenario(p),
                       processes_per_vehicle=3, duration_s=60.0)
    out = tmp_path / "run"
    with namespaces() as ns:               # (where it can) the bridge on another host than the FCU
        if ns is not None:
            s = run_mission(out, o, prefix=ns["prefix"], hosts=ns["hosts"])
            assert f"bridge on tcp:{ns['ground_ip']}:" in (out / "logs" / "vehicle1bridge.log").read_text()
        else:
            s = run_mission(out, o)
    v = json.loads((out / "mav1" / "vehicle.json").read_text())
    assert v["landed"] and v["sim_time_s"] < 60.0, v.get("sim_time_s")    # landed and disarmed by its failsafe
    assert "companion stopped" in [e for _, e in v["events"]]
    sim = json.loads((out / "mav1" / "sim.json").read_text())
    assert sim["companion_lost"] and {g["state"] for g in sim["companion_links"].values()} == {"gone"}
    fcu_log = (out / "logs" / "vehicle1fcu.log").read_text()
    assert fcu_log.count("gone at t = 10.0") == 2, fcu_log[-2000:]     # once per link, at the kill
    comp_log = (out / "logs" / "vehicle1companion.log").read_text()
    assert "companion killed at t = 10.0" in comp_log
    truth = np.loadtxt(out / "mav1" / "groundtruth_local.tum")
    assert (-truth[:, 3]).max() > 2.0 and -truth[-1, 3] < 0.3              # it had flown, it is down
    assert s["failures"] == {}
