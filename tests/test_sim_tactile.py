"""Tactile readings against known applied forces, the slip direction and C MuJoCo's contact forces.

One tiny scene holds two pads on x/y/z slide joints: pad A rests on a block defined before it
(the pad is geom 2 of its contacts), pad B on a block defined after it (the pad is geom 1), so
both sign conventions are exercised. A motor presses each pad down with a known force; velocity
servos then drag them sideways.
"""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mla_jax.sim import tactile

MU = 0.5
PRESS = (5.0, 8.0)  # newtons pushing pad A / pad B down
# Pad A's tactile frame: t1 = world +y, n = world +z (into the pad, whose contact face looks down).
# Pad B's: t1 = world +x.
XML = f"""
<mujoco>
  <option timestep="0.002" gravity="0 0 0" iterations="20" ls_iterations="10" solver="Newton" cone="pyramidal" integrator="implicitfast"/>
  <asset><material name="m" rgba="1 1 1 1"/></asset>
  <worldbody>
    <geom name="block_a" type="box" size="0.1 0.1 0.02" pos="0 0 0" contype="1" conaffinity="0" friction="{MU} 0.005 0.0001"/>
    <body name="finger_a" pos="0 0 0.0225">
      <joint name="ax" type="slide" axis="1 0 0" damping="5"/>
      <joint name="ay" type="slide" axis="0 1 0" damping="5"/>
      <joint name="az" type="slide" axis="0 0 1" damping="5"/>
      <geom name="pad_a" type="box" size="0.01 0.01 0.002" contype="4" conaffinity="1" mass="0.05" friction="{MU} 0.005 0.0001"/>
      <site name="pad_a" pos="0 0 -0.002" xyaxes="0 1 0 -1 0 0"/>
    </body>
    <body name="finger_b" pos="0.5 0 0.0225">
      <joint name="bx" type="slide" axis="1 0 0" damping="5"/>
      <joint name="by" type="slide" axis="0 1 0" damping="5"/>
      <joint name="bz" type="slide" axis="0 0 1" damping="5"/>
      <geom name="pad_b" type="box" size="0.01 0.01 0.002" contype="4" conaffinity="1" mass="0.05" friction="{MU} 0.005 0.0001"/>
      <site name="pad_b" pos="0 0 -0.002" xyaxes="1 0 0 0 1 0"/>
    </body>
    <body name="holder_b" pos="0.5 0 0">
      <geom name="block_b" type="box" size="0.1 0.1 0.02" contype="1" conaffinity="0" friction="{MU} 0.005 0.0001"/>
    </body>
  </worldbody>
  <actuator>
    <velocity joint="ax" kv="200"/> <velocity joint="ay" kv="200"/> <motor joint="az"/>
    <velocity joint="bx" kv="200"/> <velocity joint="by" kv="200"/> <motor joint="bz"/>
  </actuator>
</mujoco>
"""


@pytest.fixture(scope="module")
def rig():
    m = mujoco.MjModel.from_xml_string(XML)
    mx = mjx.put_model(m)
    pads = [m.geom("pad_a").id, m.geom("pad_b").id]
    sites = [m.site("pad_a").id, m.site("pad_b").id]
    assert m.geom("block_a").id < pads[0] < pads[1] < m.geom("block_b").id

    @jax.jit
    def simulate(d, ctrl):
        def body(d, _):
            d = mjx.step(mx, d)
            return d, tactile.pad_tactile(mx, d, pads, sites)

        return jax.lax.scan(body, d.replace(ctrl=ctrl), None, length=250)  # tactile f32[250, 2, 6]

    d0 = mjx.make_data(mx)
    press = jnp.array([0.0, 0.0, -PRESS[0], 0.0, 0.0, -PRESS[1]])
    d_press, tac_press = simulate(d0, press)
    speed = 0.05
    dir_a, dir_b = np.deg2rad(30.0), np.deg2rad(-120.0)
    drag = jnp.array(
        [speed * np.cos(dir_a), speed * np.sin(dir_a), -PRESS[0], speed * np.cos(dir_b), speed * np.sin(dir_b), -PRESS[1]]
    )
    d_drag, tac_drag = simulate(d_press, drag)
    # A pad sliding on a box chatters (the contact opens and closes every few ms), so the
    # sliding checks average the pad-frame force over the last 100 steps (0.2 s).
    mean_force = np.asarray(tac_drag[-100:, :, [4, 5, 0]]).mean(0)
    return dict(m=m, pads=pads, sites=sites, tac_press=np.asarray(tac_press[-1]), 
                tac_drag=np.asarray(tactile.pad_features(jnp.asarray(mean_force))), d_drag=d_drag, dirs=(dir_a, dir_b))


def test_press_gives_applied_normal_force(rig):
    tac = rig["tac_press"]
    np.testing.assert_allclose(tac[:, 0], PRESS, rtol=0.1)
    assert np.all(tac[:, 1] < 0.05 * np.asarray(PRESS))  # near-zero tangential force
    np.testing.assert_allclose(np.hypot(tac[:, 4], tac[:, 5]), tac[:, 1], atol=1e-5)


