"""press_stamp's print: hidden inside the sheet until the press event, then laid on the sheet where
the face pressed (its place and heading in the paper's frame), kept there, and seen by the camera
once the stamp is lifted off it. Pressed in C physics; the print's pose checked by hand against
the paper's pose, its pixels by the renderer's segmentation."""
import copy

import mla_jax  # noqa: F401
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mla_jax.sim import camera as camera_lib
from mla_jax.sim.scene import build_scene
from mla_jax.sim.tasks import _common, press_stamp
from mla_jax.sim.tasks.press_stamp import PressStamp

OFFSET = np.array([0.012, -0.008])  # the face's centre on the sheet, paper frame (m)
TURN = 0.25  # the stamp's heading relative to the paper's (rad)


@pytest.fixture(scope="module")
def rig():
    task = PressStamp()
    xml, scene = build_scene(task.num_arms, task.objects, task.camera)
    model = mujoco.MjModel.from_xml_string(xml)
    task.bind(model, scene)
    init = task.init(jax.random.PRNGKey(4), model, scene)
    # the geom each pixel of the main camera sees: one compile for every episode's model
    segment = jax.jit(lambda m, d: camera_lib.render(m, d, scene.main_camera, scene.camera_ids[0])[3])
    return task, model, scene, init, segment


def _episode_model(task, model, info):
    m = copy.deepcopy(model)
    for field, value in task.physics(model, info).items():
        getattr(m, field)[...] = np.asarray(value)
    return m


def _press(rig, push):
    """The stamp stood on the sheet at OFFSET and TURN, pushed down with ``push`` N for 1.5 s
    (C physics). -> (the task's info after that step, mujoco.MjData)"""
    task, model, scene, init, _ = rig
    data = mujoco.MjData(model)
    data.qpos[:] = np.asarray(init.qpos)
    for a in scene.arms:  # hold the arm where it is
        data.ctrl[list(a.arm_actuator_ids)] = data.qpos[list(a.joint_qpos_adr[:7])]
    sa = _common.free_joint_qpos_adr(model, scene.object_body_ids["stamp"])
    pa = _common.free_joint_qpos_adr(model, scene.object_body_ids["paper"])
    paper_yaw = 2 * np.arctan2(data.qpos[pa + 6], data.qpos[pa + 3])
    c, s = np.cos(paper_yaw), np.sin(paper_yaw)
    data.qpos[sa:sa + 2] = data.qpos[pa:pa + 2] + np.array([[c, -s], [s, c]]) @ OFFSET
    data.qpos[sa + 2] = data.qpos[pa + 2] + press_stamp.PAPER_HALF[2] + 0.001
    data.qpos[sa + 3:sa + 7] = np.asarray(_common.yaw_quat(jnp.asarray(paper_yaw + TURN)))
    data.xfrc_applied[scene.object_body_ids["stamp"], 2] = -push
    for _ in range(300):
        mujoco.mj_step(model, data)
    mujoco.mj_forward(model, data)
    return task.update_info(init.info, mjx.put_data(model, data), jnp.zeros((1, 12))), data




def _print_pixels(rig, info, data, stamp_up):
    """Pixels of the main camera that see the print, with the stamp raised ``stamp_up`` metres."""
    task, model, scene, _, segment = rig
    m = _episode_model(task, model, info)
    d = mujoco.MjData(m)
    d.qpos[:] = data.qpos
    sa = _common.free_joint_qpos_adr(model, scene.object_body_ids["stamp"])
    d.qpos[sa + 2] += stamp_up
    mujoco.mj_forward(m, d)
    geom_id = np.asarray(segment(mjx.put_model(m), mjx.put_data(m, d)))
    return int(np.sum(geom_id == task.ids["print"])), d


def test_the_print_is_hidden_until_the_press_then_lies_where_the_face_pressed(rig):
    task, model = rig[:2]
    g = task.ids["print"]
    assert model.geom_contype[g] == model.geom_conaffinity[g] == 0  # ink: no contacts, no mass
    assert model.geom_size[g] == pytest.approx(press_stamp.PRINT_HALF)
    # a light touch (under the threshold): no print, however the stamp is lifted
    light, data = _press(rig, 1.0)
    assert not bool(light["pressed"])
    np.testing.assert_allclose(np.asarray(task.physics(model, light)["geom_pos"][g]), press_stamp.PRINT_HIDDEN_POS, atol=1e-9)
    assert _print_pixels(rig, light, data, 0.15)[0] == 0
    # a real press: the print's pose is the face's in the paper's frame
    info, data = _press(rig, 12.0)
    assert bool(info["pressed"])
    pose = np.asarray(info["print_pose"])
    np.testing.assert_allclose(pose[:2], OFFSET, atol=1.5e-3)  # the stamp settles a little under the push
    assert pose[2] == pytest.approx(TURN, abs=0.02)
    seen, d = _print_pixels(rig, info, data, 0.15)
    paper = task.ids["paper"]
    rot = d.xmat[paper].reshape(3, 3)
    expected = d.xpos[paper] + rot @ np.array([pose[0], pose[1], press_stamp.PRINT_TOP_Z])
    np.testing.assert_allclose(d.geom_xpos[g], expected, atol=1e-6)
    assert d.geom_xpos[g][2] > d.xpos[paper][2] + press_stamp.PAPER_HALF[2]  # on top of the sheet
    relative = np.arctan2(d.geom_xmat[g][3], d.geom_xmat[g][0]) - np.arctan2(rot[1, 0], rot[0, 0])
    assert relative == pytest.approx(TURN, abs=0.02)
    assert seen >= 6, seen  # a 5 x 5 cm print at the policy's 64 x 64
    # the stamp standing on its print hides it
    assert _print_pixels(rig, info, data, 0.0)[0] < seen
    # the pose latches at the first press: later presses elsewhere leave the print where it is
    moved = task.update_info(dict(info, print_pose=jnp.asarray([0.0, 0.02, 0.0])), mjx.put_data(model, data),
                             jnp.zeros((1, 12)))
    np.testing.assert_array_equal(np.asarray(moved["print_pose"]), np.float32([0.0, 0.02, 0.0]))
