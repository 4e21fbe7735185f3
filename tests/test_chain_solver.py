"""The block-tridiagonal chain solver (issue 2: cost per step at most linear in N) equals MJX.

1. `tridiag_solve` (both methods) equals a dense solve on random SPD block-tridiagonal systems,
   and its custom VJP equals autodiff through the dense solve; `blocks` equals the dense einsum.
2. `chain_solver.step` equals `mjx.step` on the real strand after one substep (qacc, qpos, qvel,
   constraint forces) in a state with bed contacts pressed in, the nozzle hold active and a
   hot-to-cold temperature profile, and after a short print (centre line vs the strand radius).
3. `jax.grad` of a centre-line scalar through the short print with the chain solver is finite
   and nonzero (its agreement with central differences is `tests/test_filament_grad.py`, which
   runs on the default solver, the chain; an MJX-gradient comparison here measured <= 4.4e-3 of
   the largest entry but cost a second gradient compile, ~2 min on a cold 2-core CI machine).
4. Non-chain models are refused with a ValueError that names the problem.

Compiled programs are shared through module-scoped fixtures (N = 8, 3 commands of 32 substeps):
one jax.value_and_grad program (chain) and one forward program (mjx) give every strand number.
"""

import dataclasses

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from fp_jax import chain_solver as C
from fp_jax import filament as F

N = 8
L_SEG = 1.5e-3  # m
SUBSTEPS = 32
VE = 0.01  # m/s
N_PRE = 4  # cold segments already printed, lying on the bed
PRESS = 2e-6  # m, the pre-printed strand starts pressed this far into the bed (contacts engaged)
LEAN = 0.5  # rad from vertical, direction of the short print
MOVE = 0.6e-3  # m per command: dt = MOVE / VE / SUBSTEPS = 1.9 ms <= dt_max; a segment per 2.5 commands
N_CMD = 3
W = np.array([1.0, 0.5])  # scalar = sum over centre-line nodes of x + 0.5 z (m)
DIR = np.array([np.sin(LEAN), np.cos(LEAN)])


