"""Issue 21: every parser of outside bytes, fuzzed. tools/fuzzing.py makes the inputs (valid ones
mutated, garbage, edge values) and checks the properties; hypothesis drives every random choice
(`st.randoms`; the vehicle link, at its volume, a Random that hypothesis seeds), derandomised and
without an example database, so a run is the same every time and a failure shrinks to a small input.
`python -m tools.bench.fuzz` runs the same checks for longer, the vehicle link for a million frames.
Below them, one example per bug the fuzzing found."""
from __future__ import annotations

import io
import json
import math
import zipfile
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tools import fuzzing

pytestmark = pytest.mark.timeout(300)

RNG = st.randoms(use_true_random=False)


def fuzz(examples: int):
    return settings(max_examples=examples, derandomize=True, database=None, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.large_base_example, HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


# --------------------------------------------------------------------------------------- streams

@pytest.mark.parametrize("signing", [False, True], ids=["unsigned", "signed"])
@fuzz(200)
@given(rng=RNG)
def test_mavlink_stream(rng, signing):
    fuzzing.check_mavlink(rng, rng.randint(1, 60), signing=signing)


@fuzz(200)
@given(rng=RNG)
def test_frame_link_stream(rng):
    fuzzing.check_framelink(rng, rng.randint(1, 40))


@fuzz(200)
@given(rng=RNG)
def test_ground_link_stream(rng):
    fuzzing.check_groundlink(rng, rng.randint(1, 30))


# --------------------------------------------------------------------------------------- payloads and files

@fuzz(500)
@given(rng=RNG)
def test_ground_link_payloads(rng):
    fuzzing.check_ground_payloads(rng, 1)


@fuzz(500)
@given(rng=RNG)
def test_scenario_toml(rng, folder):
    fuzzing.check_scenarios(rng, 1, folder)


@fuzz(100)
@given(rng=RNG)
def test_euroc_folder(rng, folder):
    fuzzing.check_euroc(rng, 1, folder)


@fuzz(400)
@given(rng=RNG)
def test_parameter_files(rng, folder):
    fuzzing.check_params(rng, 2, folder)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")        # numpy on waypoints 1e305 m away, before they are refused
@fuzz(500)
@given(rng=RNG)
def test_mission_files(rng, folder):
    fuzzing.check_missions(rng, 1, folder)


# --------------------------------------------------------------------------------------- the vehicle link

@pytest.mark.parametrize("signing", [False, True], ids=["unsigned", "signed"])
@fuzz(40)
@given(rng=st.randoms(use_true_random=True), hostile=st.booleans())
def test_vehicle_link(rng, hostile, signing, tmp_path_factory):
    """40 streams of 1,000 frames a mode (a Random seeded by hypothesis each: at this volume
    hypothesis' own draws would cost 10x), about half of them hostile (every frame damaged)."""
    fuzzing.check_vehicle_link(rng, 1000, signing=signing, state_root=tmp_path_factory.mktemp("v"), hostile=hostile)


def test_vehicle_link_takes_exactly_the_good_commands(tmp_path):
    """Among garbage, damaged and misaddressed frames, one good PARAM_SET and one MISSION_CLEAR_ALL:
    that parameter changes and the mission is cleared; the vehicle stays disarmed (its arm command
    went to vehicle 2)."""
    from pymavlink.dialects.v20 import development as mavlink
    fcu, _, gcs = fuzzing.make_vehicle(None)
    mav = fuzzing.mav_peer(None)
    good = [fuzzing.pack(mav, mav.param_set_encode(1, 1, b"MPC_XY_VEL_MAX", 7.5, mavlink.MAV_PARAM_TYPE_REAL32)),
            fuzzing.pack(mav, mav.mission_clear_all_encode(1, 1, 0))]
    arm = fuzzing.pack(mav, mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196,
                                                    0, 0, 0, 0, 0))
    bad = [b"\xfd\x40\x00garbage", arm[:-1] + bytes([arm[-1] ^ 1]), arm[:20],
           fuzzing.pack(mav, mav.command_long_encode(2, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196,
                                                     0, 0, 0, 0, 0))]
    gcs.write(bad[0] + good[0] + bad[1] + bad[2] + good[1] + bad[3] + bytes(300))
    fcu.spin()
    assert fcu.params.get("MPC_XY_VEL_MAX") == pytest.approx(7.5)
    assert fcu.mission_store.count(mavlink.MAV_MISSION_TYPE_MISSION) == 0 and not fcu.commander.armed


