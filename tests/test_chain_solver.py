"""The chain solver (cost per step linear in N) equals MJX.

1. `tridiag_solve` (both methods; the chain step gives the same substep with either) equals a dense solve on random SPD block-tridiagonal systems,
   and its custom VJP equals autodiff through the dense solve; `blocks` and the compressed
   `Rows` (J x, J^T f, blocks of J^T W J) equal their dense counterparts.
2. On the real strand (bed contacts pressed in, every connect active): the compressed constraint
   rows equal MJX's dense efc_J row for row (and efc_D / efc_aref, the tendon rows ten_J, the
   contact-to-geom layout derived on the host).
3. `chain_solver.step` equals `mjx.step` after one substep (qacc, qpos, qvel, constraint forces)
   in a state with bed contacts, the nozzle hold active and a hot-to-cold temperature profile,
   and after a short print (centre line vs the strand radius).
4. Reverse mode through the compressed rows equals reverse mode through MJX's dense rows (the
   gradient through a whole print with the chain solver, vs central differences, is
   `tests/test_filament_grad.py`, which runs on the default solver, the chain).
5. Non-chain models and constraint rows of unsupported types are refused with a ValueError
   that names the problem.

Compiled programs are shared through one module-scoped fixture (N = 6, one command of 70
substeps in one scan): one program per solver, compiled in parallel, gives every strand number,
the constraint rows and their gradients included.
"""

import concurrent.futures
import dataclasses

import chex
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx
from fp_jax.sim.mjx_private import forward

from fp_jax.sim import chain as C
from fp_jax import sim as F
from fp_jax.sim import mjx_private as P

N = 6
L_SEG = 1.5e-3  # m
SUBSTEPS = 70
VE = 0.01  # m/s
N_PRE = 3  # cold segments already printed, lying on the bed
PRESS = 2e-6  # m, the pre-printed strand starts pressed this far into the bed (contacts engaged)
LEAN = 0.5  # rad from vertical, direction of the short print
MOVE = 1.6e-3  # m, one command: dt = MOVE / VE / SUBSTEPS = 2.3 ms <= dt_max; one segment emitted
W = np.array([1.0, 0.5])  # scalar = sum over centre-line nodes of x + 0.5 z (m)
DIR = np.array([np.sin(LEAN), np.cos(LEAN)])


def random_system(seed, n, b=3, rows_per_body=4):
    """A random SPD block-tridiagonal system built like the Newton Hessian: D_reg + J^T W J with
    rows touching one body (q % n) or it and its neighbour. numpy float32 (no eager JAX compiles).
    Returns (rows (r, n, b), w (r,), diag, upper, rhs)."""
    rng = np.random.default_rng(seed)
    r = rows_per_body * n
    body = np.arange(r) % n
    two = rng.random(r) < 0.5
    idx = np.arange(n)[None]
    mask = (idx == body[:, None]) | (two[:, None] & (idx == body[:, None] + 1))
    rows = (rng.standard_normal((r, n, b)) * mask[..., None]).astype(np.float32)
    w = np.exp(rng.standard_normal(r)).astype(np.float32)
    diag = np.einsum("r,rni,rnj->nij", w, rows, rows) + 0.1 * np.eye(b, dtype=np.float32)
    upper = np.einsum("r,rni,rnj->nij", w, rows[:, :-1], rows[:, 1:])
    rhs = rng.standard_normal((n, b)).astype(np.float32)
    return rows, w, diag.astype(np.float32), upper.astype(np.float32), rhs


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


@pytest.mark.parametrize("method,n", [("pcr", 1), ("pcr", 13), ("scan", 1), ("scan", 2), ("scan", 3), ("scan", 13),
                                      ("scan", 14), ("scan", 29)])
def test_tridiag_solve_matches_dense(method, n):
    """Random SPD systems, N not a power of two included (the scan's odd-even reduction and its two
    lanes, which meet at a middle block, at odd and even N; 29 blocks: two halvings); (N, 3) and (N, 3, k) right-hand sides."""
    _, _, diag, upper, rhs = random_system(n, n)
    h = dense(np.asarray(diag, np.float64), np.asarray(upper, np.float64))
    rhs2 = np.stack([rhs, np.roll(rhs, 1, 0)], -1)  # two right-hand sides
    x_ref = np.linalg.solve(h, np.asarray(rhs2, np.float64).reshape(n * 3, 2)).reshape(n, 3, 2)
    x = _SOLVE[method](diag, upper, rhs2)
    chex.assert_shape(x, (n, 3, 2))
    chex.assert_type(x, jnp.float32)
    err = np.max(np.abs(np.asarray(x) - x_ref)) / np.max(np.abs(x_ref))
    assert err < 2e-5, err  # float32, cond(H) <= ~1e3 here: measured <= 4e-6