def random_system(key, n, b=3, rows_per_body=4):
    """A random SPD block-tridiagonal system built like the Newton Hessian: D_reg + J^T W J with
    rows touching one body or two neighbours. Returns (rows (r, n, b), w (r,), diag, upper, rhs)."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    r = rows_per_body * n
    body = jnp.arange(r) % n
    two = jax.random.bernoulli(k4, 0.5, (r,))
    idx = jnp.arange(n)[None]
    mask = (idx == body[:, None]) | (two[:, None] & (idx == body[:, None] + 1))
    rows = jax.random.normal(k1, (r, n, b)) * mask[..., None]
    w = jnp.exp(jax.random.normal(k2, (r,)))
    diag, upper = C.blocks_dense(rows, w)
    diag = diag + 0.1 * jnp.eye(b)
    rhs = jax.random.normal(k3, (n, b))
    return rows, w, diag, upper, rhs


def dense(diag, upper):
    n, b = diag.shape[0], diag.shape[1]
    h = np.zeros((n * b, n * b))
    for i in range(n):
        h[i * b:(i + 1) * b, i * b:(i + 1) * b] = diag[i]
        if i + 1 < n:
            h[i * b:(i + 1) * b, (i + 1) * b:(i + 2) * b] = upper[i]
            h[(i + 1) * b:(i + 2) * b, i * b:(i + 1) * b] = np.asarray(upper[i]).T
    return h


def dense_jnp(diag, upper):
    """The dense (N b, N b) matrix of the blocks, differentiable (one scatter)."""
    n, b = diag.shape[0], diag.shape[1]
    i, a, c = np.meshgrid(np.arange(n), np.arange(b), np.arange(b), indexing="ij")
    h = jnp.zeros((n * b, n * b)).at[b * i + a, b * i + c].set(diag)
    iu, au, cu = i[:-1], a[:-1], c[:-1]
    h = h.at[b * iu + au, b * iu + b + cu].set(upper)
    return h.at[b * iu + b + cu, b * iu + au].set(upper)


_SOLVE = {m: jax.jit(lambda d, u, r, m=m: C.tridiag_solve(d, u, r, m)) for m in C.METHODS}


@pytest.mark.parametrize("method,n", [("pcr", 1), ("pcr", 5), ("pcr", 13), ("scan", 13)])
def test_tridiag_solve_matches_dense(method, n):
    """Random SPD systems, N not a power of two included; (N, 3) and (N, 3, k) right-hand sides."""
    _, _, diag, upper, rhs = random_system(jax.random.PRNGKey(n), n)
    h = dense(np.asarray(diag, np.float64), np.asarray(upper, np.float64))
    rhs2 = jnp.stack([rhs, jnp.roll(rhs, 1, 0)], -1)  # two right-hand sides
    x_ref = np.linalg.solve(h, np.asarray(rhs2, np.float64).reshape(n * 3, 2)).reshape(n, 3, 2)
    x = _SOLVE[method](diag, upper, rhs2)
    chex.assert_shape(x, (n, 3, 2))
    chex.assert_type(x, jnp.float32)
    err = np.max(np.abs(np.asarray(x) - x_ref)) / np.max(np.abs(x_ref))
    assert err < 2e-5, err  # float32, cond(H) <= ~1e3 here: measured <= 4e-6


def test_tridiag_vjp_and_blocks_match_dense():
    n = 6
    rows, w, diag, upper, rhs = random_system(jax.random.PRNGKey(7), n)
    c = jax.random.normal(jax.random.PRNGKey(8), (n, 3))

    def f_chain(d, u, r):
        return jnp.sum(c * C.tridiag_solve(d, u, r))

    def f_dense(d, u, r):
        return jnp.sum(c.reshape(-1) * jnp.linalg.solve(dense_jnp(C._sym(d), u), r.reshape(-1)))

    g_chain = jax.jit(jax.grad(f_chain, argnums=(0, 1, 2)))(diag, upper, rhs)
    g_dense = jax.jit(jax.grad(f_dense, argnums=(0, 1, 2)))(diag, upper, rhs)
    for a, b in zip(g_chain, g_dense):
        chex.assert_equal_shape([a, b])
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=2e-5 * float(jnp.max(jnp.abs(b))))
    # compact gather/scatter blocks == dense einsum blocks (rows touch <= 2 neighbouring bodies)
    bd, bu = jax.jit(C.blocks)(rows, w)
    rd, ru = C.blocks_dense(rows, w)
    chex.assert_shape([bd, bu], [(n, 3, 3), (n - 1, 3, 3)])
    np.testing.assert_allclose(np.asarray(bd), np.asarray(rd), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(bu), np.asarray(ru), rtol=1e-5, atol=1e-5)


def test_tridiag_bad_shapes_raise():
    d, u, r = jnp.tile(jnp.eye(3), (4, 1, 1)), jnp.zeros((3, 3, 3)), jnp.ones((4, 3))
    with pytest.raises(ValueError, match="upper must have shape"):
        C.tridiag_solve(d, u[:2], r)
    with pytest.raises(ValueError, match="rhs must have shape"):
        C.tridiag_solve(d, u, jnp.ones((5, 3)))
    with pytest.raises(ValueError, match="diag must have shape"):
        C.tridiag_solve(d[:, :2], u, r)
    with pytest.raises(ValueError, match="method"):
        C.tridiag_solve(d, u, r, method="lu")


def test_non_chain_models_raise():
    cfg = F.SimConfig(n_segments=3)
    C.validate(F.build(cfg).mjx_model)  # the strand is a chain
    cases = {
        "integrator must be implicitfast": lambda m: setattr(m.opt, "integrator", int(mujoco.mjtIntegrator.mjINT_EULER)),
        "solver must be Newton": lambda m: setattr(m.opt, "solver", int(mujoco.mjtSolver.mjSOL_CG)),
        "cone must be pyramidal": lambda m: setattr(m.opt, "cone", int(mujoco.mjtCone.mjCONE_ELLIPTIC)),
    }
    for msg, change in cases.items():
        m = F.mj_model(cfg)
        change(m)
        with pytest.raises(ValueError, match=msg):
            C.validate(mjx.put_model(m))
    nested = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body><joint type="slide"/><joint type="slide" axis="0 0 1"/><joint/>'
        '<geom size=".1"/><body><joint type="slide"/><joint type="slide" axis="0 0 1"/><joint/>'
        '<geom size=".1"/></body></body></worldbody></mujoco>')
    with pytest.raises(ValueError, match="child of the world"):
        C.validate(nested)
    two_dofs = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body><joint type="slide"/><joint type="slide" axis="0 0 1"/>'
        '<geom size=".1"/></body></worldbody></mujoco>')
    with pytest.raises(ValueError, match="multiple of 3"):
        C.validate(two_dofs)
    far = F.mj_model(cfg)  # a connect between segments 0 and 2 (not neighbours)
    far.eq_obj2id[1] = 3
    with pytest.raises(ValueError, match="non-neighbour"):
        C.validate(far)
    with pytest.raises(ValueError, match="SimConfig.solver"):
        C.physics_step("dense")


# ----------------------------------------------------------------------------------------------
# the real strand
# ----------------------------------------------------------------------------------------------


def _sims():
    cfg = F.SimConfig(n_segments=N, segment_length=L_SEG, substeps=SUBSTEPS, solver="chain")
    return F.build(cfg), F.build(dataclasses.replace(cfg, solver="mjx"))


def _mid_print(sim, pla):
    """N_PRE segments pressed into the bed, cold (45 C, glassy) to hot (100 C, rubbery; T_g = 60 C),
    the nozzle holding the end."""
    s = F.straight_strand(sim, pla, jnp.array([0.0, -PRESS]), 0.0, N_PRE, 45.0)
    temp = jnp.concatenate([jnp.linspace(45.0, 100.0, N_PRE), jnp.full(N - N_PRE, 210.0)])
    return s.replace(temperature=temp, hold_point=s.nozzle, holding=jnp.bool_(True))


def _commands(p0):
    """(N_CMD, 3) commands: a straight line at LEAN from vertical from p0 (m), at VE (m/s)."""
    k = np.arange(1, N_CMD + 1)
    return np.concatenate([p0 + MOVE * k[:, None] * DIR[None], np.full((N_CMD, 1), VE)], -1).astype(np.float32)


def _scalar(sim, state):
    return jnp.sum(F.centre_line(sim, state) * W)


@pytest.fixture(scope="module")
def strand():
    sim_c, sim_m = _sims()
    pla = F.PLA(extrusion_speed=VE)
    s0 = _mid_print(sim_m, pla)
    return sim_c, sim_m, pla, s0


def _run(sim, pla, s0, cmds):
    """Scalar after the short print from s0, and (one substep from s0, the print's end) as aux."""
    s1 = F._substep(sim, pla, s0, s0.nozzle + jnp.array([1e-5, 2e-5]), jnp.float32(2e-3),
                    jnp.bool_(True), jnp.bool_(True))
    s_end = F.print_path(sim, pla, s0, cmds)
    one = {"qacc": s1.data.qacc, "qvel": s1.data.qvel, "qpos": s1.data.qpos,
           "efc_force": s1.data._impl.efc_force, "eq_active": s1.data.eq_active,
           "temperature": s1.temperature, "n_active": s1.n_active}
    end = {"centre_line": F.centre_line(sim, s_end), "n_active": s_end.n_active, "max_gap": s_end.max_gap}
    return _scalar(sim, s_end), (one, end)


@pytest.fixture(scope="module")
def runs(strand):
    """Both solvers, one program each: jax.value_and_grad of `_run` w.r.t. the commands for the
    chain (the forward results come with the gradient), the forward `_run` for MJX."""
    sim_c, sim_m, pla, s0 = strand
    cmds = jnp.asarray(_commands(np.asarray(s0.nozzle)))
    vg = jax.jit(jax.value_and_grad(_run, argnums=3, has_aux=True))
    (v, (one, end)), grad = jax.device_get(vg(sim_c, pla, s0, cmds))
    out = {"chain": (v, one, end, grad)}
    v, (one, end) = jax.device_get(jax.jit(_run)(sim_m, pla, s0, cmds))
    out["mjx"] = (v, one, end, None)
    out["pla"] = pla
    return out


def test_one_substep_matches_mjx(runs):
    _, ref, _, _ = runs["mjx"]
    _, got, _, _ = runs["chain"]
    # the state exercises every coupling: bed pin, neighbour connects, nozzle hold, contacts
    n_act = int(ref["n_active"])
    eq = np.asarray(ref["eq_active"])
    assert eq[0] and eq[1:n_act].all() and eq[N + n_act - 1]
    contact_force = np.asarray(ref["efc_force"])[3 * eq.size:]
    assert np.sum(contact_force > 0) >= 4 * N_PRE, "bed contacts must carry load in this state"
    temps = np.asarray(ref["temperature"][:n_act])
    assert temps.min() < 50.0 and temps.max() > 95.0
    for k in ("qacc", "qvel", "qpos", "efc_force"):
        a, b = np.asarray(ref[k]), np.asarray(got[k])
        chex.assert_equal_shape([a, b])
        chex.assert_type(b, np.float32)
        assert np.all(np.isfinite(b))
        rel = np.max(np.abs(a - b)) / np.max(np.abs(a))
        assert rel < 1e-5, (k, rel)


def test_short_print_centre_line_matches_mjx(runs):
    _, _, end_c, _ = runs["chain"]
    _, _, end_m, _ = runs["mjx"]
    cl_c, cl_m = np.asarray(end_c["centre_line"]), np.asarray(end_m["centre_line"])
    chex.assert_shape(cl_c, (N + 1, 2))
    assert int(end_c["n_active"]) == int(end_m["n_active"]) > N_PRE  # segments were emitted
    assert np.all(np.isfinite(cl_c))
    err = np.max(np.abs(cl_c - cl_m))
    assert err < 0.01 * float(runs["pla"].nozzle_radius), err  # measured ~1e-7 m vs r = 0.4 mm
    assert abs(float(end_c["max_gap"]) - float(end_m["max_gap"])) < 1e-6


def test_chain_gradient_finite_and_value_matches_mjx(runs):
    v_c, _, _, g_c = runs["chain"]
    v_m, _, _, _ = runs["mjx"]
    chex.assert_shape(g_c, (N_CMD, 3))
    chex.assert_type(g_c, np.float32)
    assert np.all(np.isfinite(g_c))
    # every target moves the printed strand; the scalar is sum(x + 0.5 z) over nodes, so a target
    # that moves nodes along the print direction changes it with a magnitude of order 1
    assert np.abs(g_c[:, :2]).max() > 0.1 and np.all(np.abs(g_c[:, :2]).max(1) > 0)
    assert abs(float(v_c) - float(v_m)) < 1e-4 * abs(float(v_m))
    print("chain grad", g_c.tolist())