# --------------------------------------------------------------------------------------- what the fuzzing found
# One example per bug, each fixed in its module; before the fix each raised what is named here.

def _endpoint(signing: bool):
    from common.links import memory_pair
    from common.mavlink_io import MavEndpoint
    from common.signing import SigningConfig
    a, b = memory_pair("regression")
    ep = MavEndpoint(b, sysid=1, compid=1)
    if signing:
        ep.enable_signing(SigningConfig(fuzzing.KEY, link_id=1), unix_time_s=lambda: fuzzing.T0_UNIX_S)
    return a, ep


@pytest.mark.parametrize("signing", [False, True], ids=["unsigned", "signed"])
def test_a_signed_frame_cut_in_its_signature_does_not_take_the_next_frame(signing):
    """mavlink_io: the CRC does not cover the signature block, so a signed frame cut short inside it
    borrows the next frame's first bytes. With signing off it was delivered and the next frame lost;
    with signing on the next frame was lost whenever the byte after the borrowed ones was a magic byte,
    or (verified!) when the bytes lost were the very ones the next frame begins with."""
    mav = fuzzing.mav_peer(fuzzing.KEY)
    nxt = fuzzing.pack(mav, mav.timesync_encode(0, 77))
    first = fuzzing.pack(mav, mav.heartbeat_encode(6, 8, 0, 0, 4))
    a, ep = _endpoint(signing)
    a.write(first[:-5] + nxt)
    assert [m.get_type() for m in ep.receive()] == ["HEARTBEAT", "TIMESYNC"]
    for _ in range(5000):                                 # a frame whose signature ends in 0xFD: 1 in 256
        first = fuzzing.pack(mav, mav.heartbeat_encode(6, 8, 0, 0, 4))
        if first[-1] == 0xFD:
            break
    nxt = fuzzing.pack(mav, mav.timesync_encode(0, 78))
    a, ep = _endpoint(signing)
    a.write(first[:-1] + nxt)                             # first[:-1] + nxt[:1] is first itself
    got = ep.receive()
    assert [m.get_type() for m in got] == ["HEARTBEAT", "TIMESYNC"] and got[0].get_msgbuf() == first


@pytest.mark.parametrize("signing", [False, True], ids=["unsigned", "signed"])
def test_bytes_skipped_after_a_signature_block_are_counted(signing):
    """mavlink_io: when a start inside a signed frame's signature block was given up for a whole
    frame further on, the bytes between that frame and the signed one went uncounted."""
    mav = fuzzing.mav_peer(fuzzing.KEY)
    first = bytearray(fuzzing.pack(mav, mav.heartbeat_encode(6, 8, 0, 0, 4)))
    first[-10:-7] = b"\xfd\xff\x00"                     # a magic in the block: a frame of 267 bytes, not there
    nxt = fuzzing.pack(mav, mav.timesync_encode(0, 79))
    a, ep = _endpoint(signing)
    a.write(bytes(first) + b"junk" + nxt)
    assert [m.get_type() for m in ep.receive()] == ["HEARTBEAT", "TIMESYNC"]
    assert ep.rx_garbage_bytes == 4


