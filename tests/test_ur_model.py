"""The UR5 model: MJCF against the DH closed form, inverse kinematics, Jacobian, workspace."""

from __future__ import annotations

import math

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco", reason="the UR arm needs MuJoCo (the [robot] extra)")

from npcs.plants.ur5_model import (
    DH_A,
    DH_D,
    HOME_Q,
    LINK_COM,
    LINK_MASS,
    TOOL_DOWN,
    TORQUE_LIMIT,
    Workspace,
    forward_kinematics,
    geometric_jacobian,
    link_frames,
    rotation_error,
    solve_ik,
    ur5_mjcf,
)


def closed_form_tcp(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flange position and tool z axis of the UR5, derived by hand from the DH table.

    Joints 2-4 form a planar chain in frame 1 (x1, y1 in the arm's plane, z1 horizontal):
    the flange sits at X = a2 c2 + a3 c23 + d5 s234 - d6 s5 c234, Y = a2 s2 + a3 s23 - d5 c234
    - d6 s5 s234, Z = d4 + d6 c5 in frame 1, whose axes in the base are x1 = (c1, s1, 0),
    y1 = (0, 0, 1), z1 = (s1, -c1, 0) at height d1.
    """
    d1, d4, d5, d6 = DH_D[0], DH_D[3], DH_D[4], DH_D[5]
    a2, a3 = DH_A[1], DH_A[2]
    c1, s1 = math.cos(q[0]), math.sin(q[0])
    c2, s2 = math.cos(q[1]), math.sin(q[1])
    c23, s23 = math.cos(q[1] + q[2]), math.sin(q[1] + q[2])
    c234, s234 = math.cos(q[1] + q[2] + q[3]), math.sin(q[1] + q[2] + q[3])
    c5, s5 = math.cos(q[4]), math.sin(q[4])
    x = a2 * c2 + a3 * c23 + d5 * s234 - d6 * s5 * c234
    y = a2 * s2 + a3 * s23 - d5 * c234 - d6 * s5 * s234
    z = d4 + d6 * c5
    p = np.array([x * c1 + z * s1, x * s1 - z * c1, d1 + y])
    tool_z = np.array([-s5 * c234 * c1 + c5 * s1, -s5 * c234 * s1 - c5 * c1, -s5 * s234])
    return p, tool_z


@pytest.fixture(scope="module")
def model() -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(ur5_mjcf())


def test_dh_chain_matches_hand_closed_form() -> None:
    rng = np.random.default_rng(1)
    for q in rng.uniform(-math.pi, math.pi, (50, 6)):
        t = forward_kinematics(q)
        p, tool_z = closed_form_tcp(q)
        np.testing.assert_allclose(t[:3, 3], p, atol=1e-14)
        np.testing.assert_allclose(t[:3, 2], tool_z, atol=1e-14)
    # all joints at zero: stretched along -x, as UR documents
    np.testing.assert_allclose(
        forward_kinematics(np.zeros(6))[:3, 3], [DH_A[1] + DH_A[2], -(DH_D[3] + DH_D[5]), DH_D[0] - DH_D[4]]
    )


def test_mjcf_forward_kinematics_is_the_dh_chain(model: mujoco.MjModel) -> None:
    data = mujoco.MjData(model)
    site = model.site("tcp").id
    rng = np.random.default_rng(2)
    for q in rng.uniform(-2 * math.pi, 2 * math.pi, (50, 6)):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        frames = link_frames(q)
        np.testing.assert_allclose(data.site_xpos[site], frames[6][:3, 3], atol=1e-14)
        np.testing.assert_allclose(data.site_xmat[site].reshape(3, 3), frames[6][:3, :3], atol=1e-14)
        # every link's centre of mass is UR's published one, given in its DH frame
        for i in range(6):
            com = frames[i + 1][:3, :3] @ LINK_COM[i] + frames[i + 1][:3, 3]
            np.testing.assert_allclose(data.xipos[model.body(f"link{i + 1}").id], com, atol=1e-14)


def test_mjcf_masses_and_limits(model: mujoco.MjModel) -> None:
    masses = [model.body(f"link{i + 1}").mass[0] for i in range(6)]
    np.testing.assert_allclose(masses, LINK_MASS)
    assert model.nu == 6
    np.testing.assert_allclose(model.actuator_ctrlrange[:, 1], TORQUE_LIMIT)
    assert model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT
    # inertias are positive definite (the cylinder approximation)
    assert (model.body_inertia[1:] > 0).all()


def test_payload_and_damping_options() -> None:
    m = mujoco.MjModel.from_xml_string(ur5_mjcf(payload_kg=2.0, joint_damping=0.7, armature=0.05))
    assert m.body("payload").mass[0] == pytest.approx(2.0)
    np.testing.assert_allclose(m.dof_damping, 0.7)
    np.testing.assert_allclose(m.dof_armature, 0.05)


def test_geometric_jacobian_against_finite_differences_and_mujoco(model: mujoco.MjModel) -> None:
    data = mujoco.MjData(model)
    site = model.site("tcp").id
    rng = np.random.default_rng(3)
    jacp, jacr = np.zeros((3, 6)), np.zeros((3, 6))
    for q in rng.uniform(-math.pi, math.pi, (10, 6)):
        jac = geometric_jacobian(q)
        eps = 1e-7
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = eps
            tp, tm = forward_kinematics(q + dq), forward_kinematics(q - dq)
            np.testing.assert_allclose(jac[:3, j], (tp[:3, 3] - tm[:3, 3]) / (2 * eps), atol=1e-8)
            w = rotation_error(tp[:3, :3], tm[:3, :3]) / (2 * eps)
            np.testing.assert_allclose(jac[3:, j], w, atol=1e-7)
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        np.testing.assert_allclose(np.vstack([jacp, jacr]), jac, atol=1e-13)


def test_inverse_kinematics_round_trip() -> None:
    rng = np.random.default_rng(4)
    home = forward_kinematics(HOME_Q)[:3, 3]
    for _ in range(20):
        target = home + rng.uniform(-0.15, 0.15, 3)
        q = solve_ik(target, TOOL_DOWN)
        t = forward_kinematics(q)
        np.testing.assert_allclose(t[:3, 3], target, atol=1e-11)
        assert np.linalg.norm(rotation_error(TOOL_DOWN, t[:3, :3])) < 1e-11
        # the branch of the seed: elbow up, wrist 2 near -pi/2
        assert q[2] > 0 and abs(q[4] + math.pi / 2) < 0.5
    with pytest.raises(ValueError, match="out of reach"):
        solve_ik([1.5, 0.0, 0.3], TOOL_DOWN)


def test_rotation_error_is_the_rotation_vector() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0.0, 3.0)
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        rot = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k
        np.testing.assert_allclose(rotation_error(rot @ TOOL_DOWN, TOOL_DOWN), angle * axis, atol=1e-12)


def test_workspace_violation() -> None:
    ws = Workspace(np.array([-0.7, -0.4, 0.1]), np.array([-0.2, 0.2, 0.65]), 0.8)
    assert ws.violation(np.array([-0.45, 0.0, 0.35])) == 0.0
    assert ws.violation(np.array([-0.15, 0.0, 0.35])) == pytest.approx(0.05)
    assert ws.violation(np.array([-0.45, 0.0, 0.0])) == pytest.approx(0.1)
    far = np.array([-0.69, -0.39, 0.64])  # inside the box, beyond the reach
    assert ws.violation(far) == pytest.approx(np.linalg.norm(far - ws.shoulder) - 0.8)
    assert not ws.contains(far)