def test_tridiag_vjp_and_blocks_match_dense():
    n = 6
    rows, w, diag, upper, rhs = random_system(7, n)
    c = np.random.default_rng(8).standard_normal((n, 3)).astype(np.float32)

    def f_chain(d, u, r):
        return jnp.sum(c * C.tridiag_solve(d, u, r))

    def f_dense(d, u, r):
        return jnp.sum(c.reshape(-1) * jnp.linalg.solve(dense_jnp(C.tridiag._sym(d), u), r.reshape(-1)))

    g_chain = jax.jit(jax.grad(f_chain, argnums=(0, 1, 2)))(diag, upper, rhs)
    g_dense = jax.jit(jax.grad(f_dense, argnums=(0, 1, 2)))(diag, upper, rhs)
    for a, b in zip(g_chain, g_dense):
        chex.assert_equal_shape([a, b])
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=2e-5 * float(jnp.max(jnp.abs(b))))
    # compact gather/scatter blocks == dense einsum blocks (rows touch <= 2 neighbouring bodies)
    bd, bu = jax.jit(C.blocks)(rows, w)
    rd, ru = np.einsum("r,rni,rnj->nij", w, rows, rows), np.einsum("r,rni,rnj->nij", w, rows[:, :-1], rows[:, 1:])
    chex.assert_shape([bd, bu], [(n, 3, 3), (n - 1, 3, 3)])
    np.testing.assert_allclose(np.asarray(bd), np.asarray(rd), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(bu), np.asarray(ru), rtol=1e-5, atol=1e-5)


def test_compressed_rows_match_dense():
    """`Rows` from a dense matrix and its static first-body index: J x, J^T f, the blocks of
    J^T W J and the scatter back equal the dense products (jitted, random rows)."""
    n = 7
    rows, w, _, _, _ = random_system(3, n)
    r = rows.shape[0]
    first = np.minimum(np.arange(r) % n, n - 2)  # the random rows touch bodies q % n and q % n + 1
    dense_j = rows.reshape(r, 3 * n)
    rng = np.random.default_rng(4)
    x, f = rng.standard_normal(3 * n).astype(np.float32), rng.standard_normal(r).astype(np.float32)

    @jax.jit
    def products(dense_j, x, f, w):
        j = C.compress(dense_j, first)
        return j @ x, j.T @ f, j.blocks(w), j.dense()

    jx, jtf, (bd, bu), back = products(dense_j, x, f, w)
    chex.assert_shape([jx, jtf, bd, bu, back], [(r,), (3 * n,), (n, 3, 3), (n - 1, 3, 3), (r, 3 * n)])
    chex.assert_type([jx, jtf, bd], jnp.float32)
    np.testing.assert_array_equal(np.asarray(back), np.asarray(dense_j))
    scale = float(np.max(np.abs(dense_j)))
    np.testing.assert_allclose(np.asarray(jx), dense_j @ x, rtol=0, atol=1e-5 * scale * 3 * n)
    np.testing.assert_allclose(np.asarray(jtf), dense_j.T @ f, rtol=0, atol=1e-5 * scale * r)
    rd, ru = np.einsum("r,rni,rnj->nij", w, rows, rows), np.einsum("r,rni,rnj->nij", w, rows[:, :-1], rows[:, 1:])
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


def _strand_xml(extra_body="", extra="", geom=""):
    """Two 3-dof world-child capsules, a connect between them and a bed plane."""
    seg = ('<body name="s{i}"><joint type="slide" axis="1 0 0" {lim}/><joint type="slide" axis="0 0 1"/>'
           '<joint type="hinge" axis="0 -1 0"/><geom type="capsule" fromto="-.01 0 0 .01 0 0" size=".002" {geom}/>'
           '</body>')
    return (f'<mujoco><option integrator="implicitfast" solver="Newton" cone="pyramidal"/><worldbody>'
            f'<geom type="plane" size="1 1 .1" pos="0 0 -.1"/>{seg.format(i=0, lim=extra_body, geom=geom)}'
            f'{seg.format(i=1, lim="", geom=geom)}</worldbody>'
            f'<equality><connect body1="s0" body2="s1" anchor=".01 0 0"/>{extra}</equality></mujoco>')


def test_non_chain_models_raise():
    cfg = F.SimConfig(n_segments=3)
    C.validate(F.build(cfg).mjx_model)  # the strand is a chain
    C.validate(mujoco.MjModel.from_xml_string(_strand_xml()))  # and so is the small reference model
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


