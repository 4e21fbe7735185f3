"""Gradients through the MJX strand model: finite, and equal to finite differences.

Reverse-mode derivatives of the final centre line with respect to the nozzle commands (targets
and speeds) and to material parameters, over one control step (24 substeps) and over three steps
plus a free settle (152 substeps), for a small strand (N = 8) that already has segments, inactive
(parked) segments and a segment emitted inside the differentiated horizon.

One `jax.jacrev` of a 2-vector [after step 1, after 3 steps + settle] and one vmapped forward
batch of +-eps perturbations (five step sizes each) are compiled once per module (module-scoped
fixture); the horizon and its settle are one `filament.Schedule`, so each program holds one
traced substep.

Directional derivatives along the target are taken perpendicular to the motion, so that the
nozzle's path length (which decides *when* a segment is emitted, a discrete event with no
derivative) changes only to second order and the central differences do not straddle an event.
"""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fp_jax import sim as F

N = 8
L_SEG = 1.5e-3  # m
SUBSTEPS = 24
VE = 0.01  # m/s
MOVE = 0.55e-3  # m per command: dt = MOVE / VE / SUBSTEPS = 2.3 ms <= dt_max
LEAN = 0.7  # rad from vertical
N_PRE = 8  # commands printed before the differentiated horizon (2 segments, 1.4 mm pending path)
H = 3  # differentiated commands; a segment is emitted in the first and in the third
SETTLE_S = 0.2  # s, free settle after the horizon (nozzle released, no extrusion)
# Central differences are taken at FD_SCALES times each perturbation and their median is kept: the
# long-horizon map has kinks (a contact or an active-set switch of the one-iteration solve) within
# 1 % of some parameters, and one central difference that straddles a kink can be off by 40 %
# (measured for viscosity at +0.5 %) where the others agree with the gradient to 0.2 %.
FD_SCALES = (0.25, 0.5, 1.0, 2.0, 4.0)
W = np.array([1.0, 0.5])  # the scalar: sum over centre-line nodes of x + 0.5 z (m)

DIR = np.array([np.sin(LEAN), np.cos(LEAN)])
PERP = np.array([np.cos(LEAN), -np.sin(LEAN)])  # perpendicular to the motion (towards the sag side)
MATERIAL = ("air_speed", "viscosity_extrude", "t_extrude", "modulus_rubber", "modulus_glass")


def commands(k0, k1):
    """Commands k0..k1-1 of a straight leaning line at VE: (k1-k0, 3) of target (m), speed (m/s)."""
    k = np.arange(k0, k1) + 1
    return np.concatenate([MOVE * k[:, None] * DIR[None], np.full((k1 - k0, 1), VE)], -1).astype(np.float32)


def pla_with(**kw):
    return F.PLA(extrusion_speed=VE, **kw)


def outputs(sim, c, pla, s):
    """[scalar after the first command, scalar after all commands and the settle] (m), and
    (segments after the first command, dt_exceeded at the end) as aux."""
    # The horizon and the settle are one schedule: one scan, the substep traced (and compiled) once.
    sched = F.path_schedule(sim, s.nozzle, c, SETTLE_S)
    scalar = lambda st: (jnp.sum(F.centre_line(sim, st) * W), st.n_active)  # noqa: E731
    s_end, (trace, n_active) = F.run_schedule(sim, pla, s, sched, observe=scalar)
    k1 = sim.cfg.substeps - 1  # the last substep of the first command
    out = jnp.stack([trace[k1], jnp.sum(F.centre_line(sim, s_end) * W)])
    return out, (n_active[k1], s_end.dt_exceeded)


def _cases(pla):
    """Perturbations (d_cmds (H, 3), {material: eps}): targets perpendicular to the motion (m),
    speeds (m/s) of the first and last command, then 1% of each material parameter."""
    cases = []
    for k in range(H):
        dc = np.zeros((H, 3), np.float32)
        dc[k, :2] = 2e-5 * PERP
        cases.append((dc, {}))
    for k in (0, H - 1):
        dc = np.zeros((H, 3), np.float32)
        dc[k, 2] = 5e-4
        cases.append((dc, {}))
    zero = np.zeros((H, 3), np.float32)
    cases += [(zero, {n: 0.01 * getattr(pla, n)}) for n in MATERIAL[:4]]
    return cases