def test_drag_direction_follows_slip(rig):
    tac = rig["tac_drag"]
    # The block slides relative to the pad opposite to the pad's motion; friction on the pad
    # points that way. Express that world direction in each pad's (t1, t2) frame.
    dir_a, dir_b = rig["dirs"]
    slip_world = [np.array([-np.cos(a), -np.sin(a), 0.0]) for a in (dir_a, dir_b)]
    frames = [np.array([[0, 1, 0], [-1, 0, 0]]), np.array([[1, 0, 0], [0, 1, 0]])]  # rows t1, t2 in world
    for i in range(2):
        want = frames[i] @ slip_world[i]
        got_angle = np.arctan2(tac[i, 3], tac[i, 2])
        err = np.angle(np.exp(1j * (got_angle - np.arctan2(want[1], want[0]))))
        assert abs(np.rad2deg(err)) < 15.0, (i, np.rad2deg(err))
        np.testing.assert_allclose(tac[i, 2] ** 2 + tac[i, 3] ** 2, 1.0, atol=1e-5)
        # Sliding friction is bounded by mu F_n; the pyramidal cone's facets and the soft,
        # chattering contact give 0.7-1.0 of it here.
        assert 0.5 * MU * tac[i, 0] < tac[i, 1] < 1.05 * MU * tac[i, 0], (i, tac[i])
        np.testing.assert_allclose(tac[i, 0], PRESS[i], rtol=0.1)  # time-averaged normal force


def test_matches_c_mujoco_contact_forces(rig):
    """Our decoding of MJX's constraint forces vs C ``mj_contactForce`` on the same state."""
    m = rig["m"]
    # After mjx.step the contacts belong to the pre-integration positions; re-run forward in
    # both engines on the final state so they see the same contacts.
    mx = mjx.put_model(m)
    ours = np.asarray(jax.jit(lambda d: tactile.pad_tactile(mx, mjx.forward(mx, d), rig["pads"], rig["sites"]))(rig["d_drag"]))
    d = mjx.get_data(m, rig["d_drag"])
    mujoco.mj_forward(m, d)
    ref = np.zeros((2, 3))
    for c in range(d.ncon):
        con = d.contact[c]
        f6 = np.zeros(6)
        mujoco.mj_contactForce(m, d, c, f6)
        world = con.frame.reshape(3, 3).T @ f6[:3]  # force on geom 2
        for p, g in enumerate(rig["pads"]):
            if con.geom2 == g:
                ref[p] += world
            elif con.geom1 == g:
                ref[p] -= world
    for p, s in enumerate(rig["sites"]):
        local = d.site_xmat[s].reshape(3, 3).T @ ref[p]
        np.testing.assert_allclose(ours[p, [4, 5, 0]], local, rtol=0.05, atol=0.05)
    assert ref[:, 2].max() > 1.0  # at least one pad is in contact in this state


def test_features_saturation_noise_and_zero_force():
    f = jnp.array([[3.0, 4.0, 100.0], [0.0, 0.0, -2.0], [60.0, 80.0, 10.0]])
    out = np.asarray(tactile.pad_features(f, saturation=50.0))
    np.testing.assert_allclose(out[0], [50.0, 5.0, 0.6, 0.8, 3.0, 4.0], atol=1e-5)
    np.testing.assert_allclose(out[1], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], atol=1e-6)  # pulling reads 0
    np.testing.assert_allclose(out[2], [10.0, 50.0, 0.6, 0.8, 30.0, 40.0], atol=1e-4)
    with pytest.raises(ValueError, match="geoms but"):
        tactile.pad_tactile(None, None, [1, 2], [1])


def test_direction_zeroed_below_min_force():
    """Shear under DIRECTION_MIN_FORCE has no direction: cos/sin read 0 (forces stay as they are)."""
    thr = tactile.DIRECTION_MIN_FORCE
    assert 0.01 <= thr <= 0.1
    tiny = 0.3 * thr
    f = jnp.array([[tiny, 0.0, 3.0], [-tiny, 0.0, 3.0], [0.0, -tiny, 0.0], [0.0, 0.0, 0.0],
                   [0.606 * thr, 0.808 * thr, 2.0], [0.0, 0.4, 4.0]])
    out = np.asarray(tactile.pad_features(f))
    # A tiny shear flipping sign frame to frame reads the same direction terms: 0.
    np.testing.assert_array_equal(out[:4, 2:4], 0.0)
    np.testing.assert_allclose(out[:3, 1], tiny, rtol=1e-4)
    np.testing.assert_allclose(out[0, 4:], [tiny, 0.0], atol=1e-7)
    np.testing.assert_allclose(out[1, 4:], [-tiny, 0.0], atol=1e-7)
    np.testing.assert_array_equal(out[3], 0.0)  # no contact is a clean zero
    # Just above the threshold, the direction is a unit vector.
    np.testing.assert_allclose(out[4, 2:4], [0.6, 0.8], atol=1e-4)
    np.testing.assert_allclose(out[5, 2:4], [0.0, 1.0], atol=1e-6)
    # The threshold is a parameter; 0 keeps any nonzero shear's direction.
    np.testing.assert_allclose(np.asarray(tactile.pad_features(f[:1], direction_min_force=0.0))[0, 2:4], [1.0, 0.0], atol=1e-6)
