"""The model file's joint ranges: read in its angle unit and limit mode, then the optimised
trajectory checked against them (reported and warned about, not a constraint of the search)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from flexjax import experiments, robot
from flexjax.io.config import load_config

ARM = """<mujoco>
  {compiler}
  <worldbody>
    <body name="a"><joint name="j1" type="hinge" axis="0 0 1" {r1}/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" mass="1"/>
      <body name="b" pos="0.3 0 0"><joint name="j2" type="hinge" axis="0 1 0" {r2}/>
        <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" mass="1"/>
        <body name="c" pos="0.3 0 0"><joint name="j3" type="hinge" axis="0 1 0" {r3}/>
          <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" mass="1"/>
          <body name="d" pos="0.3 0 0"><joint name="j4" type="hinge" axis="0 1 0" {r4}/>
            <geom type="capsule" fromto="0 0 0 0.2 0 0" size="0.03" mass="0.5"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""


def _load(tmp_path, compiler="", **ranges):
    path = tmp_path / "arm.xml"
    path.write_text(ARM.format(compiler=compiler, **{k: ranges.get(k, "") for k in
                                                      ("r1", "r2", "r3", "r4")}))
    return robot.load_robot(str(path), stiffness=[1e4, 1e4, 5e3, 5e3])


def test_ranges_follow_the_files_unit_and_limit_mode(tmp_path):
    """Degrees by default; a range alone limits (autolimits), limited="false" does not, no
    range is no limit; <compiler angle="radian"> reads radians."""
    arm = _load(tmp_path, r1='range="-90 90"', r2='limited="false" range="-10 10"',
                r4='limited="true" range="-45 30"')
    h = math.pi / 2
    np.testing.assert_allclose(arm.joint_range[[0, 3]],
                               [[-h, h], [-math.pi / 4, math.pi / 6]], rtol=1e-12)
    assert np.all(np.isinf(arm.joint_range[1:3]))
    rad = _load(tmp_path, compiler='<compiler angle="radian"/>', r3='range="-1 0.5"')
    np.testing.assert_allclose(rad.joint_range[2], [-1.0, 0.5], rtol=1e-12)
    lbr4 = robot.load_robot("lbr4")
    np.testing.assert_allclose(np.degrees(lbr4.joint_range),
                               [[-170, 170], [-120, 120], [-170, 170], [-120, 120]], atol=1e-3)


def test_report_gives_the_worst_joints_margin():
    """fast_a's initial trajectory (joint 1 from -48.2 to -40.7 deg) against a range that
    starts 1 deg above its start: the start itself is the worst point, 1 deg outside."""
    setup = experiments.make_setup(load_config("fast_a"))
    opt = experiments.make_optimisation(setup)
    zero = np.zeros((opt.problem.n_waypoints, opt.problem.n_joints))
    rng = setup.robot.joint_range.copy()
    rng[0, 0] = math.radians(-48.2 + 1.0)
    narrow = experiments.dataclasses.replace(setup.robot, joint_range=rng)
    rep = experiments.joint_range_report(narrow, opt.problem, zero)
    assert rep["joint"] == "joint1" and not rep["satisfied"]
    assert rep["worst_margin_deg"] == pytest.approx(-1.0, abs=1e-9)
    ok = experiments.joint_range_report(setup.robot, opt.problem, zero)
    assert ok["satisfied"] and ok["worst_margin_deg"] > 40  # joint 4's 66.9 deg of 120
    free = experiments.dataclasses.replace(setup.robot,
                                           joint_range=np.full((4, 2), [-np.inf, np.inf]))
    assert experiments.joint_range_report(free, opt.problem, zero) is None


def test_cli_warns_where_the_optimum_leaves_a_range(tmp_path, capsys):
    """An lbr4 file whose joint 1 stops at -45 deg, above the move's -48.2 deg start: the run
    completes (exit 0), result.json reports the 3.2 deg violation and stderr warns once."""
    from flexjax.cli import main

    text = open(robot.builtin_path("lbr4")).read()
    assert text.count('range="-2.96706 2.96706"') >= 1
    narrowed = text.replace('range="-2.96706 2.96706"', 'range="-0.785398 2.96706"', 1)
    model = tmp_path / "lbr4_narrow.xml"
    model.write_text(narrowed)
    out = tmp_path / "out"
    code = main(["optimize", "quick_a", "--out", str(out), "--quiet", "--no-figures",
                 "--set", f"robot.model={json.dumps(str(model))}",
                 "--set", "robot.stiffness=[10000, 10000, 5000, 5000]"])
    err = capsys.readouterr().err
    assert code == 0, err
    r = json.loads((out / "result.json").read_text())
    assert r["joint_range"]["joint"] == "joint1" and not r["joint_range"]["satisfied"]
    assert r["joint_range"]["worst_margin_deg"] == pytest.approx(-3.2, abs=0.05)
    warn = [ln for ln in err.splitlines() if "range in the model file" in ln]
    assert len(warn) == 1 and "joint1" in warn[0], err
