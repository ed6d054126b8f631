"""MJX's forward pass with the Newton solver's Hessian factorised body block by body block.

MJX's Newton solver (``mujoco/mjx/_src/solver.py``) factors the whole nv x nv Hessian
``H = M + J^T D J`` with one dense Cholesky per iteration. In the vision scene nv = 48 (4 drones
and 4 landmarks, all free bodies), and on a GPU those batched 48 x 48 factorisations and
triangular solves were the largest single cost of the env step (``docs/benchmarks.md``).

Here every body is a free joint hanging from the world, so ``M`` is block diagonal in 6 x 6
blocks, and ``J^T D J`` couples two bodies only through a contact pair between them. Landmarks
touch drones and the ground but never each other, so each landmark's block of ``H`` is coupled
to the drones alone: eliminating the landmarks first (a block Cholesky: their 6 x 6 blocks, then
the Schur complement on the drones' 6A x 6A block) solves the same system with a 24 x 24 dense
factorisation instead of 48 x 48. Everything else is MJX's own code: warm start, iterations,
tolerances, the line search and the constraint update. In exact arithmetic the result is MJX's;
in float32 it differs by rounding (``tests/test_env.py`` compares them).

Measured on an H100 (docs/physics.md): 11 % faster physics at 20 envs, 12 % slower at 8192, where
the leaf contractions below compile to slow reduce fusions; hence opt-in (``contact_solve``).
``plan_for`` returns None (use ``mjx.forward``) for any model this does not fit.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax.scipy.linalg import cho_factor, cho_solve
from mujoco import mjx
from mujoco.mjx._src import collision_driver, math as mjx_math, sensor, solver as mjx_solver, support
from mujoco.mjx._src.types import ConeType, DisableBit, SolverType


@dataclasses.dataclass(frozen=True)
class BlockPlan:
    """Static dof layout: a dense hub (the drones) and leaf bodies coupled to the hub only."""

    hub: int  # the first `hub` dofs form the dense block
    num_leaves: int  # 6-dof leaf bodies, one after the other from dof `hub` on


def plan_for(mj_model: mujoco.MjModel, hub_bodies: int) -> BlockPlan | None:
    """The block layout of ``mj_model``: bodies 1..hub_bodies are the hub, later bodies leaves.

    None unless every body is a free joint on the world (so M is block diagonal), the solver is
    Newton with pyramidal cones, and no candidate contact pair joins two leaf bodies.
    """
    m = mj_model
    nb = m.nbody - 1
    if nb <= hub_bodies or m.opt.solver != mujoco.mjtSolver.mjSOL_NEWTON:
        return None
    if m.opt.cone != mujoco.mjtCone.mjCONE_PYRAMIDAL or m.nsensor or m.neq or m.ntendon:
        return None
    free = int(mujoco.mjtJoint.mjJNT_FREE)
    for b in range(1, m.nbody):
        if m.body_parentid[b] != 0 or m.body_jntnum[b] != 1 or m.jnt_type[m.body_jntadr[b]] != free:
            return None
        if m.body_dofadr[b] != 6 * (b - 1):
            return None
    pairs = np.array([(g1, g2) for g1, g2, _ in collision_driver.geom_pairs(m)], np.int64).reshape(-1, 2)
    bodies = np.asarray(m.geom_bodyid)[pairs]  # [candidate pairs, 2]
    leaf = bodies > hub_bodies
    if np.any(leaf[:, 0] & leaf[:, 1] & (bodies[:, 0] != bodies[:, 1])):
        return None
    return BlockPlan(hub=6 * hub_bodies, num_leaves=nb - hub_bodies)


def _sym(a):
    return 0.5 * (a + jnp.swapaxes(a, -1, -2))


def _small_cholesky_solve(a: jax.Array, b: jax.Array) -> jax.Array:
    """``a^-1 b`` for a stack of small SPD matrices a [L, n, n], b [L, n, k], written out element
    by element (n = 6 here), so XLA fuses it instead of calling a solver library per 6 x 6 block."""
    n = a.shape[-1]
    low = [[None] * n for _ in range(n)]
    for j in range(n):
        diag = a[:, j, j] - sum(low[j][k] * low[j][k] for k in range(j)) if j else a[:, j, j]
        low[j][j] = jnp.sqrt(diag)
        inv = 1.0 / low[j][j]
        for i in range(j + 1, n):
            off = a[:, i, j] - sum(low[i][k] * low[j][k] for k in range(j)) if j else a[:, i, j]
            low[i][j] = off * inv
    y = []
    for i in range(n):  # L y = b
        acc = b[:, i] - sum(low[i][k][:, None] * y[k] for k in range(i)) if i else b[:, i]
        y.append(acc / low[i][i][:, None])
    x = [None] * n
    for i in reversed(range(n)):  # L^T x = y
        acc = y[i] - sum(low[k][i][:, None] * x[k] for k in range(i + 1, n)) if i < n - 1 else y[i]
        x[i] = acc / low[i][i][:, None]
    return jnp.stack(x, axis=1)


def hessian_solve(mass: jax.Array, jac: jax.Array, weight: jax.Array, rhs: jax.Array, plan: BlockPlan) -> jax.Array:
    """``(M + J^T diag(w) J)^{-1} rhs`` by eliminating the leaf blocks first.

    mass [nv, nv] (block diagonal), jac [nefc, nv], weight [nefc], rhs [nv]; the leaves are the
    6-dof blocks after the hub's ``plan.hub`` dofs.
    """
    h, n_leaf = plan.hub, plan.num_leaves
    j_hub, jw_hub = jac[:, :h], jac[:, :h] * weight[:, None]
    j_leaf = jac[:, h:].reshape(-1, n_leaf, 6)  # [nefc, L, 6]
    h_hub = _sym(mass[:h, :h] + jw_hub.T @ j_hub)  # [h, h]
    m_leaf = jnp.stack([mass[s : s + 6, s : s + 6] for s in range(h, h + 6 * n_leaf, 6)])  # [L, 6, 6]
    h_leaf = _sym(m_leaf + jnp.einsum("rli,r,rlj->lij", j_leaf, weight, j_leaf))
    h_cross = jnp.einsum("rli,rh->lih", j_leaf, jw_hub)  # [L, 6, h]: leaf rows, hub columns
    g_leaf = rhs[h:].reshape(n_leaf, 6)
    # Leaf solves: H_ll^-1 [H_lh | g_l], one multi-right-hand-side solve per leaf.
    x = _small_cholesky_solve(h_leaf, jnp.concatenate([h_cross, g_leaf[..., None]], -1))
    x_cross, y_leaf = x[..., :h], x[..., h]  # [L, 6, h], [L, 6]
    schur = _sym(h_hub - jnp.einsum("lih,lik->hk", h_cross, x_cross))
    g_hub = rhs[:h] - jnp.einsum("lih,li->h", h_cross, y_leaf)
    x_hub = cho_solve(cho_factor(schur, lower=True), g_hub)
    x_leaf = y_leaf - jnp.einsum("lih,h->li", x_cross, x_hub)
    return jnp.concatenate([x_hub, x_leaf.reshape(-1)])


def _update_gradient(m, d, ctx, plan: BlockPlan):
    """MJX's Newton ``_update_gradient`` (pyramidal cones) with ``hessian_solve``."""
    with jax.named_scope("_update_gradient"):
        grad = ctx.Ma - d.qfrc_smooth - ctx.qfrc_constraint
        mgrad = hessian_solve(support.full_m(m, d), d._impl.efc_J, d._impl.efc_D * ctx.active, grad, plan)
        return ctx.replace(grad=grad, Mgrad=mgrad)