@pytest.mark.parametrize("payload, says", [
    (json.dumps({"vehicle": "mav1", "sysid": math.inf, "camera": fuzzing.hello_camera()}).encode(), "OverflowError"),
    (b"[" * 100_000, "RecursionError"),
    (json.dumps({"vehicle": "../../x", "sysid": 1, "camera": fuzzing.hello_camera()}).encode(), "vehicle name"),
    (json.dumps({"vehicle": "mav1", "sysid": 1, "camera": dict(fuzzing.hello_camera(), width="7")}).encode(), "width"),
    (json.dumps({"vehicle": "mav1", "sysid": 1, "camera": dict(fuzzing.hello_camera(), distortion=[0.1])}).encode(),
     "distortion"),
    (json.dumps({"vehicle": "mav1", "sysid": 1, "camera": dict(fuzzing.hello_camera(), name="/a")}).encode(), "name"),
])
def test_hello_refuses_what_the_ground_station_could_not_use(payload, says):
    """groundstation/link.py: a HELLO whose sysid is infinite, that nests deeper than the decoder
    recurses, whose vehicle name is a path (the ground station makes a folder of it) or whose camera
    fields are not numbers (the localiser's thread died on the first keyframe) is refused."""
    from groundstation.link import Hello, LinkError
    with pytest.raises(LinkError, match=says) as e:
        Hello.from_bytes(payload)
    assert "\n" not in str(e.value)


def test_image_and_plan_refuse_what_no_number_holds():
    """groundstation/link.py: an IMAGE whose PNG claims 2^30 px (cv2 allocated it, or raised cv2.error)
    and PLANs with an infinite id or a NaN yaw are refused."""
    from groundstation.link import ImageFrame, LinkError, Plan
    png = fuzzing.png_file(1 << 15, 1 << 15, zlib.compress(bytes(100)))
    with pytest.raises(LinkError, match="more than"):
        ImageFrame.from_bytes(ImageFrame("cam1", 1, png).to_bytes())
    good = json.loads(Plan(1, "cao", 0, np.zeros((1, 3)), 0.0, 1.0).to_bytes())
    for bad in (dict(good, id=1e400), dict(good, yaw_rad=math.nan), dict(good, due_ns=math.inf)):
        with pytest.raises(LinkError, match="PLAN"):
            Plan.from_bytes(json.dumps(bad).encode())


def test_a_keyframe_record_is_refused_before_it_inflates():
    """companion/keyframes.py: a record of a few kB whose member inflates to 64 MiB, or whose array
    header claims 2^40 elements, was unpacked (allocated) before its fields were checked."""
    import tracemalloc
    from companion.keyframes import KeyframeError, KeyframeRecord
    rec = fuzzing.keyframe_record()
    bomb = fuzzing.inflating_record(1 << 26)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("px.npy", fuzzing.npy_header(np.dtype(np.float32), (1 << 40, 2)) + rec.px.tobytes())
    for data in (bomb, buf.getvalue()):
        tracemalloc.start()
        with pytest.raises(KeyframeError, match="more than|shape"):
            KeyframeRecord.from_bytes(data)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert peak < 1 << 20
    arrays = dict(np.load(io.BytesIO(rec.to_bytes())))
    arrays["id"] = np.array(np.inf)
    out = io.BytesIO()
    np.savez(out, **arrays)
    with pytest.raises(KeyframeError, match="infinity"):                      # was OverflowError
        KeyframeRecord.from_bytes(out.getvalue())


@pytest.mark.parametrize("text", [
    b"seed = 1\nname = \"\xff\"", b"a = " + b"[" * 5000 + b"]" * 5000, b"duration_s = 'long'",
    b"duration_s = 1979-05-27", b"duration_s = nan", b'"a\\nb" = 1', b'[[plan]]\nt_s = 1\ncommand = "a\\nb"',
])
def test_scenario_errors_are_scenario_errors_in_one_line(tmp_path, text):
    """common/config.py: not UTF-8 (UnicodeDecodeError), nested too deeply (RecursionError), a
    duration of the wrong type (TypeError in validate; NaN passed), a key or command with a newline
    (a message of two lines)."""
    from common.config import ScenarioError, load_scenario
    p = tmp_path / "s.toml"
    p.write_bytes(text)
    with pytest.raises(ScenarioError) as e:
        load_scenario(p)
    assert "\n" not in str(e.value)


