"""The UR positioner's frame math and command flow, with a fake robot (no ur_rtde needed)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from stringpose.kinematics.pose import transform_from_pose
from stringpose.positioner.ur import (
    URPositioner,
    UrSettings,
    check_workspace,
    pose_from_ur_vector,
    ring_pose_from_robot_pose,
    robot_pose_from_ring_pose,
    ur_vector_from_pose,
)

RNG = np.random.default_rng(7)


def _random_poses(n, t_mm=20.0, a_rad=0.3):
    return np.concatenate([RNG.uniform(-t_mm, t_mm, (n, 3)), RNG.uniform(-a_rad, a_rad, (n, 3))], axis=1)


def test_ur_vector_round_trip_and_units():
    poses = _random_poses(50)
    v = ur_vector_from_pose(poses)
    assert np.allclose(v[:, 0:3], poses[:, 0:3] / 1000.0)
    assert np.allclose(pose_from_ur_vector(v), poses, atol=1e-12)


def test_ur_vector_rotation_about_z_is_a_rotvec_along_z():
    v = ur_vector_from_pose(np.array([1.0, 2.0, 3.0, 0.2, 0.0, 0.0]))
    assert np.allclose(v, [0.001, 0.002, 0.003, 0.0, 0.0, 0.2])


def test_ring_robot_maps_are_inverse_and_nominal_is_identity():
    T_robot_ring = transform_from_pose(np.array([400.0, -120.0, 250.0, 0.4, -0.1, 3.0]))
    ring = _random_poses(30, 15.0, 0.2)
    robot = robot_pose_from_ring_pose(ring, T_robot_ring)
    assert np.allclose(ring_pose_from_robot_pose(robot, T_robot_ring), ring, atol=1e-10)
    nominal_robot = robot_pose_from_ring_pose(np.zeros(6), T_robot_ring)
    assert np.allclose(transform_from_pose(nominal_robot), T_robot_ring)
    assert np.allclose(ring_pose_from_robot_pose(nominal_robot, T_robot_ring), 0.0, atol=1e-12)


def test_ring_translation_is_expressed_in_the_ring_frame():
    # ring rotated 90 deg about z in the robot frame: +x in the ring is +y in the robot
    T_robot_ring = transform_from_pose(np.array([100.0, 0.0, 0.0, math.pi / 2, 0.0, 0.0]))
    robot = robot_pose_from_ring_pose(np.array([5.0, 0, 0, 0, 0, 0]), T_robot_ring)
    assert np.allclose(robot[0:3], [100.0, 5.0, 0.0])


@pytest.mark.parametrize(
    "pose",
    [[16.0, 0, 0, 0, 0, 0], [0, 0, 0, math.radians(16), 0, 0], [float("nan"), 0, 0, 0, 0, 0], [0, 0, 0]],
)
def test_workspace_refuses(pose):
    with pytest.raises(ValueError):
        check_workspace(np.array(pose), 15.0, math.radians(15))


class FakeUR:
    """Holds a TCP pose (ur_rtde vector); moveL jumps there."""

    def __init__(self, tcp):
        self.tcp = list(tcp)
        self.moves = []

    def moveL(self, pose, speed, acceleration):  # noqa: N802
        self.moves.append((list(pose), speed, acceleration))
        self.tcp = list(pose)
        return True

    def getActualTCPPose(self):  # noqa: N802
        return list(self.tcp)

    def stopL(self, acceleration):  # noqa: N802
        return None


async def test_ur_positioner_moves_in_ring_frame_and_reads_back():
    nominal = (0.3, -0.2, 0.25, 0.0, 0.0, math.pi / 2)
    fake = FakeUR(nominal)
    pos = URPositioner(UrSettings(host="192.0.2.1", nominal_tcp_pose=nominal), robot=fake)
    await pos.connect()
    target = np.array([5.0, -3.0, 2.0, 0.02, -0.03, 0.01])
    await pos.move_to_ring(target, speed_mm_s=10.0)
    assert fake.moves[-1][1] == pytest.approx(0.01)
    got = ring_pose_from_robot_pose(await pos.robot_pose(), pos.T_robot_ring)
    assert np.allclose(got, target, atol=1e-9)
    with pytest.raises(ValueError, match="limits"):
        await pos.move_to_ring(np.array([30.0, 0, 0, 0, 0, 0]))
    assert len(fake.moves) == 1  # the refused pose sent nothing
    assert await pos.homing_gesture() is False
    await pos.close()


async def test_ur_positioner_without_ur_rtde_says_how_to_install():
    pos = URPositioner(UrSettings(host="192.0.2.1", nominal_tcp_pose=(0, 0, 0, 0, 0, 0)))
    try:
        import rtde_control  # noqa: F401
    except ImportError:
        with pytest.raises(RuntimeError, match=r"stringpose\[ur\]"):
            await pos.connect()
    else:
        pytest.skip("ur_rtde is installed; a real robot would be contacted")
    await pos.close()


async def test_ur_positioner_implements_the_positioner_protocol():
    from stringpose.positioner.base import Positioner

    nominal = (0.3, -0.2, 0.25, 0.0, 0.0, math.pi / 2)
    fake = FakeUR(nominal)
    pos = URPositioner(UrSettings(host="192.0.2.1", nominal_tcp_pose=nominal), robot=fake)
    assert isinstance(pos, Positioner)
    await pos.connect()
    fake.tcp = [0.3005, -0.2, 0.25, 0.0, 0.0, math.pi / 2]  # the robot's reading at nominal is 0.5 mm off
    fake.moveL = lambda pose, speed, acceleration: True  # arrives where it reports
    T = await pos.register_at_nominal()
    assert np.allclose(T[:3, 3], [300.5, -200.0, 250.0])
    assert np.allclose(await pos.read_pose_ring_frame(), 0.0, atol=1e-9)
    assert await pos.move_to(np.zeros(6)) == 0.0 and await pos.wait_settled() is True
    await pos.close()
