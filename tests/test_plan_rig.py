"""The rig printer of `experiments.plan` (`experiments.plan_rig.RigPrinter`) on the simulated rig:
a print repeated on the same rig reads the same camera states as the first, because the empty-scene
background frame is taken after the bed is cleared (a background that still shows the last print
would remove the new strand wherever it retraces the old one)."""

import chex
import numpy as np
import pytest

from experiments import plan_rig
from fp_jax import sim
from fp_jax.learn.plan_method import open_loop
from fp_jax.task import curves
from fp_jax.task import env as env_lib


@pytest.fixture(scope="module")
def env():
    return env_lib.PrintEnv(curve=curves.straight_line(end=(0.004, 0.012)), n_steps=3, settle_s=1.0,
                            correction_m=5e-4, v_min_frac=0.9)


@pytest.fixture(scope="module")
def printed(env):
    """(printer, the background frames it took, [record of print 1, record of print 2]) of the
    feedforward print made twice on one simulated rig."""
    pla = sim.PLA(extrusion_speed=env.ve)
    rig = plan_rig.sim_rig(env, pla)
    printer = plan_rig.RigPrinter(rig, env, pla, budget=2)
    backgrounds = []
    take = plan_rig.rig_steps.background_frame

    def spy(*args, **kw):
        frame = take(*args, **kw)
        backgrounds.append(np.asarray(frame).copy())
        return frame

    plan_rig.rig_steps.background_frame = spy
    try:
        ff = np.asarray(printer.params.feedforward)
        records = [printer(open_loop, ff), printer(open_loop, ff)]
    finally:
        plan_rig.rig_steps.background_frame = take
        rig.close()
    return printer, backgrounds, records


def test_repeated_print_reads_the_same_states(printed):
    _, _, (first, second) = printed
    states = np.asarray(first.states)
    assert states.shape[0] == 3 and (states[-1] > 0).sum() > 20  # the strand is seen on many rows
    chex.assert_trees_all_close(np.asarray(second.states), states, atol=0.5)
    chex.assert_trees_all_close(np.asarray(second.corr), np.asarray(first.corr), atol=0.01)
    assert not bool(second.diverged)


def test_background_frame_shows_no_earlier_print(printed):
    _, backgrounds, _ = printed
    assert len(backgrounds) == 2
    # the second print's empty scene is the first's: the bed was cleared before it was taken
    diff = np.abs(backgrounds[1].astype(np.int16) - backgrounds[0].astype(np.int16))
    assert int(diff.max()) <= 12, f"background of print 2 differs from print 1's by up to {diff.max()} grey levels"


def test_print_budget_is_enforced(printed):
    printer, _, _ = printed
    with pytest.raises(RuntimeError, match="print 3 of a budget of 2"):
        printer(open_loop, np.asarray(printer.params.feedforward))
