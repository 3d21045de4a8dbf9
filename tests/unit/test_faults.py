"""Fault steps from a scenario file and from the command line; bad ones are named."""

from __future__ import annotations

import math

import pytest

from rtctl.config import ConfigError
from rtctl.sim.faults import load_scenario, parse_step


def test_scenario_file_is_read_in_time_order(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("""
[[step]]
at_s = 2.0
fault = "drive_fault"
code = 0x2310

[[step]]
at_s = 0.5
fault = "drop"
node = "encoder"
count = 3
""")
    steps = load_scenario(path)
    assert [(s.at_s, s.fault) for s in steps] == [(0.5, "drop"), (2.0, "drive_fault")]
    assert steps[0].params == {"node": "encoder", "count": 3}
    assert steps[1].params == {"code": 0x2310, "duration_s": 0.0}


def test_command_line_step():
    s = parse_step("delay@1.5:node=drive,delay_ms=2,duration_s=0.5")
    assert (s.at_s, s.fault, s.params) == (1.5, "delay",
                                           {"node": "drive", "delay_ms": 2.0, "duration_s": 0.5})
    assert parse_step("drive_fault@0:code=0x5530").params["code"] == 0x5530


def test_a_typed_step_without_a_time_is_due_now():
    s = parse_step("drop:node=drive,count=2", where="stdin line 1", now=True)
    assert (s.at_s, s.fault, s.params) == (0.0, "drop", {"node": "drive", "count": 2})
    assert math.isnan(parse_step("catch", now=True).params["theta_rad"])  # x0's angle
    assert parse_step("catch:theta_rad=0.3", now=True).params == {"theta_rad": 0.3}
    with pytest.raises(ConfigError, match="stdin line 3: unknown fault 'jmp'"):
        parse_step("jmp:counts=4", where="stdin line 3", now=True)


@pytest.mark.parametrize(("text", "words"), [
    ("explode@1", "unknown fault 'explode'"),
    ("drop", "expected FAULT@AT_S"),
    ("drop@-1", "at_s must be a time >= 0 s"),
    ("drop@1:node=motor", "node must be one of"),
    ("drop@1:count=many", "drop.count must be int"),
    ("jump@1", "jump needs counts"),
    ("drop@1:speed=3", "drop takes ['count', 'node'], not ['speed']"),
    ("parameter@1:name=gravity,value=1", "parameter name must be one of"),
    ("drop@1:count", "is not name=value"),
    ("derate@1", "derate needs torque_Nm"),
    ("derate@1:torque_Nm=-0.1", "derate torque_Nm must be a torque >= 0 N"),
    ("derate@1:torque_Nm=inf", "derate torque_Nm must be a torque >= 0 N"),
])
def test_bad_step_is_named(text, words):
    with pytest.raises(ConfigError, match=words.replace("[", r"\[").replace("]", r"\]")):
        parse_step(text)


def test_bad_scenario_file_is_named(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("[[step]]\nat_s = 1\nfault = 'drop'\ncount = 'x'\n")
    with pytest.raises(ConfigError, match=r"bad.toml step 1: drop.count must be int"):
        load_scenario(path)
    path.write_text("[steps]\n")
    with pytest.raises(ConfigError, match="only \\[\\[step\\]\\] tables"):
        load_scenario(path)
    with pytest.raises(ConfigError, match="scenario: cannot read"):
        load_scenario(tmp_path / "missing.toml")