@pytest.mark.parametrize("xml,msg", [
    (_strand_xml(extra='<weld body1="s0" body2="s1"/>'), "equality 1 of type WELD"),
    (_strand_xml(extra_body='limited="true" range="-1 1"'), "joint/tendon limit"),
    (_strand_xml(geom='condim="4"'), r"condim \[4\]"),
    (_strand_xml(extra_body='frictionloss="0.1"'), "friction loss"),
])
def test_unsupported_row_types_raise(xml, msg):
    """Constraint rows `make_constraint` does not build are refused by name, before any tracing."""
    m = mujoco.MjModel.from_xml_string(xml)
    with pytest.raises(ValueError, match=msg):
        C.validate(m)
    with pytest.raises(ValueError, match=msg):
        C.step(mjx.put_model(m), mjx.make_data(m))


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


def _command(p0):
    """(3,) command: MOVE (m) at LEAN from vertical from p0 (m), at VE (m/s)."""
    return np.concatenate([p0 + MOVE * DIR, [VE]]).astype(np.float32)


def _scalar(sim, state):
    return jnp.sum(F.centre_line(sim, state) * W)


def _rows(sim, s0):
    """Constraint and tendon rows of the pre-printed state with every connect active: the
    compressed values (chain) or MJX's dense matrices (mjx); and the gradient w.r.t. qpos of
    q -> v^T J^T D J v + u^T J^T aref (through kinematics, collision and the rows)."""
    m, d = sim.mjx_model, s0.data.replace(eq_active=jnp.ones_like(s0.data.eq_active))
    v = jnp.asarray(np.random.default_rng(0).standard_normal(m.nv), jnp.float32)
    u = jnp.roll(v, 1)

    def quad(qpos):
        dd = d.replace(qpos=qpos)
        if sim.cfg.solver == "chain":
            dd, efc, ten = C.fwd_position(m, dd)
            jv, jt_aref = efc @ v, efc.T @ P.impl(dd).efc_aref
            rows = {"efc": efc.vals, "ten": ten.vals}
        else:
            dd = forward.fwd_position(m, dd)
            jv, jt_aref = P.impl(dd).efc_J @ v, P.impl(dd).efc_J.T @ P.impl(dd).efc_aref
            rows = {"efc": P.impl(dd).efc_J, "ten": P.impl(dd).ten_J, "contact_geom": P.impl(dd).contact.geom,
                    "contact_dist": P.impl(dd).contact.dist}
        rows.update(efc_D=P.impl(dd).efc_D, efc_aref=P.impl(dd).efc_aref)
        return jnp.sum(P.impl(dd).efc_D * jv * jv) + jnp.dot(u, jt_aref), rows

    (value, rows), grad = jax.value_and_grad(quad, has_aux=True)(d.qpos)
    return {**rows, "quad": value, "quad_grad": grad}


def _run(sim, pla, s0, cmd):
    """Scalar after the short print from s0 (F.step's substep schedule, as one scan that also
    yields the state after every substep), and (the first substep, the print's end, the
    constraint rows) as aux."""
    target, v = cmd[:2], jnp.maximum(cmd[2], 1e-6)
    dt = F.safe_norm(target - s0.nozzle) / v / SUBSTEPS
    fr = jnp.arange(1, SUBSTEPS + 1, dtype=jnp.float32) / SUBSTEPS
    pts = s0.nozzle[None] + fr[:, None] * (target - s0.nozzle)[None]

    def body(s, p):
        s = F.strand._substep(sim, pla, s, p, dt, jnp.bool_(True), jnp.bool_(True))
        return s, {"qacc": s.data.qacc, "qvel": s.data.qvel, "qpos": s.data.qpos,
                   "efc_force": P.impl(s.data).efc_force, "eq_active": s.data.eq_active,
                   "temperature": s.temperature, "n_active": s.n_active}

    s_end, ys = jax.lax.scan(body, s0, pts)
    one = jax.tree_util.tree_map(lambda x: x[0], ys)
    end = {"centre_line": F.centre_line(sim, s_end), "n_active": s_end.n_active, "max_gap": s_end.max_gap,
           "dt": dt}
    return _scalar(sim, s_end), (one, end, _rows(sim, s0))


