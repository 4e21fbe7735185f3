"""A linear-cost `mjx.step` for chains of 3-dof bodies.

For a model whose N bodies are each a child of the world with 3 dofs (dof k belongs to body k // 3)
and whose couplings (equality constraints, contacts, tendons) join a body only to the world, itself
or a neighbour, every constraint row and every tendon row touches at most two neighbouring bodies,
and every matrix MJX factorises in a Newton step with `implicitfast` is block-tridiagonal with 3x3
blocks: the Newton Hessian H = M + J^T diag(D * active) J and qm = M - dt * qDeriv.

MJX builds J densely (nefc x nv, one `P.support.jac` over all bodies per row), multiplies with it
densely and factorises H and qm densely (nv^3). `step` runs MJX's own pipeline where it is
already linear (sparse factor_m, collision, actuation, line search, constraint update, warm
start, `_advance`), the chain's own one-pass smooth stages (`fp_jax.sim.chain.smooth`:
kinematics, com, crb, com_vel, rne; MJX's where the layout is outside them) and replaces the
rest with compressed rows (`fp_jax.sim.chain.rows`) and block-tridiagonal solves
(`fp_jax.sim.chain.tridiag`). With `iterations == 1` the unused final gradient update of MJX's
solver body is skipped.

Same physics, same float32 arithmetic up to rounding. The dense efc_J and ten_J of the data are
passed through unchanged (never materialised in the step); `Rows.dense` rebuilds them for checks.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from fp_jax.sim import mjx_private as P
from fp_jax.sim.chain import smooth as SM
from fp_jax.sim.chain import static_index as SI
from fp_jax.sim.chain.rows import Rows, blocks, compress, layout, validate
from fp_jax.sim.chain.tridiag import AUTO, BLOCK, _sym, resolve_method, tridiag_solve

# ----------------------------------------------------------------------------------------------
# position stage: tendons, tendon armature, constraint rows (all compressed)
# ----------------------------------------------------------------------------------------------


def _body_jac(m, d, body, point):
    """`P.support.jac` for world-child bodies: (k, 3 dofs, 3) point and rotation Jacobians of the
    own 3 dofs of MuJoCo bodies `body` (static (k,), 0 = world: zero) at points (k, 3) (m)."""
    nb = m.nv // BLOCK
    body = np.asarray(body, int)
    cd = SI.take(d.cdof.reshape(nb, BLOCK, 6), np.clip(body - 1, 0, nb - 1))  # (k, 3, 6)
    offset = point - SI.take(d.subtree_com, np.asarray(m.body_rootid)[body])
    jacp = cd[..., 3:] + SM.cross(cd[..., :3], offset[:, None, :])
    mask = (body > 0)[:, None, None]
    return jacp * mask, cd[..., :3] * mask


def tendon(m, d, lay=None):
    """`P.smooth.tendon` for fixed tendons: ten_length (m or rad) into d and the moment arms as
    `Rows` (ten_J compressed; P.impl(d).ten_J is left as it came in)."""
    if not m.ntendon:
        return d, Rows(vals=jnp.zeros((0, 2, BLOCK), d.qpos.dtype), first=(), nv=int(m.nv))
    lay = layout(m) if lay is None else lay
    t = lay["tendon"]
    wo = np.asarray(m.wrap_objid)[t["wrap"]]
    coef = m.wrap_prm[t["wrap"]]
    length = SI.segment_sum(coef * SI.take(d.qpos, np.asarray(m.jnt_qposadr)[wo]), t["q"], int(m.ntendon))
    vals = jnp.zeros((int(m.ntendon), 2, BLOCK), d.qpos.dtype).at[t["q"], t["s"], t["c"]].add(coef)
    rows = Rows(vals=vals, first=tuple(int(v) for v in t["first"]), nv=int(m.nv))
    return d.replace(ten_length=length), rows


def _m_index(m) -> np.ndarray:
    """(N, 3, 3) addresses of the 3x3 diagonal blocks of M in MJX's sparse qM (host, numpy)."""
    rowadr, rownnz, colind = np.asarray(m.M_rowadr), np.asarray(m.M_rownnz), np.asarray(m.M_colind)
    nb = m.nv // BLOCK
    idx = np.full((nb, BLOCK, BLOCK), -1, np.int64)
    for i in range(m.nv):
        for k in range(rownnz[i]):
            j = colind[rowadr[i] + k]
            if j // BLOCK != i // BLOCK:  # world-child bodies: M is block diagonal
                raise ValueError(f"chain_solver: mass matrix couples dofs {i} and {j} of different bodies")
            idx[i // BLOCK, i % BLOCK, j % BLOCK] = rowadr[i] + k
            idx[i // BLOCK, j % BLOCK, i % BLOCK] = rowadr[i] + k
    return idx  # -1: a structurally zero entry of a block


def tendon_armature(m, d, ten: Rows):
    """`P.smooth.tendon_armature`: M += ten_J^T diag(armature) ten_J, from the compressed rows.
    Sparse M keeps only its own (within-body) entries, as MJX does; a dense M (nv < 60) gets the
    full product (neighbour blocks included)."""
    if not m.ntendon:
        return d
    diag, upper = ten.blocks(m.tendon_armature)
    if P.support.is_sparse(m):
        rowadr, rownnz, colind = np.asarray(m.M_rowadr), np.asarray(m.M_rownnz), np.asarray(m.M_colind)
        i = np.repeat(np.arange(m.nv), rownnz)
        j = colind[np.concatenate([np.arange(a, a + n) for a, n in zip(rowadr, rownnz)])]
        add = diag[i // BLOCK, i % BLOCK, j % BLOCK]
        return P.replace_impl(d, M=P.impl(d).M + add)
    nb = m.nv // BLOCK
    full = jnp.zeros((nb, BLOCK, nb, BLOCK), diag.dtype)
    b = np.arange(nb)
    full = full.at[b, :, b, :].set(diag)
    full = full.at[b[:-1], :, b[1:], :].set(upper).at[b[1:], :, b[:-1], :].set(jnp.swapaxes(upper, -1, -2))
    return P.replace_impl(d, M=P.impl(d).M + full.reshape(m.nv, m.nv))


def _impedance(m, pos_imp, invweight, solref, solimp):
    """`constraint._kbi` and the regulariser r of each constraint, (c,) arrays: computed once per
    equality or contact and shared by its rows (MJX evaluates them per row)."""

    def fn(pos_imp, invweight, solref, solimp):
        k, b, imp = P.kbi(m, solref, solimp, pos_imp)
        return k, b, imp, jnp.maximum(invweight * (1 - imp) / imp, mujoco.mjMINVAL)

    return jax.vmap(fn)(pos_imp, invweight, solref, solimp)


def _finish(m, d, j: Rows, pos_aref, k, b, imp, r, margin, frictionloss):
    """The row-wise tail of `constraint.make_constraint` (aref, D) on compressed rows, from each
    row's impedance (`_impedance`)."""
    aref = -b * j.dot(d.qvel) - k * imp * pos_aref
    return P.replace_impl(d, efc_D=1 / r, efc_aref=aref, efc_pos=pos_aref + margin, efc_margin=margin,
                          efc_frictionloss=frictionloss)


class _Part(NamedTuple):
    """One row type's constraint rows: per row (vals (r, 2, 3), pos_aref, margin, frictionloss),
    the rows per constraint, and per constraint (pos_imp, invweight, solref (c, 2), solimp (c, 5))."""

    vals: jax.Array
    pos_aref: jax.Array
    margin: jax.Array
    frictionloss: jax.Array
    rows_per: int
    pos_imp: jax.Array
    invweight: jax.Array
    solref: jax.Array
    solimp: jax.Array


def make_constraint(m, d, lay=None):
    """`constraint.make_constraint` for the rows `validate` admits (connect equalities, then
    frictionless and condim-3 pyramidal contacts, in MJX's order and with MJX's masking of
    inactive rows), with J built compressed: returns (d with efc_D, efc_aref, efc_pos, efc_margin,
    efc_frictionloss set, J as `Rows`). P.impl(d).efc_J is left as it came in (not materialised)."""
    lay = layout(m) if lay is None else lay
    dt = d.qpos.dtype
    parts = []  # _Part per row type

    c = lay["connect"]
    if c["eq"].size:
        eq = c["eq"]
        data = m.eq_data[eq]
        pos1 = jnp.sum(SI.take(d.xmat, c["b1"]) * data[:, None, 0:3], -1) + SI.take(d.xpos, c["b1"])
        pos2 = jnp.sum(SI.take(d.xmat, c["b2"]) * data[:, None, 3:6], -1) + SI.take(d.xpos, c["b2"])
        pos = pos1 - pos2
        jp1, _ = _body_jac(m, d, c["b1"], pos1)
        jp2, _ = _body_jac(m, d, c["b2"], pos2)
        # row x of an equality: slot s holds oh1[s] jacp1[:, x] - oh2[s] jacp2[:, x]
        vals = (c["oh1"][:, None, :, None] * jnp.swapaxes(jp1, 1, 2)[:, :, None, :]
                - c["oh2"][:, None, :, None] * jnp.swapaxes(jp2, 1, 2)[:, :, None, :])  # (k, 3, 2, 3)
        active = d.eq_active[eq].astype(dt)
        pos_imp = jax.vmap(P.math.norm)(pos)
        invw = m.body_invweight0[c["b1"], 0] + m.body_invweight0[c["b2"], 0]
        a3 = active[:, None]
        mask = lambda x: x * active.reshape((-1,) + (1,) * (x.ndim - 1))
        parts.append(_Part(
            (vals * a3[:, :, None, None]).reshape(-1, 2, BLOCK),
            (pos * a3).reshape(-1), jnp.zeros(3 * eq.size, dt), jnp.zeros(3 * eq.size, dt), 3,
            mask(pos_imp), mask(invw), mask(m.eq_solref[eq]), mask(m.eq_solimp[eq]),
        ))

    con = P.impl(d).contact
    for dim in (1, 3):
        cc = lay[f"contact{dim}"]
        if not cc["con"].size:
            continue
        sel = cc["con"]
        cpos, frame = SI.take(con.pos, sel), SI.take(con.frame, sel)
        dist, margin_c = SI.take(con.dist, sel), SI.take(con.includemargin, sel)
        friction, solref, solimp = SI.take(con.friction, sel), SI.take(con.solref, sel), SI.take(con.solimp, sel)
        pos = dist - margin_c
        active = (pos < 0).astype(dt)
        jp1, _ = _body_jac(m, d, cc["b1"], cpos)
        jp2, _ = _body_jac(m, d, cc["b2"], cpos)
        jd = (cc["oh2"][:, :, None, None] * jp2[:, None] - cc["oh1"][:, :, None, None] * jp1[:, None])  # (k,2,3d,3x)
        diff = jnp.sum(frame[:, :, None, None, :] * jd[:, None], -1)  # frame @ (jac2p - jac1p).T, per slot
        invw = m.body_invweight0[cc["b1"], 0] + m.body_invweight0[cc["b2"], 0]
        if dim == 1:
            j = diff[:, :1]
        else:
            fri = jnp.repeat(friction[:, :2], 2, axis=1).at[:, 1::2].mul(-1)  # (k, 4)
            j = diff[:, :1] + jnp.repeat(diff[:, 1:3], 2, axis=1) * fri[:, :, None, None]
            f0 = fri[:, 0]
            invw = invw + f0 * f0 * invw
            invw = invw * 2 * f0 * f0 / m.opt.impratio
        nr = j.shape[1]
        rep = lambda x, nr=nr: jnp.repeat(x, nr, axis=0)
        parts.append(_Part(
            (j * active[:, None, None, None]).reshape(-1, 2, BLOCK),
            rep(pos * active), rep(margin_c), jnp.zeros(nr * sel.size, dt), nr,
            pos, invw, solref, solimp,
        ))

    if not parts:
        return d, Rows(vals=jnp.zeros((0, 2, BLOCK), dt), first=(), nv=int(m.nv))
    vals, pos_aref, margin, frictionloss = (jnp.concatenate(x) for x in zip(*(p[:4] for p in parts)))
    if vals.shape[0] != int(P.impl(d).nefc):
        raise ValueError(f"chain_solver: built {vals.shape[0]} constraint rows, MJX's data has nefc="
                         f"{int(P.impl(d).nefc)} (a row type the compressed path does not know)")
    # (k, b, imp, r) per constraint, repeated to its rows
    per_c = [_impedance(m, p.pos_imp, p.invweight, p.solref, p.solimp) for p in parts]
    kbir = [jnp.concatenate([jnp.repeat(x[i], p.rows_per, axis=0) for p, x in zip(parts, per_c)]) for i in range(4)]
    rows = Rows(vals=vals, first=tuple(int(v) for v in lay["first"]), nv=int(m.nv))
    return _finish(m, d, rows, pos_aref, *kbir, margin, frictionloss), rows


def fwd_position(m, d, lay=None):
    """`forward.fwd_position` with compressed tendon and constraint Jacobians, and the chain's
    own kinematics, com and crb stages where its layout allows (`smooth.stages`).
    Returns (d, efc rows, tendon rows)."""
    lay = layout(m) if lay is None else lay
    smooth = SM.stages(m)
    d = smooth.kinematics(m, d)
    d = smooth.com_pos(m, d)
    d = P.smooth.camlight(m, d)
    d, ten = tendon(m, d, lay)
    d = smooth.crb(m, d)
    d = tendon_armature(m, d, ten)
    d = P.smooth.factor_m(m, d)
    d = P.collision(m, d)
    d, efc = make_constraint(m, d, lay)
    d = P.smooth.transmission(m, d)
    return d, efc, ten


# ----------------------------------------------------------------------------------------------
# velocity and acceleration stages
# ----------------------------------------------------------------------------------------------


def passive(m, d, ten: Rows):
    """`passive.passive` for slide/hinge joints and fixed tendons (no gravcomp, no fluid)."""
    if m.opt.disableflags & (P.DisableBit.SPRING | P.DisableBit.DAMPER):
        return d.replace(qfrc_passive=jnp.zeros(m.nv), qfrc_gravcomp=jnp.zeros(m.nv))
    jnt = np.asarray(m.dof_jntid)
    qadr = np.asarray(m.jnt_qposadr)[jnt]
    qfrc = -m.jnt_stiffness[jnt] * (d.qpos[qadr] - m.qpos_spring[qadr])
    qfrc -= m.dof_damping * d.qvel
    if m.ntendon:
        below, above = m.tendon_lengthspring.T - d.ten_length
        frc_spring = jnp.where(below > 0, m.tendon_stiffness * below, 0)
        frc_spring = jnp.where(above < 0, m.tendon_stiffness * above, frc_spring)
        frc_damper = -m.tendon_damping * P.impl(d).ten_velocity
        qfrc += ten.tdot(frc_spring + frc_damper)
    return d.replace(qfrc_passive=qfrc, qfrc_gravcomp=jnp.zeros(m.nv))


def fwd_velocity(m, d, ten: Rows):
    """`forward.fwd_velocity`; tendon velocities and forces from the compressed ten_J. The tendon
    bias (armature x d ten_J/dt qdot) of fixed tendons is exactly zero and skipped. com_vel and
    rne are the chain's own where its layout allows (`smooth.stages`)."""
    smooth = SM.stages(m)
    d = P.replace_impl(d, actuator_velocity=P.impl(d).actuator_moment @ d.qvel,
                       ten_velocity=ten.dot(d.qvel) if m.ntendon else P.impl(d).ten_velocity)
    d = smooth.com_vel(m, d)
    d = passive(m, d, ten)
    return smooth.rne(m, d)


def xfrc_accumulate(m, d):
    """`P.support.xfrc_accumulate` for world-child bodies: each body's applied force (N) and
    torque (N m) at its centre of mass act on its own 3 dofs only."""
    body = np.arange(1, m.nbody)
    jacp, jacr = _body_jac(m, d, body, d.xipos[1:])
    f, t = d.xfrc_applied[1:, :3], d.xfrc_applied[1:, 3:]
    return (jnp.sum(jacp * f[:, None, :], -1) + jnp.sum(jacr * t[:, None, :], -1)).reshape(-1)


def fwd_acceleration(m, d):
    """`forward.fwd_acceleration` with the per-body applied forces."""
    qfrc_applied = d.qfrc_applied + xfrc_accumulate(m, d)
    qfrc_smooth = d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator + qfrc_applied
    return d.replace(qfrc_smooth=qfrc_smooth, qacc_smooth=P.smooth.solve_m(m, d, qfrc_smooth))


# ----------------------------------------------------------------------------------------------
# constraint solve and integration
# ----------------------------------------------------------------------------------------------


def mass_tridiag(m, d):
    """Blocks of M: diagonal (N, 3, 3) and upper (N - 1, 3, 3) (nonzero only for a dense M
    with tendon armature; MJX's sparse M keeps within-body entries only)."""
    nb = m.nv // BLOCK
    if P.support.is_sparse(m):
        idx = _m_index(m)
        qm = jnp.concatenate([P.impl(d).M, jnp.zeros(1, P.impl(d).M.dtype)])  # address -1 reads the zero
        return qm[np.where(idx < 0, qm.shape[0] - 1, idx)], jnp.zeros((nb - 1, BLOCK, BLOCK), qm.dtype)
    full = P.impl(d).M.reshape(nb, BLOCK, nb, BLOCK)
    i = np.arange(nb)
    return full[i, :, i, :], full[i[:-1], :, i[1:], :]


def mass_blocks(m, d) -> jax.Array:
    """(N, 3, 3) diagonal blocks of the mass matrix M."""
    return mass_tridiag(m, d)[0]


def _update_gradient(m, d, ctx, m_tri, efc: Rows, method):
    """As `solver._update_gradient` (Newton, pyramidal) with the block-tridiagonal Hessian."""
    grad = ctx.Ma - d.qfrc_smooth - ctx.qfrc_constraint
    nb = m.nv // BLOCK
    diag, upper = efc.blocks(P.impl(d).efc_D * ctx.active)
    h_diag = _sym(m_tri[0] + diag)
    mgrad = tridiag_solve(h_diag, m_tri[1] + upper, grad.reshape(nb, BLOCK), method).reshape(-1)
    return ctx.replace(grad=grad, Mgrad=mgrad)


def _linesearch(m, d, ctx, efc: Rows):
    """MJX's line search with its step length alpha held constant under differentiation (the
    step's value is MJX's). From the unconstrained start, with equality rows and a fixed contact
    set the cost is quadratic and the exact line search gives alpha = 1 whatever the inputs, so
    its derivative is 0; float32 reverse mode instead returns round-off amplified by the
    conditioning of the two sums whose ratio alpha is (measured: 0.4 % of a gradient component).
    Where a contact switches along the search line, alpha's own sensitivity is left out."""
    new = P.linesearch(m, d, ctx)
    s = ctx.search
    alpha = jax.lax.stop_gradient(jnp.dot(new.qacc - ctx.qacc, s) / jnp.maximum(jnp.dot(s, s), mujoco.mjMINVAL))
    return new.replace(qacc=ctx.qacc + alpha * s, Ma=ctx.Ma + alpha * P.support.mul_m(m, d, s),
                       Jaref=ctx.Jaref + alpha * (efc @ s))


def solve(m, d, method: str = AUTO, efc: Rows | None = None):
    """`solver.solve` (Newton, pyramidal) with the block-tridiagonal Hessian solve and the
    compressed J in every matvec (MJX's own Context / line search / constraint update run with
    `efc` standing in for efc_J); the warm-start choice reuses the context it evaluated (MJX
    builds it a third time); with iterations == 1 the unused final gradient update is skipped. `efc` None: compressed from the data's dense efc_J with the model's static row layout."""
    if efc is None:
        efc = compress(P.impl(d).efc_J, layout(m)["first"])
    efc_j = P.impl(d).efc_J
    d = P.replace_impl(d, efc_J=efc)
    m_tri = mass_tridiag(m, d)

    def cond(ctx):
        improvement = P.rescale(m, d, ctx.prev_cost - ctx.cost)
        gradient = P.rescale(m, d, P.math.norm(ctx.grad))
        done = ctx.solver_niter >= m.opt.iterations
        done |= improvement < m.opt.tolerance
        done |= gradient < m.opt.tolerance
        return ~done

    def body(ctx, with_gradient=True):
        ctx = _linesearch(m, d, ctx, efc)
        ctx = P.update_constraint(m, d, ctx)
        if with_gradient:
            ctx = _update_gradient(m, d, ctx, m_tri, efc, method)
            ctx = ctx.replace(search=-ctx.Mgrad)
        return ctx.replace(solver_niter=ctx.solver_niter + 1)

    if not m.opt.disableflags & P.DisableBit.WARMSTART:
        # MJX evaluates both starts, then creates the context of the cheaper one a third time; it
        # is one of the two already made (same d but qacc), so it is selected instead
        warm = P.Context.create(m, d.replace(qacc=d.qacc_warmstart), grad=False)
        smth = P.Context.create(m, d.replace(qacc=d.qacc_smooth), grad=False)
        use_warm = warm.cost < smth.cost
        d = d.replace(qacc=jnp.where(use_warm, d.qacc_warmstart, d.qacc_smooth))
        ctx = jax.tree_util.tree_map(lambda a, b: jnp.where(use_warm, a, b), warm, smth)
    else:
        d = d.replace(qacc=d.qacc_smooth)
        ctx = P.Context.create(m, d, grad=False)
    ctx = _update_gradient(m, d, ctx, m_tri, efc, method)
    ctx = ctx.replace(search=-ctx.Mgrad)
    if m.opt.iterations == 1:
        ctx = body(ctx, with_gradient=False)
    else:
        ctx = jax.lax.while_loop(cond, body, ctx)

    d = d.replace(qfrc_constraint=ctx.qfrc_constraint, qacc=ctx.qacc)
    return P.replace_impl(d, efc_J=efc_j, efc_force=ctx.efc_force)


def implicit(m, d, method: str = AUTO, ten: Rows | None = None):
    """`forward.implicit` (implicitfast) with qm = M - dt qDeriv assembled in 3x3 blocks.
    `ten` None: tendon rows compressed from the data's dense ten_J."""
    nb = m.nv // BLOCK
    dt = m.opt.timestep
    diag, upper = mass_tridiag(m, d)
    has_deriv = False
    if not m.opt.disableflags & P.DisableBit.ACTUATION:  # d qfrc_actuator / d qvel
        has_deriv = True
        if m.nu:
            affine_bias = m.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE
            bias_vel = m.actuator_biasprm[:, 2] * affine_bias
            affine_gain = m.actuator_gaintype == mujoco.mjtGain.mjGAIN_AFFINE
            gain_vel = m.actuator_gainprm[:, 2] * affine_gain
            ctrl = d.ctrl.at[m.actuator_dyntype != mujoco.mjtDyn.mjDYN_NONE].set(d.act)
            vel = bias_vel + gain_vel * ctrl
            a_d, a_u = blocks(P.impl(d).actuator_moment.reshape(m.nu, nb, BLOCK), vel)
            diag, upper = diag - dt * a_d, upper - dt * a_u
    if not m.opt.disableflags & P.DisableBit.DAMPER:  # d qfrc_passive / d qvel
        has_deriv = True
        diag = diag + dt * jax.vmap(jnp.diag)(m.dof_damping.reshape(nb, BLOCK))
        if m.ntendon:
            if ten is None:
                ten = compress(P.impl(d).ten_J, layout(m)["tendon"]["first"])
            t_d, t_u = ten.blocks(m.tendon_damping)
            diag, upper = diag + dt * t_d, upper + dt * t_u
    if not m.opt.disableflags & (P.DisableBit.DAMPER | P.DisableBit.SPRING) and P.impl(m.opt).has_fluid_params:
        raise NotImplementedError("fluid drag not supported for implicitfast")

    qacc = d.qacc
    if has_deriv:
        qfrc = d.qfrc_smooth + d.qfrc_constraint
        qacc = tridiag_solve(diag, upper, qfrc.reshape(nb, BLOCK), method).reshape(-1)
    return P.advance(m, d, d.act_dot, qacc)


def step(m: mjx.Model, d: mjx.Data, method: str = AUTO) -> mjx.Data:
    """Drop-in for `mjx.step` on a validated chain model (see `validate`): same physics, with
    every constraint / tendon Jacobian compressed (`Rows`) and the Newton Hessian and the
    implicitfast matrix solved block-tridiagonally: cost linear in N. The dense efc_J and
    ten_J are passed through unchanged (never materialised; `Rows.dense` rebuilds them).
    `method`: the block-tridiagonal solve (`tridiag.resolve_method`: "pcr", "scan" or "auto")."""
    validate(m)
    method = resolve_method(method)
    lay = layout(m)
    d, efc, ten = fwd_position(m, d, lay)
    d = fwd_velocity(m, d, ten)
    d = P.fwd_actuation(m, d)
    d = fwd_acceleration(m, d)
    if efc.vals.shape[0] == 0:
        d = d.replace(qacc=d.qacc_smooth)
    else:
        d = solve(m, d, method, efc)
    return implicit(m, d, method, ten)


SOLVERS = ("chain", "mjx")


def physics_step(name: str, tridiag: str = AUTO):
    """The substep function of `SimConfig.solver`: "chain" (`step` with the block-tridiagonal
    solve `tridiag`, `SimConfig.tridiag`) or "mjx" (`mjx.step`)."""
    if name == "chain":
        method = resolve_method(tridiag)
        return lambda m, d: step(m, d, method)
    if name == "mjx":
        return mjx.step
    raise ValueError(f"SimConfig.solver must be one of {SOLVERS}, got {name!r}")
