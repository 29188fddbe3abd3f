"""URDF import: robots from example-robot-data and small URDFs written here, against Pinocchio."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio")

import runtime  # noqa: E402
from derive import urdf  # noqa: E402
from derive.emit import write  # noqa: E402
from derive.model import ModelError  # noqa: E402
from derive.pipeline import derive  # noqa: E402
from tests.models.example_robots import robot_file  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
EPS = np.finfo(float).eps


ROBOTS = {"ur5": "ur_description/urdf/ur5_robot.urdf", "panda": "panda_description/urdf/panda.urdf"}

TINY = """<robot name="tiny">
  <link name="base"/>
  <joint name="shoulder" type="revolute">
    <parent link="base"/><child link="arm"/>
    <origin xyz="0.1 -0.05 0.3" rpy="0.3 -0.2 0.7"/><axis xyz="0 0.6 0.8"/>
    <limit lower="-2" upper="2.5" effort="40" velocity="3"/>
  </joint>
  <link name="arm">
    <inertial><origin xyz="0.02 0.15 -0.01" rpy="0.1 0.2 0.3"/><mass value="1.7"/>
      <inertia ixx="0.03" ixy="0.002" ixz="-0.001" iyy="0.02" iyz="0.003" izz="0.025"/></inertial>
  </link>
  <joint name="bracket" type="fixed">
    <parent link="arm"/><child link="arm_tip"/><origin xyz="0 0.4 0.02" rpy="1.5707963267948966 0 0.4"/>
  </joint>
  <link name="arm_tip">
    <inertial><origin xyz="0.01 0 0.03"/><mass value="0.4"/>
      <inertia ixx="0.002" ixy="0" ixz="0" iyy="0.003" iyz="0" izz="0.004"/></inertial>
  </link>
  <joint name="slide" type="prismatic">
    <parent link="arm_tip"/><child link="carriage"/><origin xyz="0.05 0 0.1" rpy="0 0.5 0"/>
    <axis xyz="1 0 0"/><limit lower="0" upper="0.3" effort="100" velocity="0.5"/>
  </joint>
  <link name="carriage">
    <inertial><origin xyz="0.03 -0.02 0.01"/><mass value="0.9"/>
      <inertia ixx="0.004" ixy="0.0005" ixz="0" iyy="0.005" iyz="0.0002" izz="0.006"/></inertial>
  </link>
  <joint name="wrist" type="revolute">
    <parent link="carriage"/><child link="hand"/><origin xyz="0 0.1 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="5" velocity="6"/>
  </joint>
  <link name="hand">
    <inertial><origin xyz="0.0 0.04 0.0"/><mass value="0.3"/>
      <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.0008" iyz="0" izz="0.0012"/></inertial>
  </link>