@pytest.fixture(scope="module")
def runs():
    """Both solvers, one program each (`_run`), traced in turn and compiled in two threads (XLA
    compiles without the GIL). The end-to-end gradient through a print with the chain solver is
    `tests/test_filament_grad.py` (default solver: chain; vs central differences); a second
    reverse-mode program of the whole print here would cost ~2.5x the forward compile."""
    sim_c, sim_m = _sims()
    pla = F.PLA(extrusion_speed=VE)
    s0 = _mid_print(sim_m, pla)
    cmd = jnp.asarray(_command(np.asarray(s0.nozzle)))
    lowered = [jax.jit(_run).lower(sim, pla, s0, cmd) for sim in (sim_c, sim_m)]
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        programs = list(pool.map(lambda low: low.compile(), lowered))
    out = {}
    for name, sim, prog in zip(("chain", "mjx"), (sim_c, sim_m), programs):
        out[name] = jax.device_get(prog(sim, pla, s0, cmd))  # (scalar, (one, end, rows))
    out["pla"], out["model"] = pla, sim_c.mjx_model
    return out


def test_compressed_rows_equal_mjx_efc_J(runs):
    m = runs["model"]
    got, ref = runs["chain"][1][2], runs["mjx"][1][2]
    lay = C.layout(m)
    # 3 per connect, 4 per pyramid, 2 contacts per capsule-plane pair (segments 1..N-1: segment 0
    # is bonded to the bed by its pin and has no bed contact)
    nefc = 3 * m.neq + 4 * 2 * (N - 1)
    chex.assert_shape([got["efc"], ref["efc"]], [(nefc, 2, 3), (nefc, 3 * N)])
    chex.assert_type(got["efc"], np.float32)
    # the host-side contact layout is MJX's: contact k is between the geoms MJX's collision gives
    np.testing.assert_array_equal(C.rows._contact_geoms(m), np.asarray(ref["contact_geom"]))
    # the state exercises connect rows (all active) and contact rows (pre-printed strand pressed in)
    n_con = int(np.sum(np.asarray(ref["contact_dist"]) < 0))
    assert n_con >= 2 * (N_PRE - 1), n_con
    j_ref = np.asarray(ref["efc"])
    # rows of active constraints: x and z of every connect (y is zero in the plane), 4 per contact
    assert np.count_nonzero(np.abs(j_ref).sum(1)) >= 2 * m.neq + 4 * n_con
    j = np.asarray(C.Rows(vals=jnp.asarray(got["efc"]), first=tuple(lay["first"].tolist()), nv=m.nv).dense())
    np.testing.assert_allclose(j, j_ref, rtol=1e-6, atol=1e-6 * np.abs(j_ref).max())
    ten = np.asarray(C.Rows(vals=jnp.asarray(got["ten"]), first=tuple(lay["tendon"]["first"].tolist()),
                            nv=m.nv).dense())
    np.testing.assert_array_equal(ten, np.asarray(ref["ten"]))
    for k in ("efc_D", "efc_aref"):
        np.testing.assert_allclose(np.asarray(got[k]), np.asarray(ref[k]), rtol=1e-6, atol=0)


def test_one_substep_matches_mjx(runs):
    ref = runs["mjx"][1][0]
    got = runs["chain"][1][0]
    # the state exercises every coupling: bed pin, neighbour connects, nozzle hold, contacts
    n_act = int(ref["n_active"])
    eq = np.asarray(ref["eq_active"])
    assert eq[0] and eq[1:n_act].all() and eq[N + n_act - 1]
    contact_force = np.asarray(ref["efc_force"])[3 * eq.size:]
    # segment 0 is held by the bed pin (no bed contact); 3 pyramid rows of segments 1 and 2 carry load
    assert np.sum(contact_force > 0) >= 3, "bed contacts must carry load in this state"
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
    end_c = runs["chain"][1][1]
    end_m = runs["mjx"][1][1]
    cl_c, cl_m = np.asarray(end_c["centre_line"]), np.asarray(end_m["centre_line"])
    chex.assert_shape(cl_c, (N + 1, 2))
    assert int(end_c["n_active"]) == int(end_m["n_active"]) > N_PRE  # a segment was emitted
    assert float(end_c["dt"]) <= F.SimConfig().dt_max
    assert np.all(np.isfinite(cl_c))
    err = np.max(np.abs(cl_c - cl_m))
    assert err < 0.01 * float(runs["pla"].nozzle_radius), err
    assert abs(float(end_c["max_gap"]) - float(end_m["max_gap"])) < 1e-6


def test_rows_gradient_matches_mjx(runs):
    """Reverse mode through the compressed rows (gathers, segment sums, the host layout) equals
    reverse mode through MJX's dense rows: d/dqpos of v^T J^T D J v + u^T J^T aref."""
    got, ref = runs["chain"][1][2], runs["mjx"][1][2]
    g, g_ref = np.asarray(got["quad_grad"]), np.asarray(ref["quad_grad"])
    chex.assert_shape(g, (3 * N,))
    chex.assert_type(g, np.float32)
    assert np.all(np.isfinite(g)) and np.abs(g_ref).max() > 0
    np.testing.assert_allclose(float(got["quad"]), float(ref["quad"]), rtol=1e-5)
    assert np.abs(g - g_ref).max() < 1e-4 * np.abs(g_ref).max(), np.abs(g - g_ref).max() / np.abs(g_ref).max()