@pytest.fixture(scope="module")
def setup():
    """Pre-printed state, the Jacobian of `outputs` and central differences of all `_cases`."""
    sim = F.build(F.SimConfig(n_segments=N, segment_length=L_SEG, substeps=SUBSTEPS))
    pla = pla_with()
    pre = jax.jit(lambda sim_, pla_, c: F.print_path(sim_, pla_, F.init(sim_, pla_, jnp.zeros(2)), c))(
        sim, pla, commands(0, N_PRE)
    )
    cmds = jnp.asarray(commands(N_PRE, N_PRE + H))
    jac, aux = jax.jit(jax.jacrev(outputs, argnums=(1, 2), has_aux=True))(sim, cmds, pla, pre)
    cases = _cases(pla)
    cs, plas = [], []
    for dc, dp in cases:
        for scale in FD_SCALES:
            for sgn in (scale, -scale):
                cs.append(np.asarray(cmds) + sgn * dc)
                plas.append(pla_with(**{k: getattr(pla, k) + sgn * v for k, v in dp.items()}))
    plas = jax.tree_util.tree_map(lambda *x: jnp.asarray(np.array(x, np.float32)), *plas)
    vals, _ = jax.jit(jax.vmap(outputs, in_axes=(None, 0, 0, None)))(sim, jnp.asarray(np.stack(cs)), plas, pre)
    vals = np.asarray(vals).reshape(len(cases), len(FD_SCALES), 2, 2)  # case, scale, sign, output
    central = (vals[:, :, 0] - vals[:, :, 1]) / (2.0 * np.asarray(FD_SCALES)[None, :, None])
    fd = list(np.median(central, axis=1))  # per (dc, dp), not per unit
    g_cmd, g_pla = jac
    pred = [np.einsum("ohc,hc->o", np.asarray(g_cmd), dc)
            + sum(np.asarray(getattr(g_pla, k)) * v for k, v in dp.items()) for dc, dp in cases]
    return {"sim": sim, "pla": pla, "pre": pre, "cmds": cmds, "jac": jac, "aux": aux, "cases": cases,
            "fd": fd, "pred": pred}


def test_preconditions(setup):
    """The horizon starts with segments and parked segments, emits inside it; dt <= dt_max."""
    n1, dt_exceeded = setup["aux"]
    assert 0 < int(setup["pre"].n_active) < N
    assert int(n1) == int(setup["pre"].n_active) + 1
    assert not bool(dt_exceeded)


def test_gradients_finite_and_shaped(setup):
    g_cmd, g_pla = setup["jac"]
    chex.assert_shape(g_cmd, (2,) + setup["cmds"].shape)
    chex.assert_type(g_cmd, jnp.float32)
    chex.assert_tree_all_finite((g_cmd, g_pla))
    chex.assert_shape(g_pla.air_speed, (2,))
    assert np.abs(np.asarray(g_cmd[0, 0, :2])).max() > 0.1  # the first target places the new segment
    for name in MATERIAL:  # E_glass: finite, ~0 for a hot strand (not compared with differences)
        assert np.isfinite(np.asarray(getattr(g_pla, name))).all(), name
    for name in MATERIAL[:4]:
        assert float(getattr(g_pla, name)[1]) != 0.0, name


def test_one_step_matches_central_differences(setup):
    """Over one control step (24 substeps, one emission) reverse mode equals central differences
    to 1% for the target; the step's own speed only moves the scalar through dt (cooling,
    extruded mass) and is compared on the long horizon."""
    pred, fd = setup["pred"][0][0], setup["fd"][0][0]
    print(f"one step, target 1: grad {pred: .4e}  central diff {fd: .4e}")
    assert abs(fd) > 1e-7  # resolved far above float32 round-off of the scalar (~2e-9)
    np.testing.assert_allclose(pred, fd, rtol=0.01)
    for k in (1, 2):  # later commands cannot act before they run
        assert setup["pred"][k][0] == 0.0 and setup["fd"][k][0] == 0.0


def test_long_horizon_matches_central_differences(setup):
    """Three steps + 0.2 s settle (152 substeps): commands and material parameters against the
    median central differences (FD_SCALES), to 15 %. Measured disagreement (2-core CPU,
    float32, chain solver with compressed rows): targets <= 0.2 %, speeds 3-9 %, h_conv 0.7 %,
    viscosity 1.9 %, t_extrude 0.5 %, E_rubber 0.3 %; the central differences in the speeds move
    by 10 % with round-off-level changes of the forward map (kinks of the contact solve)."""
    names = ["target 1", "target 2", "target 3", "speed 1", "speed 3"] + list(MATERIAL[:4])
    for name, p, f in zip(names, setup["pred"], setup["fd"]):
        print(f"{name:18s} grad {p[1]: .4e}  central diff {f[1]: .4e}")
    for name, p, f in zip(names, setup["pred"], setup["fd"]):
        assert abs(f[1]) > 3e-8, name  # well above float32 round-off
        np.testing.assert_allclose(p[1], f[1], rtol=0.15, err_msg=name)