</robot>
"""


def _against_pinocchio(folder: Path, name: str, pmodel, states: int = 6) -> None:
    """Mass matrix, forward dynamics, inverse dynamics and gravity of the generated model against Pinocchio."""
    ours = runtime.load(name, root=folder)
    data = pmodel.createData()
    assert ours.manifest["coordinates"] == [pmodel.names[i] for i in range(1, pmodel.njoints)]
    rng = np.random.default_rng(3)
    lo, hi = np.maximum(pmodel.lowerPositionLimit, -3), np.minimum(pmodel.upperPositionLimit, 3)
    for _ in range(states):
        q = rng.uniform(lo, hi)
        v, a, tau = rng.normal(size=(3, pmodel.nv))
        M = pin.crba(pmodel, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        np.testing.assert_allclose(ours.mass_matrix(q), M, rtol=0, atol=1e-13 * np.linalg.norm(M))
        qdd = pin.aba(pmodel, data, q, v, tau)
        tol = 50 * EPS * np.linalg.cond(M) * max(1.0, np.linalg.norm(qdd))
        np.testing.assert_allclose(ours.forward_dynamics(q, v, tau), qdd, rtol=0, atol=tol)
        rnea = pin.rnea(pmodel, data, q, v, a)
        np.testing.assert_allclose(ours.inverse_dynamics(q, v, a), rnea, rtol=0, atol=1e-13 * np.linalg.norm(rnea))
        g = pin.computeGeneralizedGravity(pmodel, data, q)
        np.testing.assert_allclose(ours.generalized_gravity(q), g, rtol=0, atol=1e-13 * max(1.0, np.linalg.norm(g)))


@pytest.mark.parametrize("robot", sorted(ROBOTS))
def test_example_robots_equal_pinocchio(robot, tmp_path):
    path = robot_file(ROBOTS[robot])
    d = derive(urdf.load(path, name=robot, mimic="independent"), samples=20)
    assert not d.skipped and set(d.trees) == {"torque"}  # all three methods, and the recursive routes
    write(d, tmp_path)
    pmodel = pin.buildModelFromUrdf(str(path))
    _against_pinocchio(tmp_path, robot, pmodel)
    joints = json.loads((tmp_path / robot / "manifest.json").read_text())["joints"]
    for i in range(1, pmodel.njoints):
        info = joints[pmodel.names[i]]
        k = pmodel.idx_vs[i]
        assert info["effort"] == pytest.approx(pmodel.effortLimit[k])
        assert info["velocity"] == pytest.approx(pmodel.velocityLimit[k])
        assert (info["lower"], info["upper"]) == pytest.approx((pmodel.lowerPositionLimit[pmodel.idx_qs[i]],
                                                                pmodel.upperPositionLimit[pmodel.idx_qs[i]]))


def test_fixed_links_merge_and_prismatic_joints_slide(tmp_path):
    """A tilted revolute axis, a fixed bracket (merged into the arm), a prismatic joint on it and a
    wrist: against Pinocchio, which merges fixed joints the same way."""
    path = tmp_path / "tiny.urdf"
    path.write_text(TINY)
    md = urdf.load(path)
    assert [b.name for b in md.bodies] == ["arm", "carriage", "hand"]  # arm_tip merged into arm
    d = derive(md, samples=20)
    assert not d.skipped and not d.tree_skipped
    write(d, tmp_path / "gen")
    _against_pinocchio(tmp_path / "gen", "tiny", pin.buildModelFromXML(TINY), states=8)


def test_mimic_joints_are_a_clear_error():
    with pytest.raises(ModelError, match=r"panda_finger_joint2.*mimics.*panda_finger_joint1.*mimic='independent'"):
        urdf.load(robot_file(ROBOTS["panda"]))


@pytest.mark.parametrize("kind, message", [
    ("floating", "floating; joints with several coordinates"),
    ("screw", "unknown type 'screw'"),
])
def test_joint_types_not_supported_say_so(tmp_path, kind, message):
    path = tmp_path / "odd.urdf"
    path.write_text(TINY.replace('name="wrist" type="revolute"', f'name="wrist" type="{kind}"'))
    with pytest.raises(ModelError, match=message):
        urdf.load(path)


def test_a_massless_leaf_link_is_refused(tmp_path):
    """The last link without mass: its joint carries no inertia (M singular), a clear error."""
    path = tmp_path / "massless.urdf"
    path.write_text(TINY.replace('<mass value="0.3"/>', '<mass value="0"/>').replace(
        'ixx="0.001" ixy="0" ixz="0" iyy="0.0008" iyz="0" izz="0.0012"', 'ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"'))
    with pytest.raises(ModelError, match="body 'hand' has no mass and no body with mass hangs from it"):
        urdf.load(path).validate()


def test_a_massless_link_between_joints_equals_pinocchio(tmp_path):
    """A moving link without <inertial> (the carriage between the slide and the wrist) is a frame:
    Pinocchio gives it a zero inertia, and so do we."""
    start = TINY.index('<link name="carriage">')
    end = TINY.index("</link>", start) + len("</link>")
    text = TINY[:start] + '<link name="carriage"/>' + TINY[end:]
    path = tmp_path / "frame.urdf"
    path.write_text(text)
    md = urdf.load(path)
    assert float(md.body_named("carriage").mass) == 0
    d = derive(md, samples=20)
    assert not d.skipped and not d.tree_skipped
    write(d, tmp_path / "gen")
    _against_pinocchio(tmp_path / "gen", "tiny", pin.buildModelFromXML(text), states=8)


def test_cli_derives_a_urdf_into_a_folder(tmp_path):
    path = tmp_path / "tiny.urdf"
    path.write_text(TINY)
    res = subprocess.run([sys.executable, "-m", "runtime", "derive", str(path), "--name", "mini", "--out",
                          str(tmp_path / "out")], capture_output=True, text=True, cwd=REPO)
    assert res.returncode == 0, res.stderr
    man = json.loads((tmp_path / "out" / "mini" / "manifest.json").read_text())
    assert man["coordinates"] == ["shoulder", "slide", "wrist"]
    assert man["inputs"]["torque"] == ["tau_shoulder", "tau_slide", "tau_wrist"]
    assert man["joints"]["slide"] == {"type": "prismatic", "lower": 0.0, "upper": 0.3, "effort": 100.0,
                                      "velocity": 0.5}
    bad = subprocess.run([sys.executable, "-m", "runtime", "derive", str(tmp_path / "missing.urdf")],
                         capture_output=True, text=True, cwd=REPO)
    assert bad.returncode != 0 and "no URDF file" in bad.stderr
    # the URDF is the model's source: recorded beside the generated folder, an edit makes it stale
    assert man["sources"]["model_file"] == "../../tiny.urdf" and list(man["sources"]["files"]) == ["tiny.urdf"]
    import runtime

    assert runtime.load(tmp_path / "out" / "mini").name == "mini"
    path.write_text(TINY.replace("<robot", "<!-- edited -->\n<robot", 1))
    with pytest.raises(runtime.GeneratedModelError, match=r"tiny.urdf changed since they were generated\); run "
                                                          r"`eomc derive .*tiny.urdf --name mini --out .*out`"):
        runtime.load(tmp_path / "out" / "mini")
    flat = subprocess.run([sys.executable, "-m", "runtime", "derive", str(path), "--name", "flying", "--floating",
                           "--out", str(tmp_path / "out")], capture_output=True, text=True, cwd=REPO)
    assert flat.returncode != 0 and "mass matrix is singular" in flat.stderr  # a floating base without mass
    path.write_text(TINY.replace('<link name="base"/>', '<link name="base"><inertial><mass value="2.0"/>'
                                 '<inertia ixx="0.02" ixy="0" ixz="0" iyy="0.03" iyz="0" izz="0.04"/></inertial></link>'))
    fly = subprocess.run([sys.executable, "-m", "runtime", "derive", str(path), "--name", "flying", "--floating",
                          "--out", str(tmp_path / "out")], capture_output=True, text=True, cwd=REPO)
    assert fly.returncode == 0, fly.stderr
    man = json.loads((tmp_path / "out" / "flying" / "manifest.json").read_text())
    assert man["coordinates"][:7] == [f"root_joint_{c}" for c in ("x", "y", "z", "qx", "qy", "qz", "qw")]
    assert man["speeds"][:6] == [f"root_joint_{c}" for c in ("vx", "vy", "vz", "wx", "wy", "wz")]
    assert man["inputs"]["torque"] == ["tau_shoulder", "tau_slide", "tau_wrist"]  # the free flyer is unactuated


SIBLINGS = """<robot name="fork">
  <link name="base"/>
  <joint name="b_right" type="revolute">
    <parent link="base"/><child link="right"/><origin xyz="0 -0.2 0.1"/><axis xyz="1 0 0"/>
    <limit lower="-1" upper="1" effort="10" velocity="2"/>
  </joint>
  <link name="right"><inertial><origin xyz="0 -0.1 0"/><mass value="1.1"/>
    <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.004" iyz="0" izz="0.012"/></inertial></link>
  <joint name="a_left" type="revolute">
    <parent link="base"/><child link="left"/><origin xyz="0 0.2 0.1"/><axis xyz="0 1 0"/>
    <limit lower="-1" upper="1" effort="10" velocity="2"/>
  </joint>
  <link name="left"><inertial><origin xyz="0.05 0.1 0"/><mass value="0.8"/>
    <inertia ixx="0.006" ixy="0.001" ixz="0" iyy="0.005" iyz="0" izz="0.007"/></inertial></link>
</robot>
"""


def test_siblings_take_pinocchio_order_by_joint_name(tmp_path):
    """Declared right before left, numbered left (a_left) before right (b_right), as Pinocchio does."""
    path = tmp_path / "fork.urdf"
    path.write_text(SIBLINGS)
    md = urdf.load(path)
    assert [str(c.func) for c in md.q] == ["a_left", "b_right"]
    write(derive(md, samples=20), tmp_path / "gen")
    _against_pinocchio(tmp_path / "gen", "fork", pin.buildModelFromXML(SIBLINGS))


@pytest.mark.parametrize("edit, message", [
    (('name="a_left"', 'name="b-right"'), "joints 'b-right' and 'b_right' both name the coordinate 'b_right'"),
    (('<axis xyz="0 1 0"/>', '<axis xyz="0 0 0"/>'), "joint 'a_left' has the zero axis"),
    (('<mass value="0.8"/>', '<mass value="0"/>'), "link 'left' has rotational inertia but no mass"),
])
def test_ambiguous_urdf_input_is_refused(tmp_path, edit, message):
    path = tmp_path / "odd.urdf"
    path.write_text(SIBLINGS.replace(*edit))
    with pytest.raises(ModelError, match=message):
        urdf.load(path)