def test_euroc_folder_errors_are_euroc_errors(tmp_path):
    """companion/euroc.py: a PNG claiming 512 Mpx (PIL's DecompressionBombError), a data.csv that is
    not UTF-8 (UnicodeDecodeError), a timestamp of 5000 digits (ValueError) or beyond int64
    (OverflowError), a name too long for the file system (OSError), a YAML nested too deeply
    (RecursionError) or an integer no float holds (OverflowError)."""
    from companion.euroc import EurocError, EurocReader
    root = fuzzing.euroc_template(tmp_path)
    mav0 = root / "mav0"
    cam_csv = mav0 / "cam0" / "data.csv"
    first = sorted((mav0 / "cam0" / "data").iterdir())[0]
    first.write_bytes(fuzzing.png_file(1 << 15, 1 << 14, b""))
    with pytest.raises(EurocError, match="image"):
        EurocReader.load(first)
    csv = cam_csv.read_bytes()
    for bad in (csv + b"\xff\xfe\n", csv + b"1" * 5000 + b",x.png\n", csv + b"1," + b"x" * 300 + b".png\n"):
        cam_csv.write_bytes(bad)
        with pytest.raises(EurocError):
            list(EurocReader(root).frames("cam0"))
    cam_csv.write_bytes(csv)
    imu = mav0 / "imu0" / "data.csv"
    imu.write_bytes(imu.read_bytes() + b"9999999999999999999,0,0,0,0,0,0\n")
    with pytest.raises(EurocError, match="int64"):
        EurocReader(root).imu_arrays()
    yaml_path = mav0 / "cam0" / "sensor.yaml"
    text = yaml_path.read_text()
    for value in ("[" * 2000 + "]" * 2000, "1" + "0" * 400):
        yaml_path.write_text(text.replace("rate_hz: 20", f"rate_hz: {value}"))
        with pytest.raises(EurocError):
            EurocReader(root)


def test_the_parameter_store_reads_any_file(tmp_path):
    """autopilot/params.py: reading never raises, yet a REAL32 of 10^400 (OverflowError), 5000 digits
    (ValueError) or a deep array (RecursionError) did."""
    from autopilot.params import DEFINITIONS, ParamStore
    p = tmp_path / "params.json"
    for text in ('{"MPC_XY_VEL_MAX": 1' + "0" * 400 + "}", '{"MPC_XY_VEL_MAX": 1' + "0" * 5000 + "}",
                 "[" * 100_000):
        p.write_text(text)
        assert ParamStore(DEFINITIONS, p).get("MPC_XY_VEL_MAX") == ParamStore(DEFINITIONS).get("MPC_XY_VEL_MAX")


@pytest.mark.parametrize("suffix, text", [
    (".plan", b'{"mission": {"items": "\xff"}}'), (".plan", b"[" * 100_000), (".plan", b'{"mission": {"items": 5}}'),
    (".plan", json.dumps({"mission": {"items": [{"type": "SimpleItem", "command": 16, "frame": 3,
                                                 "params": [10**400, 0, 0, 0, 47.4, 8.5, 3]}]}}).encode()),
    (".plan", json.dumps({"mission": {"items": [{"type": "SimpleItem", "command": 16, "frame": 3, "autoContinue": "x",
                                                 "params": [0, 0, 0, 0, 47.4, 8.5, 3]}]}}).encode()),
    (".waypoints", b"QGC WPL 110\n1\t0\t3\t16\t0\t0\t0\t0\t47.4\t8.5\t3\tinf\n"),
    (".waypoints", b"QGC WPL 110\n1\t0\t3\t16\t0\t0\t0\t0\t1e305\t8.5\t3\t1\n"),
    (".csv", b"0,0,-2\n\xff,1,-2\n"), (".csv", b"0,0,-2\n1e305,1,-2.5\n"),
])
@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_mission_files_fail_with_trajectory_errors(tmp_path, suffix, text):
    """companion/trajectory.py: not UTF-8 (UnicodeDecodeError), nested too deeply (RecursionError),
    items not a list (TypeError), numbers no float or int holds (OverflowError), autoContinue not a
    number (ValueError); a waypoint 1e305 m away loaded, and its trajectory raised LinAlgError."""
    from companion.trajectory import TrajectoryError, Waypoints, load_reference
    p = tmp_path / f"m{suffix}"
    p.write_bytes(text)
    with pytest.raises(TrajectoryError):
        ref = load_reference(str(p))
        assert isinstance(ref, Waypoints)
        ref.trajectory((0.0, 0.0, -2.0))
