"""`experiments.hardware --method`: the held-out evaluation's open-loop methods print on the rig
through the same entry point as the DDPG loop (the simulated rig here), one print per episode,
with metrics.json written after every print; settings that belong to the DDPG loop, an unknown
method and a refused heater set point are errors before the rig moves. (The whole command,
`python -m experiments.hardware --method ilc`, runs the same `run_method` on the task's env.)"""

import json

import numpy as np
import pytest

from experiments import hardware, plan_rig
from fp_jax.hardware import sim_rig
from fp_jax.task import curves
from fp_jax.task import env as env_lib


def _short_line():
    """tests/test_plan_rig.py's env: a short line, 3 moves, a 1 s settle."""
    return env_lib.PrintEnv(curve=curves.straight_line(end=(0.004, 0.012)), n_steps=3, settle_s=1.0,
                            correction_m=5e-4, v_min_frac=0.9)


@pytest.fixture(scope="module")
def ilc_run(tmp_path_factory):
    """ILC for two prints on the simulated rig (its own plant, unseen by the method) through
    `hardware.run_method`, on the short line of tests/test_plan_rig.py (the same rig programs)."""
    out = tmp_path_factory.mktemp("hw_ilc")
    ns = hardware.HardwareConfig(method="ilc", episodes=2, n_steps=3, settle_s=1.0, out=str(out)).check()
    env = _short_line()
    rig = plan_rig.sim_rig(env, sim_rig.rig_pla(env.ve))
    try:
        prints = hardware.run_method(ns, hardware.make_config(ns), env, rig, log=lambda s: None)
    finally:
        rig.close()
    return prints, out


def test_ilc_prints_on_the_simulated_rig_and_moves_its_targets(ilc_run):
    prints, out = ilc_run
    m = json.loads((out / "metrics.json").read_text())
    assert m["method"] == "ilc" and m["rig_plant"] == "rig" and m["prints"] == prints and len(prints) == 2
    first, second = m["prints"]
    for p in (first, second):
        assert not p["diverged"]
        assert np.isfinite([p["dev_mean_mm"], p["dev_max_mm"], p["reward_final"], p["seen_error_mean_mm"]]).all()
        assert np.asarray(p["actions"]).shape == (3, 3)
    # print 1 is the feedforward print; ILC moves the targets by half the settled error the camera
    # saw (measured: 0.10 mm on this short line, whose settled strand is 0.20 mm off), and the
    # second print settles closer (0.12 mm)
    moved = np.abs(np.asarray(second["actions"])[:, :2] - np.asarray(first["actions"])[:, :2]).max()
    assert moved > 3e-5, f"ILC moved the targets by only {moved * 1e3:.3f} mm"
    assert second["dev_mean_mm"] < 0.8 * first["dev_mean_mm"]
    assert (out / "prints.png").stat().st_size > 0


@pytest.mark.parametrize("argv, message", [
    (["--method", "ilc", "--resume"], "belong to --method ddpg"),
    (["--method", "feedforward", "--load-policy", "runs/x/policy"], "belong to --method ddpg"),
    (["--method", "sac"], "--method must be one of"),
])
def test_settings_of_the_ddpg_loop_or_unknown_methods_are_refused(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        hardware.main(argv)
    assert e.value.code == 2
    assert message in capsys.readouterr().err


def test_a_heater_set_point_outside_the_limits_is_refused_before_the_rig_moves(tmp_path, capsys):
    rc = hardware.main(["--method", "feedforward", "--episodes", "1", "--n-steps", "3", "--temp", "400",
                        "--out", str(tmp_path)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "refused before the first move" in err
    assert not (tmp_path / "metrics.json").exists()


def test_every_open_loop_method_is_one_of_the_evaluations():
    from experiments.evaluate import LEARNERS, PROTOCOL_METHODS

    assert set(hardware.OPEN_LOOP_METHODS) <= set(LEARNERS) | set(PROTOCOL_METHODS)
    assert "ddpg" in LEARNERS and "ddpg" not in hardware.OPEN_LOOP_METHODS  # DDPG is the loop's own


def test_a_failure_mid_run_keeps_the_prints_made(tmp_path, monkeypatch):
    """The camera fails at print 2's empty-scene frame: the rig is stopped, the error propagates
    and metrics.json holds print 1."""
    take, calls = plan_rig.rig_steps.background_frame, []

    def failing(*args, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise plan_rig.CameraError("camera frame unusable: blank frame (injected)")
        return take(*args, **kw)

    monkeypatch.setattr(plan_rig.rig_steps, "background_frame", failing)
    ns = hardware.HardwareConfig(method="feedforward", episodes=2, n_steps=3, settle_s=1.0, out=str(tmp_path)).check()
    env = _short_line()
    rig = plan_rig.sim_rig(env, sim_rig.rig_pla(env.ve))
    try:
        with pytest.raises(plan_rig.CameraError, match="injected"):
            hardware.run_method(ns, hardware.make_config(ns), env, rig, log=lambda s: None)
    finally:
        rig.close()
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert len(m["prints"]) == 1 and np.isfinite(m["prints"][0]["dev_mean_mm"])
