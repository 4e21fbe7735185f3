"""MJX's smooth stages (`kinematics`, `com_pos`, `crb`, `com_vel`, `rne`) for a chain of world-child
bodies whose 3 dofs are slide or hinge joints of the same kinds in every body (`supported`).

MJX walks the body tree level by level (the world is a level of its own, with gathers between
levels) and builds every product from one-vector helpers: a `jnp.cross` alone is about 55
operations, and these stages were about a third of the substep's program and of its
compile time. Here every body is a child of the world, so each stage is one pass over all bodies
on (bodies, 3) columns with MJX's formulas in MJX's order: results equal MJX's up to float
rounding (`tests/test_chain_smooth.py`). The world is at the origin with the unit quaternion
and no velocity, so a body's frame before its joints is its own `body_pos` / `body_quat`
(MJX's products with the world's frame are exact)."""

from __future__ import annotations

import sys

import jax.numpy as jnp
import mujoco
import numpy as np

from fp_jax.sim import mjx_private as P
from fp_jax.sim.chain import static_index as SI
from fp_jax.sim.chain.tridiag import BLOCK  # dofs (joints) per body


def supported(m) -> bool:
    """Whether `m` (an mjx.Model) has the layout these stages assume: N >= 1 world-child bodies,
    body b owning joints 3(b-1)..3b-1 of one dof each (slide or hinge, the same kinds in the same
    order in every body; qpos = qvel addresses), no mocap bodies. Host-side, static fields only."""
    nb, njnt = int(m.nbody) - 1, int(m.njnt)
    if nb < 1 or njnt != BLOCK * nb or int(m.nq) != njnt or int(m.nv) != njnt or int(m.nmocap):
        return False
    jt = np.asarray(m.jnt_type).reshape(nb, BLOCK)
    return bool(np.all(np.asarray(m.body_parentid)[1:] == 0)
                and np.all(np.asarray(m.body_rootid) == np.arange(nb + 1))
                and np.all(np.asarray(m.jnt_bodyid) == 1 + np.arange(njnt) // BLOCK)
                and np.all(np.asarray(m.jnt_qposadr) == np.arange(njnt))
                and np.all(np.asarray(m.jnt_dofadr) == np.arange(njnt))
                and np.all(jt == jt[:1])
                and np.all(np.isin(jt, (P.JointType.SLIDE, P.JointType.HINGE))))


def stages(m):
    """The module whose `kinematics`, `com_pos`, `crb`, `com_vel` and `rne` (each (m, d) -> d)
    the chain step runs on `m`: this one where `supported(m)`, else MJX's own `smooth`."""
    return sys.modules[__name__] if supported(m) else P.smooth


# ----------------------------------------------------------------------------------------------
# MJX's `math` helpers on the last axis, batched over the leading ones
# ----------------------------------------------------------------------------------------------


def cross(a, b):
    """a x b over the last axis (jnp.cross's formula)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return jnp.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def _dot(a, b):
    return jnp.sum(a * b, -1, keepdims=True)


def rotate(v, q):
    """`math.rotate`: vectors (..., 3) by unit quaternions (..., 4)."""
    s, u = q[..., :1], q[..., 1:]
    r = 2 * (_dot(u, v) * u) + (s * s - _dot(u, u)) * v
    return r + 2 * s * cross(u, v)


def quat_mul(u, v):
    """`math.quat_mul` of (..., 4) quaternions (w, x, y, z)."""
    u0, u1, u2, u3 = (u[..., i] for i in range(4))
    v0, v1, v2, v3 = (v[..., i] for i in range(4))
    return jnp.stack([
        u0 * v0 - u1 * v1 - u2 * v2 - u3 * v3,
        u0 * v1 + u1 * v0 + u2 * v3 - u3 * v2,
        u0 * v2 - u1 * v3 + u2 * v0 + u3 * v1,
        u0 * v3 + u1 * v2 - u2 * v1 + u3 * v0,
    ], -1)


def quat_to_mat(q):
    """`math.quat_to_mat`: (..., 4) -> (..., 3, 3)."""
    o = q[..., :, None] * q[..., None, :]
    e = lambda i, j: o[..., i, j]
    rows = [
        [e(0, 0) + e(1, 1) - e(2, 2) - e(3, 3), 2 * (e(1, 2) - e(0, 3)), 2 * (e(1, 3) + e(0, 2))],
        [2 * (e(1, 2) + e(0, 3)), e(0, 0) - e(1, 1) + e(2, 2) - e(3, 3), 2 * (e(2, 3) - e(0, 1))],
        [2 * (e(1, 3) - e(0, 2)), 2 * (e(2, 3) + e(0, 1)), e(0, 0) - e(1, 1) - e(2, 2) + e(3, 3)],
    ]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def local_to_global(world_pos, world_quat, local_pos, local_quat):
    """`support.local_to_global`: positions (..., 3) and rotation matrices (..., 3, 3)."""
    return world_pos + rotate(local_pos, world_quat), quat_to_mat(quat_mul(world_quat, local_quat))


def _mv(a, v):
    """(..., 3, 3) @ (..., 3)."""
    return jnp.sum(a * v[..., None, :], -1)


def inert_mul(i, v):
    """`math.inert_mul`: cinert (..., 10) times spatial motion (..., 6) -> force (..., 6)."""
    c = lambda k: i[..., k]
    inr = jnp.stack([jnp.stack([c(0), c(3), c(4)], -1), jnp.stack([c(3), c(1), c(5)], -1),
                     jnp.stack([c(4), c(5), c(2)], -1)], -2)
    pos, mass = i[..., 6:9], i[..., 9:10]
    ang = _mv(inr, v[..., :3]) + cross(pos, v[..., 3:])
    vel = mass * v[..., 3:] - cross(pos, v[..., :3])
    return jnp.concatenate([ang, vel], -1)


def motion_cross(u, v):
    """`math.motion_cross` of spatial motions (..., 6)."""
    ang = cross(u[..., :3], v[..., :3])
    vel = cross(u[..., 3:], v[..., :3]) + cross(u[..., :3], v[..., 3:])
    return jnp.concatenate([ang, vel], -1)


def motion_cross_force(v, f):
    """`math.motion_cross_force`: spatial motion (..., 6) x force (..., 6)."""
    ang = cross(v[..., :3], f[..., :3]) + cross(v[..., 3:], f[..., 3:])
    vel = cross(v[..., :3], f[..., 3:])
    return jnp.concatenate([ang, vel], -1)


# ----------------------------------------------------------------------------------------------
# the stages
# ----------------------------------------------------------------------------------------------


def _kinds(m):
    return [int(t) for t in np.asarray(m.jnt_type)[:BLOCK]]


def kinematics(m, d):
    """`smooth.kinematics`: xanchor, xaxis, xpos, xquat, xmat, xipos, ximat, geom and site
    frames (m, unit quaternions). Slide and hinge joints leave qpos as it is."""
    nb = int(m.nbody) - 1
    q = (d.qpos - m.qpos0).reshape(nb, BLOCK)
    jpos, jaxis = m.jnt_pos.reshape(nb, BLOCK, 3), m.jnt_axis.reshape(nb, BLOCK, 3)
    pos, quat = m.body_pos[1:], m.body_quat[1:]
    anchors, axes = [], []
    for i, kind in enumerate(_kinds(m)):
        anchor = rotate(jpos[:, i], quat) + pos
        axis = rotate(jaxis[:, i], quat)
        anchors.append(anchor)
        axes.append(axis)
        if kind == P.JointType.HINGE:
            half = q[:, i:i + 1] * 0.5
            quat = quat_mul(quat, jnp.concatenate([jnp.cos(half), jaxis[:, i] * jnp.sin(half)], -1))
            pos = anchor - rotate(jpos[:, i], quat)  # off-centre rotation
        else:
            pos = pos + axis * q[:, i:i + 1]
    xpos = jnp.concatenate([m.body_pos[:1], pos])
    xquat = jnp.concatenate([m.body_quat[:1], quat])
    xipos, ximat = local_to_global(xpos, xquat, m.body_ipos, m.body_iquat)
    d = d.replace(xanchor=jnp.stack(anchors, 1).reshape(-1, 3), xaxis=jnp.stack(axes, 1).reshape(-1, 3),
                  xpos=xpos, xquat=xquat, xmat=quat_to_mat(xquat), xipos=xipos, ximat=ximat)
    for kind, n in (("geom", int(m.ngeom)), ("site", int(m.nsite))):
        if n:
            body = np.asarray(getattr(m, f"{kind}_bodyid"))
            p, r = local_to_global(SI.take(xpos, body), SI.take(xquat, body), getattr(m, f"{kind}_pos"),
                                   getattr(m, f"{kind}_quat"))
            d = d.replace(**{f"{kind}_xpos": p, f"{kind}_xmat": r})
    return d


def com_pos(m, d):
    """`smooth.com_pos`: subtree_com (m), cinert (inertia about the subtree com, first moment,
    mass) and the motion dofs cdof (angular; linear at the subtree com)."""
    nb = int(m.nbody) - 1
    mass = m.body_mass
    moment = d.xipos * mass[:, None]
    # a body's subtree is the body itself; the world's is everything
    pos = jnp.concatenate([moment[:1] + jnp.sum(moment[1:], 0, keepdims=True), moment[1:]])
    tot = jnp.concatenate([mass[:1] + jnp.sum(mass[1:], keepdims=True), mass[1:]])
    subtree_com = jnp.where((tot < mujoco.mjMINVAL)[:, None], d.xipos,
                            pos / jnp.maximum(tot, mujoco.mjMINVAL)[:, None])
    offset = d.xipos - subtree_com  # each body is its own root
    h = cross(offset[:, None, :], -jnp.eye(3, dtype=offset.dtype))  # (nbody, 3, 3)
    a = d.ximat * m.body_inertia[:, None, :]
    inert = (jnp.sum(a[:, :, None, :] * d.ximat[:, None, :, :], -1)
             + jnp.sum(h[:, :, None, :] * h[:, None, :, :], -1) * mass[:, None, None])
    tri = jnp.stack([inert[:, i, j] for i, j in ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))], -1)
    cinert = jnp.concatenate([tri, offset * mass[:, None], mass[:, None]], -1)
    root_com = subtree_com[1:]
    anchor, axis = d.xanchor.reshape(nb, BLOCK, 3), d.xaxis.reshape(nb, BLOCK, 3)
    cdof = []
    for i, kind in enumerate(_kinds(m)):
        if kind == P.JointType.HINGE:
            cdof.append(jnp.concatenate([axis[:, i], cross(axis[:, i], root_com - anchor[:, i])], -1))
        else:
            cdof.append(jnp.concatenate([jnp.zeros_like(axis[:, i]), axis[:, i]], -1))
    d = d.replace(subtree_com=subtree_com, cdof=jnp.stack(cdof, 1).reshape(-1, 6))
    return P.replace_impl(d, cinert=cinert)


def crb(m, d):
    """`smooth.crb`: composite inertias (a body's is its own cinert; the world's is zero) and the
    mass matrix M (MJX's `make_m` layout, dof armature on the diagonal)."""
    cinert = P.impl(d).cinert
    body = jnp.concatenate([jnp.zeros_like(cinert[:1]), cinert[1:]])
    crb_cdof = inert_mul(jnp.repeat(cinert[1:], BLOCK, axis=0), d.cdof)
    return P.replace_impl(d, crb=body, M=P.support.make_m(m, crb_cdof, d.cdof, m.dof_armature))


def com_vel(m, d):
    """`smooth.com_vel`: body velocities cvel (the world's is zero) and cdof_dot."""
    nb = int(m.nbody) - 1
    cdof, qvel = d.cdof.reshape(nb, BLOCK, 6), d.qvel.reshape(nb, BLOCK)
    cvel = cdof[:, 0] * qvel[:, :1]
    dots = [jnp.zeros_like(cvel)]  # the first dof moves against the resting world
    for i in range(1, BLOCK):
        dots.append(motion_cross(cvel, cdof[:, i]))
        cvel = cvel + cdof[:, i] * qvel[:, i:i + 1]
    return d.replace(cvel=jnp.concatenate([jnp.zeros_like(cvel[:1]), cvel]),
                     cdof_dot=jnp.stack(dots, 1).reshape(-1, 6))


def rne(m, d):
    """`smooth.rne` without the acceleration term (flg_acc=False): qfrc_bias (N, N m)."""
    nb = int(m.nbody) - 1
    if m.opt.disableflags & P.DisableBit.GRAVITY:
        g = jnp.zeros(6, d.qvel.dtype)
    else:
        g = jnp.concatenate([jnp.zeros(3, d.qvel.dtype), -m.opt.gravity])
    cdof_dot, qvel = d.cdof_dot.reshape(nb, BLOCK, 6), d.qvel.reshape(nb, BLOCK)
    cacc = g + jnp.sum(cdof_dot * qvel[..., None], 1)
    cinert, cvel = P.impl(d).cinert[1:], d.cvel[1:]
    frc = inert_mul(cinert, cacc) + motion_cross_force(cvel, inert_mul(cinert, cvel))
    # a body's subtree force is its own: no children
    bias = jnp.sum(d.cdof.reshape(nb, BLOCK, 6) * frc[:, None, :], -1)
    return d.replace(qfrc_bias=bias.reshape(-1))
