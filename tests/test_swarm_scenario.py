"""Multi-module scenario files: shipped ones load; bad input is refused naming file and
key (exit 2, one line from `tpods run`)."""

from __future__ import annotations

import pytest

from tpods_vision import cli
from tpods_vision.closedloop.scenario import load_scenario, shipped_scenario
from tpods_vision.config import ConfigError
from tpods_vision.swarm.scenario import TABLE, convoy_scenario, load_swarm

SHIPPED = ("formation-4", "relay-3", "assemble-3", "handoff")

BASE = """format = "swarm"
name = "t"
duration_s = 1.0

[[modules]]
name = "A"
role = "passive"
state = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]

[[modules]]
name = "B"
role = "active"
state = [0.4, 0.0, 180.0, 0.0, 0.0, 0.0]
goal = {{ relative_to = "{b_rel}", via = "{b_via}", pose = [0.3, 0.0, 180.0] }}

[[modules]]
name = "C"
role = "active"
state = [{c_x}, {c_y}, 0.0, 0.0, 0.0, 0.0]
goal = {{ relative_to = "{c_rel}", via = "{c_via}", pose = [0.0, 0.3, -90.0] }}
"""


def write(tmp_path, **kw):
    args = {"b_rel": "A", "b_via": "", "c_rel": "A", "c_via": "", "c_x": 0.0, "c_y": 0.4} | kw
    p = tmp_path / "s.toml"
    p.write_text(BASE.format(**args))
    return p


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_swarm_scenarios_load(name):
    sc = load_swarm(shipped_scenario(name))
    assert sc.name == name and len(sc.modules) >= 2


def test_shipped_details():
    f = load_swarm(shipped_scenario("formation-4"))
    assert f.formation and [m.role for m in f.modules].count("active") == 4
    r = load_swarm(shipped_scenario("relay-3"))
    a = r.modules[r.index("A")]
    assert a.sees == ("B",) and a.goal.relative_to == "C" and a.goal.via == "B"
    h = load_swarm(shipped_scenario("handoff"))
    assert h.modules[0].observes and not h.modules[1].observes


def test_valid_base(tmp_path):
    sc = load_swarm(write(tmp_path))
    assert sc.names == ["A", "B", "C"]


@pytest.mark.parametrize("kw,key", [
    ({"c_x": 0.4, "c_y": 0.05}, "modules[2].state"),             # overlapping B
    ({"b_rel": "Z"}, "modules[1].goal.relative_to"),            # no such module
    ({"b_rel": "B"}, "modules[1].goal.relative_to"),            # itself
    ({"b_via": "C", "c_via": "B"}, "modules[1].goal.via"),      # a loop B -> C -> B
    ({"b_via": "Q"}, "modules[1].goal.via"),                    # via no such module
    ({"b_via": "A"}, "modules[1].goal.via"),                    # via = relative_to
    ({"b_rel": TABLE, "b_via": "C"}, "modules[1].goal.via"),
])
def test_bad_input_names_file_and_key(tmp_path, kw, key):
    p = write(tmp_path, **kw)
    with pytest.raises(ConfigError) as e:
        load_swarm(p)
    assert e.value.key == key and str(p) in str(e.value)


def test_loop_message_names_the_chain(tmp_path):
    with pytest.raises(ConfigError, match="B -> C -> B"):
        load_swarm(write(tmp_path, b_via="C", c_via="B"))


def test_goals_inside_keepout_refused(tmp_path):
    # B's goal at (0.3, 0) in A, C's at (0.0, 0.3) in A: 0.42 m apart; move C's goal on B's
    p = tmp_path / "s.toml"
    p.write_text(BASE.format(b_rel="A", b_via="", c_rel="A", c_via="", c_x=0.0, c_y=0.4)
                 .replace("pose = [0.0, 0.3, -90.0]", "pose = [0.3, 0.1, -90.0]"))
    with pytest.raises(ConfigError) as e:
        load_swarm(p)
    assert e.value.key == "modules[2].goal.pose"


def test_nonfinite_and_unknown_keys(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(BASE.format(b_rel="A", b_via="", c_rel="A", c_via="", c_x="nan", c_y=0.4))
    with pytest.raises(ConfigError) as e:
        load_swarm(p)
    assert "modules[2].state" in e.value.key
    p.write_text(BASE.format(b_rel="A", b_via="", c_rel="A", c_via="", c_x=0.0, c_y=0.4)
                 + "\n[link]\nloss = 1.0\n")
    with pytest.raises(ConfigError) as e:
        load_swarm(p)
    assert e.value.key == "link.loss"


def test_two_module_loader_refuses_swarm_file():
    with pytest.raises(ConfigError) as e:
        load_scenario(shipped_scenario("formation-4"))
    assert e.value.key == "format"


@pytest.mark.parametrize("kw,key", [
    ({"c_x": 0.4, "c_y": 0.05}, "modules[2].state"),
    ({"b_rel": "Z"}, "modules[1].goal.relative_to"),
    ({"b_via": "C", "c_via": "B"}, "modules[1].goal.via"),
])
def test_tpods_run_refuses_bad_input_exit2(tmp_path, capsys, kw, key):
    p = write(tmp_path, **kw)
    code = cli.main(["run", "--scenario", str(p), "--out", str(tmp_path / "out")])
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1, err
    assert str(p) in err[0] and key in err[0]
    assert not (tmp_path / "out").exists()


def test_convoy_scenario_sizes():
    for n in (2, 4, 8, 16):
        sc = convoy_scenario(n)
        assert len(sc.modules) == n
        assert sum(m.role == "active" for m in sc.modules) == n - (n + 3) // 4
