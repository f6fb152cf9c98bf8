import pytest

from railrec.errors import StationError
from railrec.station import Station, load_station

GOOD = '''
name = "site-a"
sleeper_pitch_m = 0.6
[[sensor]]
id = "s64l"
kind = "load_cell"
position_m = 37.8
rail = "left"
unit = "kN"
[[sensor]]
id = "g1"
kind = "strain_gauge"
position_m = 38.1
rail = "right"
unit = "ustrain"
[[sensor]]
id = "f1"
kind = "fbg"
position_m = 38.4
rail = "right"
unit = "pm"
fbg_wavelength_nm = 1551.0
'''


def write(tmp_path, text):
    p = tmp_path / "station.toml"
    p.write_text(text)
    return p


def test_load_good_station(tmp_path):
    st = load_station(write(tmp_path, GOOD))
    assert st.name == "site-a"
    assert [s.id for s in st.sensors] == ["s64l", "g1", "f1"]
    assert st.sensors[0].to_si == 1e3 and st.sensors[0].si_unit == "N"
    assert st.sensors[1].to_si == 1e-6 and st.sensors[1].si_unit == "strain"
    assert st.sensors[2].to_si == 1e-12 and st.sensors[2].si_unit == "m"
    assert st.sensors[2].fbg_wavelength_nm == 1551.0
    assert st.sensors[2].fbg_strain_optic == 0.22


def test_toml_and_dict_round_trip(tmp_path):
    st = load_station(write(tmp_path, GOOD))
    again = load_station(write(tmp_path, st.to_toml()))
    assert again == st
    assert Station.from_dict(st.to_dict()) == st


@pytest.mark.parametrize("text, match", [
    (GOOD.replace('name = "site-a"', 'name = "site-a"\ncolour = "red"'), r"unknown key 'colour' \(expected one of name, sensor,"),
    (GOOD.replace('unit = "kN"', 'unit = "kN"\nweight = 3'), r"sensor 's64l'.*unknown key 'weight'|sensor #1: unknown key 'weight'"),
    (GOOD.replace('id = "g1"', 'id = "s64l"'), r"duplicate sensor id 's64l'"),
    (GOOD.replace('kind = "load_cell"', 'kind = "laser"'), r"key 'kind': 'laser' is not valid \(expected one of load_cell, strain_gauge, fbg\)"),
    (GOOD.replace('rail = "left"', 'rail = "middle"'), r"key 'rail': 'middle' is not valid \(expected one of left, right\)"),
    (GOOD.replace('unit = "kN"', 'unit = "lbf"'), r"key 'unit': 'lbf' is not a unit of kind 'load_cell' \(expected one of N, kN\)"),
    (GOOD.replace('position_m = 37.8\n', ''), r"missing required key 'position_m'"),
    (GOOD.replace('name = "site-a"', ''), r"missing required key 'name'"),
    (GOOD.replace('position_m = 37.8', 'position_m = "far"'), r"sensor 's64l': key 'position_m': 'far' is not a number \(expected a finite number\)"),
    ('name = "x"\n[[sensor]\n', r"invalid TOML"),
    ('name = "x"\n', r"missing required key 'sensor'"),
    (GOOD.replace('fbg_wavelength_nm = 1551.0', 'fbg_wavelength_nm = -3.0'), r"key 'fbg_wavelength_nm': -3.0 is out of range \(expected a number in \(0, inf\)\)"),
    (GOOD.replace('fbg_wavelength_nm = 1551.0', 'fbg_strain_optic = 1.5'), r"key 'fbg_strain_optic': 1.5 is out of range \(expected a number in \(-1, 1\)\)"),
])
def test_bad_station(tmp_path, text, match):
    p = write(tmp_path, text)
    with pytest.raises(StationError, match=match) as info:
        load_station(p)
    msg = str(info.value)
    assert str(p) in msg and "\n" not in msg


def test_missing_station_file(tmp_path):
    with pytest.raises(StationError, match="not found"):
        load_station(tmp_path / "nope.toml")
