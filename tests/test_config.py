"""Scenario files: unknown keys, wrong types and bad values are one-line errors."""
import pytest

from common.config import ScenarioError, load_scenario


def write(tmp_path, text):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


def test_defaults_are_the_hover_flight():
    sc = load_scenario(None)
    assert sc.vehicles == 1 and sc.hil_rate_hz == 1000
    assert [s.command for s in sc.plan] == ["arm", "takeoff", "land"]


def test_a_full_file_loads(tmp_path):
    sc = load_scenario(write(tmp_path, """
seed = 5
vehicles = 2
hil_rate_hz = 250
[origin]
lat_deg = 47.0
lon_deg = 8.0
alt_amsl_m = 400.0
[sensors]
gps = true
[[plan]]
t_s = 2.0
command = "arm"
"""))
    assert sc.seed == 5 and sc.vehicles == 2 and sc.origin.alt_amsl_m == 400.0 and sc.sensors.gps
    assert len(sc.plan) == 1 and sc.name == "s"


@pytest.mark.parametrize("text, message", [
    ("sede = 3", "unknown key 'sede'"),
    ("[origin]\nlatitude = 3", "unknown key 'latitude'"),
    ("vehicles = 'two'", "vehicles = 'two' must be of type int"),
    ("hil_rate_hz = 300", "must divide physics_rate_hz"),
    ("[[plan]]\nt_s = 1\ncommand = 'flip'", "unknown command 'flip'"),
    ("vehicles = 0", "must be 1..32"),
    ("seed = [", "s.toml"),
    ("seed = -3", "seed = -3: must be an integer >= 0"),
])
def test_bad_files_name_what_is_wrong(tmp_path, text, message):
    with pytest.raises(ScenarioError, match=message.replace("(", r"\(").replace("[", r"\[")) as e:
        load_scenario(write(tmp_path, text))
    assert "\n" not in str(e.value)


def test_missing_file(tmp_path):
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario(tmp_path / "nope.toml")


def test_mission_faults_are_checked(tmp_path):
    p = tmp_path / "faults.toml"
    p.write_text('[[faults]]\nkind = "ground_link_cut"\nvehicle = 2\nt_s = 30.0\nduration_s = 20.0\n'
                 '[[faults]]\nkind = "rotor"\nvehicle = 1\nt_s = 40.0\nmotor = 3\n')
    sc = load_scenario(p)
    assert [(f.kind, f.vehicle) for f in sc.faults] == [("ground_link_cut", 2), ("rotor", 1)]
    assert sc.to_dict()["faults"][1]["motor"] == 3
    for bad, says in (('kind = "meteor"\nvehicle = 1\nt_s = 1.0', "unknown kind 'meteor'"),
                      ('kind = "rotor"\nvehicle = 0\nt_s = 1.0', "vehicle 0"),
                      ('kind = "rotor"\nvehicle = 1\nt_s = 1.0\nmotor = 0', "motor 0"),
                      ('kind = "rotor"\nvehicle = 1\nt_s = 1.0\ncolour = 2', "unknown key 'colour'")):
        p.write_text("[[faults]]\n" + bad + "\n")
        with pytest.raises(ScenarioError, match=says):
            load_scenario(p)
