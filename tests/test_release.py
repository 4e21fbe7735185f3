"""The nozzle's release and dwell as the env and the simulated rig take them: the env's release
delay is the physics' (`sim.settle(release_s)`), a dwell after a chosen move holds the tip without
extruding, bad settings are refused by name, and the rig holds the tip for its `release_s` after
the last extruding move before it lets go."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fp_jax import sim
from fp_jax.task import curves, env as env_lib

CURVE = curves.straight_line(end=(0.004, 0.012))
SMALL = dict(curve=CURVE, n_steps=3, settle_s=1.0, correction_m=5e-4, v_min_frac=0.9)


def test_bad_release_and_dwell_are_refused():
    with pytest.raises(ValueError, match="release_s"):
        env_lib.PrintEnv(**SMALL, release_s=2.0)  # above settle_s
    with pytest.raises(ValueError, match="release_s"):
        env_lib.PrintEnv(**SMALL, release_s=float("nan"))
    with pytest.raises(ValueError, match="dwell_s"):
        env_lib.PrintEnv(**SMALL, dwell_s=(0.1, 0.2))  # not n_steps long
    with pytest.raises(ValueError, match="dwell_s"):
        env_lib.PrintEnv(**SMALL, dwell_s=(0.0, -0.1, 0.0))
    e = env_lib.PrintEnv(**SMALL, release_s=0.5)
    with pytest.raises(ValueError, match="release_s"):
        e.make_params(release_s=3.0)


@pytest.fixture(scope="module")
def episodes():
    """The feedforward episode, released at once / held through the settle, with a 0.3 s dwell
    after the first move (both in one vmapped program over the release delay)."""
    e = env_lib.PrintEnv(**SMALL, dwell_s=(0.3, 0.0, 0.0))
    p0 = e.make_params()
    params = jax.tree_util.tree_map(lambda *x: jnp.stack(x), p0, p0.replace(release_s=jnp.float32(1.0)))

    @jax.jit
    @jax.vmap
    def run(params):
        def move(st, _):  # one traced env step for all moves (one compiled substep)
            st = e.step(st, e.feedforward(st))
            return st, st.strand

        s3, strands = jax.lax.scan(move, e.reset(jax.random.PRNGKey(0), params), None, length=e.n_steps)
        return jax.tree_util.tree_map(lambda x: x[0], strands), s3

    return e, p0, jax.device_get(run(params))


def test_env_release_and_dwell(episodes):
    """A dwell adds its time without extruding; the release delay is the physics' own: the held
    strand's end stays at the nozzle, the one let go at once droops, and the env's final strand is
    `sim.settle` with that delay."""
    e, p0, (s1, s3) = episodes
    move_s = float(np.linalg.norm(np.asarray(p0.points[1] - p0.points[0]))) / e.ve
    np.testing.assert_allclose(np.asarray(s1.time), move_s + 0.3, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(s1.extruded_mass), float(p0.pla.density * p0.pla.nozzle_area) * e.ve * move_s,
                               rtol=1e-3)
    assert np.asarray(s1.holding).all()
    tip = np.asarray(s3.info["nodes"])[np.arange(2), np.asarray(s3.strand.n_active)]
    end = np.asarray(p0.points[-1])
    droop = np.linalg.norm(tip - end, axis=-1)
    assert not bool(s3.strand.holding[0]) and bool(s3.strand.holding[1])
    assert droop[1] < 5e-5 and droop[0] > 3 * droop[1], droop
    assert not np.asarray(s3.info["diverged"]).any()


def test_sim_rig_holds_the_tip_for_its_release_delay():
    """The rig's `wait` holds the tip for the first release_s s after the last extruding move,
    then lets go; released at once, the same print droops more."""
    from fp_jax.hardware.sim_rig import SimRig

    cfg = sim.SimConfig(n_segments=8, segment_length=2e-3, substeps=200)
    pla = sim.PLA(extrusion_speed=0.01, h_conv=150.0)
    tips = {}
    for release in (0.0, 0.8):
        rig = SimRig(cfg, pla, release_s=release, home_xz=(0.0, 0.0))
        rig.extruder.heat(210.0)
        rig.extruder.extrude(0.01)
        for x, z in ((0.002, 0.004), (0.004, 0.008)):
            rig.arm.move_to(x, z, 0.01)
        rig.extruder.extrude(0.0)
        rig.wait(0.5)
        assert bool(rig.state.holding) == (release > 0.5)
        rig.wait(0.5)  # 1 s after the last move: released either way
        assert not bool(rig.state.holding)
        s = rig.state
        chex.assert_tree_all_finite(s.data.qpos)
        tips[release] = np.asarray(sim.centre_line(rig.sim, s))[int(s.n_active)]
        rig.close()
    end = np.array([0.004, 0.008])
    assert np.linalg.norm(tips[0.0] - end) > np.linalg.norm(tips[0.8] - end), tips
    with pytest.raises(ValueError, match="release_s"):
        SimRig(cfg, pla, release_s=-1.0)


def test_replay_ends_on_the_env_strand(episodes):
    """`report.video.trace_print` replays the same substeps as `PrintEnv.step` (moves at their own
    count, the dwell, the settle): its last frame is the env's settled strand and its clock runs
    through the dwell. Through the ahead-of-time program (`video.replay_program`, as the
    experiments compile it beside the training; the jitted default is
    tests/test_tasks_progress_report.py's)."""
    from fp_jax.report import video

    e, p0, (_, s3) = episodes
    replay = video.replay_program(e, p0)
    times, nodes, radius, mask, nozzle = video.trace_print(e, p0, p0.feedforward, replay)  # released at once
    np.testing.assert_allclose(nodes[-1], np.asarray(s3.info["nodes"])[0], atol=1e-6)
    np.testing.assert_array_equal(mask[-1], np.asarray(s3.info["mask"])[0])
    np.testing.assert_allclose(times[-1], float(s3.strand.time[0]), rtol=1e-4)
    assert times[-1] > 0.3 + e.settle_s
    assert np.all(np.diff(times) > 0)