def test_both_block_solves_give_the_same_substep(runs):
    """The chain step's two block-tridiagonal solves (PCR, an accelerator's default; the block
    Thomas scan, a CPU's) give the same first substep of the short print (contacts, hold,
    connects): the rest of this file checks the backend's default against MJX."""
    sim_c, _ = _sims()
    pla = runs["pla"]
    s0 = _mid_print(sim_c, pla)
    cmd = jnp.asarray(_command(np.asarray(s0.nozzle)))
    dt = float(runs["chain"][1][1]["dt"])
    p1 = s0.nozzle + (cmd[:2] - s0.nozzle) / SUBSTEPS
    got = {}
    for meth in C.METHODS:
        sim = F.build(dataclasses.replace(sim_c.cfg, tridiag=meth))
        got[meth] = jax.jit(lambda s, sim=sim: F.strand._substep(sim, pla, s, p1, dt, jnp.bool_(True),
                                                                 jnp.bool_(True)).data)(s0)
    assert C.resolve_method("auto") == ("scan" if jax.default_backend() == "cpu" else "pcr")
    for k in ("qacc", "qvel", "qpos"):
        a, b = np.asarray(getattr(got["pcr"], k)), np.asarray(getattr(got["scan"], k))
        assert np.all(np.isfinite(a)) and np.abs(a).max() > 0
        assert np.max(np.abs(a - b)) < 1e-5 * np.max(np.abs(a)), k
    np.testing.assert_allclose(np.asarray(got[C.resolve_method("auto")].qacc), runs["chain"][1][0]["qacc"], rtol=0,
                               atol=1e-6 * np.abs(runs["chain"][1][0]["qacc"]).max())
    with pytest.raises(ValueError, match="SimConfig.tridiag"):
        F.build(dataclasses.replace(sim_c.cfg, tridiag="lu"))


def test_print_value_matches_mjx(runs):
    v_c, v_m = float(runs["chain"][0]), float(runs["mjx"][0])
    assert np.isfinite(v_c)
    assert abs(v_c - v_m) < 1e-4 * abs(v_m)


def test_profile_stages_compose_to_the_step(tmp_path):
    """benchmarks.profile_gpu at toy size: its stages run one after another are chain.step (the
    profile times the real pipeline), every stage has a wall time and compiled kernels, and the
    profiler trace is read."""
    import json

    from benchmarks import profile_gpu as G

    sim, pla, states, mb, axes, db = G.batch_inputs(4, 2)
    progs = G.stages(sim, pla, mb, axes, states, db)
    call = lambda name, *args: progs[name][0](*(args or progs[name][1]))  # noqa: E731
    d_pos, efc, ten = call("position")
    d_vel = call("velocity", mb, d_pos, ten)
    d_acc = call("acceleration", mb, d_vel)
    d_sol = call("solve", mb, d_acc, efc)
    d_end = call("implicit", mb, d_sol, ten)
    whole = call("chain.step")
    chex.assert_trees_all_close(d_end.qpos, whole.qpos, atol=1e-7)
    chex.assert_trees_all_close(d_end.qvel, whole.qvel, rtol=1e-5, atol=1e-6)
    assert bool(jnp.all(jnp.isfinite(whole.qpos)))
    assert sum(G.hlo_kernels(jax.jit(lambda x: jnp.sin(x) * 2.0 + 1.0).lower(jnp.ones(8)).compile().as_text())
               .values()) >= 1

    G.main(["--n", "4", "--batch", "2", "--repeats", "2", "--out", str(tmp_path)])
    rec = json.loads((tmp_path / "profile.json").read_text())
    assert rec["machine"]["cpu_count"] >= 1 and rec["command"].startswith("python -m benchmarks.profile_gpu")
    st = rec["stages"]
    assert set(st) == {"substep", "chain.step", "position", "velocity", "acceleration", "solve", "implicit",
                       "substep - chain.step"}
    for name in ("substep", "chain.step", "position", "solve"):
        assert st[name]["wall_us_min"] > 0 and st[name]["hlo_kernel_count"] > 0, name
        assert st[name]["trace"].get("calls") == 2, st[name]["trace"]
    assert any((tmp_path / "trace").rglob("*.json.gz"))