def solve(m, d, plan: BlockPlan):
    """MJX's ``solver.solve`` for Newton / pyramidal cones, with the block Hessian solve."""
    if m.opt.solver != SolverType.NEWTON or m.opt.cone != ConeType.PYRAMIDAL:
        raise ValueError("the block Hessian solve is for the Newton solver with pyramidal cones")
    ctx_cls = mjx_solver.Context

    def cond(ctx):
        improvement = mjx_solver._rescale(m, d, ctx.prev_cost - ctx.cost)
        gradient = mjx_solver._rescale(m, d, mjx_math.norm(ctx.grad))
        done = ctx.solver_niter >= m.opt.iterations
        done |= improvement < m.opt.tolerance
        done |= gradient < m.opt.tolerance
        return ~done

    def body(ctx):
        ctx = mjx_solver._linesearch(m, d, ctx)
        ctx = mjx_solver._update_constraint(m, d, ctx)
        ctx = _update_gradient(m, d, ctx, plan)
        return ctx.replace(search=-ctx.Mgrad, solver_niter=ctx.solver_niter + 1)

    qacc = d.qacc_smooth
    if not m.opt.disableflags & DisableBit.WARMSTART:
        warm = ctx_cls.create(m, d.replace(qacc=d.qacc_warmstart), grad=False)
        smth = ctx_cls.create(m, d.replace(qacc=d.qacc_smooth), grad=False)
        qacc = jnp.where(warm.cost < smth.cost, d.qacc_warmstart, d.qacc_smooth)
    d = d.replace(qacc=qacc)
    ctx = ctx_cls.create(m, d, grad=False)
    ctx = _update_gradient(m, d, ctx, plan)
    ctx = ctx.replace(search=-ctx.Mgrad)  # as Context.create(grad=True)
    if m.opt.iterations == 1:
        ctx = body(ctx)
    else:
        ctx = jax.lax.while_loop(cond, body, ctx)
    return d.tree_replace({"qfrc_constraint": ctx.qfrc_constraint, "qacc": ctx.qacc, "_impl.efc_force": ctx.efc_force})


def forward(m, d, plan: BlockPlan | None):
    """``mjx.forward`` (JAX implementation); with a plan, the solve factorises by body blocks."""
    if plan is None:
        return mjx.forward(m, d)
    with jax.named_scope("forward"):
        d = mjx.fwd_position(m, d)
        d = sensor.sensor_pos(m, d)
        d = mjx.fwd_velocity(m, d)
        d = sensor.sensor_vel(m, d)
        d = mjx.fwd_actuation(m, d)
        d = mjx.fwd_acceleration(m, d)
        if d._impl.efc_J.size == 0:
            return d.replace(qacc=d.qacc_smooth)
        with jax.named_scope("solve"):
            d = solve(m, d, plan)
        return sensor.sensor_acc(m, d)
