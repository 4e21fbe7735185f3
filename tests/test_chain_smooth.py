"""The chain's smooth stages (`fp_jax.sim.chain.smooth`) equal MJX's `smooth.kinematics`,
`com_pos`, `crb`, `com_vel` and `rne` field by field, on the strand and on a general chain of
world-child bodies (offset, rotated bodies; hinge-slide-hinge joints with off-centre anchors and
skew axes; geoms, a site, gravity), at random positions and velocities; models outside their
layout are refused by `supported` (and the chain step then uses MJX's stages)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from fp_jax import sim as F
from fp_jax.sim import mjx_private as P
from fp_jax.sim.chain import smooth as SM

GENERAL = """<mujoco><option gravity="0.3 -1 -9.81"/><worldbody>{}</worldbody></mujoco>"""
BODY = """<body pos="{x} 0.1 -0.2" euler="{e} 20 -35">
  <joint type="hinge" axis="0.3 -1 0.2" pos="0.01 0.02 -0.03"/>
  <joint type="slide" axis="1 0.5 0"/>
  <joint type="hinge" axis="0 0 1" pos="-0.02 0 0.01"/>
  <geom type="capsule" fromto="0 0 0 0.05 0.01 0" size="0.004" mass="{mass}"/>
  <geom type="sphere" pos="0.03 0 0.02" size="0.005" mass="0.002"/>
  {site}
</body>"""


def general_model(n=3):
    bodies = [BODY.format(x=0.1 * i, e=15 * i, mass=0.01 * (i + 1), site='<site pos="0.01 0.01 0"/>' if i == 1 else "")
              for i in range(n)]
    return mujoco.MjModel.from_xml_string(GENERAL.format("".join(bodies)))


def strand_model():
    return F.mj_model(F.SimConfig(n_segments=5))


def _stages(m, d):
    """(chain stage outputs, MJX stage outputs), each stage fed MJX's previous output."""
    k_ref = P.smooth.kinematics(m, d)
    c_ref = P.smooth.com_pos(m, k_ref)
    b_ref = P.smooth.crb(m, c_ref)
    v_ref = P.smooth.com_vel(m, b_ref)
    r_ref = P.smooth.rne(m, v_ref)
    ours = (SM.kinematics(m, d), SM.com_pos(m, k_ref), SM.crb(m, c_ref), SM.com_vel(m, b_ref), SM.rne(m, v_ref))
    return ours, (k_ref, c_ref, b_ref, v_ref, r_ref)


FIELDS = (
    ("xanchor", "xaxis", "xpos", "xquat", "xmat", "xipos", "ximat", "geom_xpos", "geom_xmat", "site_xpos", "site_xmat"),
    ("subtree_com", "cdof", "_impl.cinert"),
    ("_impl.crb", "_impl.M"),
    ("cvel", "cdof_dot"),
    ("qfrc_bias",),
)


def _get(d, name):
    return getattr(P.impl(d), name[6:]) if name.startswith("_impl.") else getattr(d, name)


@pytest.mark.parametrize("make", [strand_model, general_model], ids=["strand", "general"])
def test_stages_equal_mjx(make):
    mj = make()
    m = mjx.put_model(mj)
    assert SM.supported(m)
    rng = np.random.default_rng(0)
    d = mjx.make_data(m).replace(qpos=jnp.asarray(rng.uniform(-1, 1, m.nq) * 0.05, jnp.float32),
                                 qvel=jnp.asarray(rng.uniform(-1, 1, m.nv), jnp.float32))
    ours, ref = jax.jit(_stages)(m, d)
    for stage, (a, b, names) in enumerate(zip(ours, ref, FIELDS)):
        for name in names:
            x, y = np.asarray(_get(a, name)), np.asarray(_get(b, name))
            assert x.shape == y.shape, (stage, name)
            scale = float(np.abs(y).max(initial=1e-30))
            np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6 * scale, err_msg=f"stage {stage}: {name}")
    # the stages leave every other field as MJX's input had it (qpos of slide/hinge joints included)
    np.testing.assert_array_equal(np.asarray(ours[0].qpos), np.asarray(d.qpos))


def test_layouts_outside_the_chain_are_refused():
    assert SM.supported(mjx.put_model(strand_model()))
    nested = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body><joint type="hinge"/><joint type="slide"/><joint type="slide"/>'
        '<geom size="0.01" mass="1"/><body><joint type="hinge"/><joint type="slide"/><joint type="slide"/>'
        '<geom size="0.01" mass="1"/></body></body></worldbody></mujoco>')
    mixed = mujoco.MjModel.from_xml_string(GENERAL.format(
        '<body><joint type="hinge"/><joint type="slide"/><joint type="slide"/><geom size="0.01" mass="1"/></body>'
        '<body><joint type="slide"/><joint type="hinge"/><joint type="slide"/><geom size="0.01" mass="1"/></body>'))
    free = mujoco.MjModel.from_xml_string(GENERAL.format('<body><freejoint/><geom size="0.01" mass="1"/></body>'))
    two = mujoco.MjModel.from_xml_string(GENERAL.format(
        '<body><joint type="hinge"/><joint type="slide"/><geom size="0.01" mass="1"/></body>'))
    for mj in (nested, mixed, free, two):
        assert not SM.supported(mjx.put_model(mj))
        assert SM.stages(mjx.put_model(mj)) is P.smooth
    assert SM.stages(mjx.put_model(strand_model())) is SM
