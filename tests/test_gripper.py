"""The floating 2F-140 model and `execute_grasp` on hand-placed objects."""

import xml.etree.ElementTree as ET

import numpy as np
import pytest

from scenarios.grasping import execute_grasp, gripper_of
from scenarios.gripper import urdf_text
from scenarios.prisms import PrismSpec, centred, shape_parts
from scenarios.world import World
from shared.geometry import Pose
from shared.geometry.gripper import GripperConfig
from shared.geometry.transforms import matrix_to_quat

TOP_DOWN_X = matrix_to_quat(np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]))  # approach -z, close along x
TOP_DOWN_Y = matrix_to_quat(np.array([[0, 1.0, 0], [1.0, 0, 0], [0, 0, -1.0]]))  # approach -z, close along y


@pytest.fixture()
def world():
    w = World()
    yield w
    w.close()


def block(world, length=0.10, width=0.03, height=0.04, xy=(0.0, 0.0)):
    spec = PrismSpec("block", "red", centred(shape_parts("block", length, 0.0, width / 2, height)))
    return world.add_prism(spec, Pose(np.array([xy[0], xy[1], height / 2 + 1e-3]), np.array([0, 0, 0, 1.0])))


def test_urdf_from_published_dimensions():
    cfg = GripperConfig()
    root = ET.fromstring(urdf_text(cfg))
    joints = root.findall("joint")
    assert [j.get("type") for j in joints] == ["prismatic", "prismatic"]
    assert sum(float(j.find("limit").get("upper")) for j in joints) == pytest.approx(0.140)  # 140 mm stroke
    masses = [float(m.get("value")) for m in root.iter("mass")]
    assert sum(masses) == pytest.approx(1.0)  # about 1 kg


def test_gripper_opening_and_tcp(world):
    g = gripper_of(world)
    g.set_opening(0.08)
    assert g.opening() == pytest.approx(0.08)
    g.teleport(Pose(np.array([0.0, 0.0, 0.3]), TOP_DOWN_X))
    assert np.allclose(g.tcp().position, [0, 0, 0.3])


def test_top_down_grasp_lifts_the_block(world):
    obj = block(world, length=0.10, width=0.03)
    world.settle()
    # across the block's 3 cm width (y), fingertips 2 cm below its 4 cm top
    outcome = execute_grasp(world, Pose(np.array([0.0, 0.0, 0.02 + 0.02]), TOP_DOWN_Y))
    assert outcome.success and outcome.object_index == obj.index and outcome.stage == "lifted"


def test_grasp_along_the_long_side_cannot_close_around_it(world):
    block(world, length=0.12, width=0.03)  # 12 cm long: wider than the 10 cm pre-grasp opening
    world.settle()
    outcome = execute_grasp(world, Pose(np.array([0.0, 0.0, 0.04]), TOP_DOWN_X))
    assert not outcome.success and outcome.stage == "approach-contact"


def test_grasp_in_empty_space_and_below_the_table(world):
    block(world, xy=(0.15, 0.15))
    world.settle()
    assert execute_grasp(world, Pose(np.array([-0.1, -0.1, 0.03]), TOP_DOWN_Y)).stage == "nothing-grasped"
    assert (
        execute_grasp(world, Pose(np.array([-0.1, -0.1, -0.02]), TOP_DOWN_Y)).stage == "approach-contact"
    )  # into the table
    below = execute_grasp(world, Pose(np.array([0.0, 0.0, -0.15]), TOP_DOWN_Y))  # pre-grasp inside the table
    assert below.stage == "pregrasp-collision" and not below.success


def test_gripper_parks_out_of_view_after_a_grasp(world):
    block(world)
    world.settle()
    execute_grasp(world, Pose(np.array([0.0, 0.0, 0.04]), TOP_DOWN_Y))
    assert world.gripper.tcp().position[2] > 2.0
