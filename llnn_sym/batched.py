"""Batched ROM functions: ``ode``, its Jacobian and an RK4 step on B states at once.

    ode_batch(x (2m, B), u (n, B)) -> xdot (2m, B)                  column j = ode(x_j, u_j)
    ode_jacobian_batch(x, u) -> dxdot_dx (2m, 2m B), dxdot_du (2m, n B)
                                 columns 2m j .. 2m j + 2m - 1 (n j .. n j + n - 1) are the
                                 Jacobian of ode at state j with respect to x_j (u_j)
    rk4_step_batch(x, u, dt (1, 1)) -> x_next (2m, B)               one classical RK4 step of
                                 length dt, u held constant (``integrate.discretize``'s "rk4")

B is fixed when the functions are built (``llnn export --batch B``). The networks act on
(width, B) matrices, so every layer is one matrix-matrix product and each weight is read
once per batch and sweep instead of once per state (``casadi.Function.map`` of the
one-state ``ode`` re-reads them for every state). The physics is the one of
:class:`~llnn_sym.mechanics.MechanicalSystem` (``_bias_expr``, ``_generalized_input``,
the damping laws), evaluated on :class:`_Columns`: the same interface with energies summed
over the columns (the states are independent, so the gradient of the sum is the gradient
of each state's energy), V's gradient and Hessian-vector product by the fused sweeps of
:meth:`~llnn_sym.nets.MLP.gradient_and_hvp` on all columns at once, and the mass matrix as
m x m entries, each a (1, B) row. The
m x m mass solves are a Cholesky factorization and two triangular substitutions written
out entry by entry, each operation vectorized over the B columns. The columns are evaluated
:data:`CHUNK` at a time (one chunk function called per chunk), so the (width, chunk)
intermediates stay in cache.

Supported: the structured kinetic energy, ``hessian``, ``reference`` and ``constant`` damping,
the linear manifold, with or without a polynomial potential (its derivatives in closed form on
all columns, :mod:`llnn_sym.polynomial`);
:func:`batch_unsupported` names what else a model uses.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from .architecture import ModelConfig
from .integrate import explicit_steps
from .mechanics import _INNER, ConstantDamping, MechanicalSystem, RayleighDamping
from .nets import mlp_from_arrays
from .polynomial import polynomial_tangents
from .rom import cholesky_entries, potential_tensors, renamed, rom_from_arrays

#: name -> (input names, output names) of the batched functions of an exported ROM folder
BATCH_CONTRACT: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "ode_batch": (("x", "u"), ("xdot",)),
    "ode_jacobian_batch": (("x", "u"), ("dxdot_dx", "dxdot_du")),
    "rk4_step_batch": (("x", "u", "dt"), ("x_next",)),
}
#: the batch size ``llnn export`` builds them for unless told otherwise
DEFAULT_BATCH = 256
#: columns evaluated together inside a batched function (measured fastest with the fused elementwise
#: code, 6.3 against 6.7-7.1 us per state at 128 columns: `benchmarks/RESULTS.md`)
CHUNK = 64


def batch_unsupported(config: ModelConfig) -> str | None:
    """Why the batched functions cannot be built for ``config`` (None if they can)."""
    reasons = [text for bad, text in (
        (config.kinetic != "structured", f"model.kinetic = {config.kinetic!r} (only 'structured')"),
        (config.damping == "quadratic", f"model.damping = {config.damping!r} (only 'hessian', 'reference' and 'constant')"),
        (config.manifold != "linear", f"model.manifold = {config.manifold!r} (only 'linear')"),
    ) if bad]
    return None if not reasons else "batched functions not supported for " + ", ".join(reasons)


class _Columns:
    """The part of the :class:`MechanicalSystem` interface that ``_bias_expr``,
    ``_generalized_input`` and the damping laws use, for B states as the columns of
    Z (m, B); ``mass`` is M(Z) as m x m entries, each (1, B), ``potential_derivatives``
    ``(Z, V=None) -> (dV/dZ, (d2V/dZ2) V or None)`` column by column."""

    _bias_expr = MechanicalSystem._bias_expr
    _generalized_input = MechanicalSystem._generalized_input
    _potential_gradient = MechanicalSystem._potential_gradient
    _stiffness_times = MechanicalSystem._stiffness_times

    def __init__(self, system: MechanicalSystem, mass: list[list], potential_derivatives):
        self.system, self.mass, self.potential_derivatives = system, mass, potential_derivatives
        self.decoder, self.damping = system.decoder, system.damping

    def _mass_times(self, Z, Zdot, V):
        """M(z_j) v_j for every column j, (m, B)."""
        m = len(self.mass)
        return ca.vertcat(*[sum(self.mass[i][k] * V[k, :] for k in range(m)) for i in range(m)])

    def _kinetic_expr(self, Z, Zdot):
        """Sum over the columns of 1/2 zdot_j^T M(z_j) zdot_j."""
        return 0.5 * ca.sum2(ca.sum1(Zdot * self._mass_times(Z, Zdot, Zdot)))


def structured_mass_entries(kinetic_net, m: int, kinetic_scale: float, epsilon: float, rows: bool = False):
    """``Z -> M(Z)`` as m x m entries (1, B): kinetic_scale (L L^T + epsilon I), L from the network
    (its layers in the ``rows`` layout or not: :meth:`llnn_sym.nets.MLP.__call__`)."""

    def entries(Z):
        L = cholesky_entries(kinetic_net(Z, rows), m)
        return [[kinetic_scale * (sum(L[i, k] * L[j, k] for k in range(min(i, j) + 1))
                                  + (epsilon if i == j else 0)) for j in range(m)] for i in range(m)]

    return entries


def cholesky_solve(M: list[list], b):
    """M_j^-1 b_j for every column j: M given as m x m entries (1, B), symmetric positive definite."""
    m = len(M)
    L, inv = {}, []
    for j in range(m):
        inv.append(1 / ca.sqrt(M[j][j] - sum(L[j, k] * L[j, k] for k in range(j))))
        L[j, j] = 1 / inv[j]
        for i in range(j + 1, m):
            L[i, j] = (M[i][j] - sum(L[i, k] * L[j, k] for k in range(j))) * inv[j]
    y = []
    for i in range(m):  # L y = b
        y.append((b[i, :] - sum(L[i, k] * y[k] for k in range(i))) * inv[i])
    a = [None] * m
    for i in reversed(range(m)):  # L^T a = y
        a[i] = (y[i] - sum(L[k, i] * a[k] for k in range(i + 1, m))) * inv[i]
    return ca.vertcat(*a)


class _BatchedModel:
    """The pieces of a batched ode for ``config`` and ``arrays`` (see :func:`batched_ode`):
    the system, M(Z) as entries and V's fused sweeps, the networks' layers in the ``rows``
    or columns layout (:func:`llnn_sym.nets._layer`)."""

    def __init__(self, config: ModelConfig, arrays, rows: bool):
        reason = batch_unsupported(config)
        if reason is not None:
            raise ValueError(reason)
        self.system = system = rom_from_arrays(config, arrays, "MX")
        assert isinstance(system.damping, (ConstantDamping, RayleighDamping))
        p, self.rows = system.params, rows
        kinetic = mlp_from_arrays(arrays, "kinetic", config.layer_sizes("kinetic"), config.activation)
        self.kinetic_mass = structured_mass_entries(kinetic, system.m, p["kinetic_scale"], p["mass_epsilon"], rows)
        self.potential = mlp_from_arrays(arrays, "potential", config.layer_sizes("potential"), config.activation)
        self.energy_scale = p["energy_scale"]  # V = energy_scale * (network + polynomial)
        self.tensors = potential_tensors(config, arrays)

    def potential_derivatives(self, Z, V=None):
        """(dV/dZ, (d2V/dZ2) V or None), (m, B) each: the rebuilt system's, in this layout."""
        return self.system.potential_derivatives(Z, V, self.rows)

    def potential_tangents(self, Z, V=None):
        """dV/dZ, K V and their tangents along each z_k, K = d2V/dZ2:
        ``(G, KV, [K e_k], [(dK/dz_k) V])`` (m, B) each, the second and last None without V
        (:meth:`llnn_sym.nets.MLP.hessian_tangents`, :func:`~llnn_sym.polynomial.polynomial_tangents`)."""
        parts = [self.potential.hessian_tangents(Z, V, self.rows)]
        if self.tensors:
            parts.append(polynomial_tangents(self.tensors, Z, V))
        total = lambda es: None if es[0] is None else [sum(t) for t in zip(*es)] if isinstance(es[0], list) \
            else sum(es)  # noqa: E731
        scaled = lambda e: None if e is None else [self.energy_scale * t for t in e] if isinstance(e, list) \
            else self.energy_scale * e  # noqa: E731
        return tuple(scaled(total(es)) for es in zip(*parts))

    def ode(self, Z, Zd, U, potential_derivatives=None):
        """xdot (2m, B) at the columns of Z, Zd (m, B) and U (n, B); V's derivatives by
        ``potential_derivatives`` (same signature as the method) if given."""
        columns = _Columns(self.system, self.kinetic_mass(Z), potential_derivatives or self.potential_derivatives)
        rhs = columns._generalized_input(Z, U) - columns._bias_expr(Z, Zd)
        return ca.vertcat(Zd, cholesky_solve(columns.mass, rhs))


def batched_ode(config: ModelConfig, arrays, batch: int, chunk: int = CHUNK, rows: bool = False) -> ca.Function:
    """``ode_batch(x (2m, batch), u (n, batch)) -> xdot (2m, batch)`` as an MX function.

    The states are evaluated ``chunk`` columns at a time (one function called per chunk), so
    the intermediate (width, chunk) matrices stay in cache; ``chunk >= batch``: one flat graph.
    ``rows``: the networks' layers act on the states as rows (faster in CasADi's virtual
    machine, slower compiled: :func:`llnn_sym.nets._layer`).

    Raises
    ------
    ValueError
        If ``batch`` < 1 or :func:`batch_unsupported` names a reason.
    """
    if batch < 1:
        raise ValueError(f"batch size {batch}: expected >= 1")
    model = _BatchedModel(config, arrays, rows)
    m, n = config.m, config.n

    def chunk_ode(size: int) -> ca.Function:
        """ode on ``size`` columns, one flat graph (constant transposes folded)."""
        Z, Zd, U = ca.MX.sym("z", m, size), ca.MX.sym("zdot", m, size), ca.MX.sym("u", n, size)
        inner = ca.Function("ode_qv", [Z, Zd, U], [model.ode(Z, Zd, U)], _INNER)
        X, U = ca.MX.sym("x", 2 * m, size), ca.MX.sym("u", n, size)
        name = "ode_batch" if size == batch else f"ode_chunk{size}"
        return renamed(ca.Function(name, [X, U], [inner(X[:m, :], X[m:, :], U)]), name, BATCH_CONTRACT["ode_batch"])

    if chunk >= batch:
        return chunk_ode(batch)
    # consecutive chunks of columns through one (or, for a remainder, two) compiled chunk function(s)
    X, U = ca.MX.sym("x", 2 * m, batch), ca.MX.sym("u", n, batch)
    edges = list(range(0, batch, chunk)) + [batch]
    kernels = {size: chunk_ode(size) for size in {b - a for a, b in zip(edges[:-1], edges[1:])}}
    parts = [kernels[b - a](X[:, a:b], U[:, a:b]) for a, b in zip(edges[:-1], edges[1:])]
    return ca.Function("ode_batch", [X, U], [ca.horzcat(*parts)], *map(list, BATCH_CONTRACT["ode_batch"]))


def batched_linearization(config: ModelConfig, arrays, batch: int, input_matrix, rows: bool = False) -> ca.Function:
    """``lin(x (2m, batch), v (n_v, batch)) -> (xdot (2m, batch), dxdot_dx (2m, 2m batch),
    dxdot_dv (2m, n_v batch))``: the ode at the forces u = input_matrix v (n, n_v) and its
    Jacobians per state (columns as in :func:`column_jacobians`), one MX graph.

    The ode takes V's gradient G and Hessian-vector product K zdot as placeholders, which the
    chain rule fills: their tangents along z_k are K e_k and the third derivative of V along
    zdot and e_k, along zdot_k the same K e_k, all from one Taylor-mode sweep
    (:meth:`llnn_sym.nets.MLP.hessian_tangents`). V's 128 x 128 layers so cost 1 + 2m
    products each way and state (20 for m = 2, against 32 by :func:`column_jacobians` of
    :func:`batched_ode`, whose forward derivative re-derives K e_k along zdot).
    ``rows``: the virtual machine's form (:func:`llnn_sym.nets._layer`: states as rows, the
    products by CasADi's BLAS plugin, the sweep a called function); else columns, all inlined,
    for code generation.

    Raises
    ------
    ValueError
        As :func:`batched_ode`.
    """
    if batch < 1:
        raise ValueError(f"batch size {batch}: expected >= 1")
    model, m = _BatchedModel(config, arrays, rows), config.m
    B = ca.sparsify(ca.DM(input_matrix))
    Z, Zd, V = ca.MX.sym("z", m, batch), ca.MX.sym("zdot", m, batch), ca.MX.sym("v", B.size2(), batch)
    G, KV = ca.MX.sym("grad", m, batch), ca.MX.sym("hvp", m, batch)
    along = []  # the v V's Hessian is applied to: zdot, or nothing

    def placeholders(Zq, Vq=None):
        if Zq is not Z or (Vq is not None and Vq is not Zd):
            raise AssertionError("the ode asked V's derivatives at other states than its own")
        along.append(Vq)
        return G, None if Vq is None else KV

    ode = ca.Function("ode_of_derivatives", [Z, Zd, V, G, KV], [model.ode(Z, Zd, ca.mtimes(B, V), placeholders)])
    hvp = any(a is not None for a in along)
    X = ca.MX.sym("x", 2 * m, batch)
    f = ode.call([X[:m, :], X[m:, :], V, G, KV], True, False)[0]
    Zs, Vs = ca.MX.sym("z", m, batch), ca.MX.sym("zdot", m, batch)
    sweep = model.potential_tangents(Zs, Vs if hvp else None)
    flat = [sweep[0], *sweep[2]] + ([sweep[1], *sweep[3]] if hvp else [])
    # rows: its own function, called, as the outer graph's cse would rebuild its products without
    # their BLAS plugin (llnn_sym.nets.VM_BLAS); columns (compiled): inlined, 15 % faster in C
    out = ca.Function("potential_tangents", [Zs, Vs], flat).call([X[:m, :], X[m:, :]], not rows, False)
    grad, dG = out[0], list(out[1:m + 1])
    hvp_value, dKV = (out[m + 1], list(out[m + 2:])) if hvp else (None, None)
    # the placeholders' tangents along z_1..z_m, zdot_1..zdot_m, v_1..v_nv
    chained = [(G, dG + [None] * (m + B.size2()))]
    if hvp:
        chained.append((KV, dKV + dG + [None] * B.size2()))
    jacobians = column_jacobians(f, X, V, chained)
    values = [grad] + ([hvp_value] if hvp else [])
    outputs = ca.substitute([f, *jacobians], [G, KV][:len(values)], values)
    return ca.Function("ode_linearization_batch", [X, V], outputs, ["x", "v"], ["xdot", "dxdot_dx", "dxdot_dv"],
                       {"cse": True})


def column_jacobians(Y: ca.MX, X: ca.MX, U: ca.MX, chained=()) -> tuple[ca.MX, ca.MX]:
    """The Jacobians of an expression acting on each column on its own, all columns at once.

    Y (c, B) is an expression of the symbols X (a, B) and U (b, B), its column j a function of
    column j of X and U alone. It is differentiated forward in the same graph (the tangents
    reuse its intermediate values) in a + b directions, direction k seeding row k of every
    column (structurally sparse seeds: a tangent that cannot depend on a direction is not
    computed). ``chained``: pairs (S, dS) of a symbol S (s, B) that Y uses in place of an
    expression of X and U (substituted later) and that expression's tangents, a list of a + b
    (s, B) expressions or None (zero), one per direction: the chain rule through S.

    Returns
    -------
    (dY_dX (c, a B), dY_dU (c, b B))
        Columns a j .. a j + a - 1 (b j .. b j + b - 1) are the Jacobian of column j of Y
        with respect to column j of X (of U).
    """
    a, b, batch = X.size1(), U.size1(), X.size2()
    eye = ca.DM.eye(a + b)
    tangent = lambda S, dS: ca.vec(ca.DM(*S.shape) if dS is None else dS)  # noqa: E731
    seeds = [[ca.vertcat(ca.vec(eye[:a, [k] * batch]), ca.vec(eye[a:, [k] * batch]),
                         *[tangent(S, dS[k]) for S, dS in chained])] for k in range(a + b)]
    inputs = ca.vertcat(ca.vec(X), ca.vec(U), *[ca.vec(S) for S, _ in chained])
    tangents = [ca.reshape(t[0], Y.size1(), batch) for t in ca.forward([ca.vec(Y)], [inputs], seeds)]
    by_state = lambda ds: ca.reshape(ca.vertcat(*ds), Y.size1(), len(ds) * batch)  # noqa: E731
    return by_state(tangents[:a]), by_state(tangents[a:])


def batched_functions(config: ModelConfig, arrays, batch: int, chunk: int = CHUNK) -> dict[str, ca.Function]:
    """The functions of :data:`BATCH_CONTRACT` for ``batch`` states, as MX functions
    (``ode_batch`` by :func:`batched_ode`, which raises the ValueError of a bad batch or model)."""
    ode = batched_ode(config, arrays, batch, chunk)
    m, n = config.m, config.n
    X, U = ca.MX.sym("x", 2 * m, batch), ca.MX.sym("u", n, batch)
    jacobian = renamed(ca.Function("ode_jacobian_batch", [X, U], list(column_jacobians(ode(X, U), X, U))),
                       "ode_jacobian_batch", BATCH_CONTRACT["ode_jacobian_batch"])

    dt = ca.MX.sym("dt")
    rk4 = ca.Function("rk4_step_batch", [X, U, dt], [explicit_steps(ode, X, U, dt)],
                      list(BATCH_CONTRACT["rk4_step_batch"][0]), list(BATCH_CONTRACT["rk4_step_batch"][1]),
                      {"cse": True})
    return {"ode_batch": ode, "ode_jacobian_batch": jacobian, "rk4_step_batch": rk4}


def batch_arguments(x, u, batch: int, dt: float = 0.01) -> dict[str, list]:
    """The inputs of each batched function from states x (2m, count) and forces u (n, count),
    their columns repeated or cut to ``batch``."""
    take = np.arange(batch) % x.shape[1]
    xb, ub = np.asarray(x, float)[:, take], np.asarray(u, float)[:, take]
    return {"ode_batch": [xb, ub], "ode_jacobian_batch": [xb, ub], "rk4_step_batch": [xb, ub, np.array([[dt]])]}


def one_state_reference(ode: ca.Function, name: str, args: list) -> list:
    """What the batched function ``name`` must return on ``args``, from the one-state ``ode``
    (each column on its own: the Jacobians by ``ode.jacobian()``, RK4 written out)."""
    x, u = args[0], args[1]
    count, f = x.shape[1], ode.map(x.shape[1])
    if name == "ode_batch":
        return [np.array(f(x, u), float)]
    if name == "ode_jacobian_batch":
        jac = ode.jacobian().map(count)
        dx, du = (np.array(j, float) for j in jac(x, u, f(x, u)))
        return [dx, du]
    h = float(args[2][0, 0])
    k1 = np.array(f(x, u))
    k2 = np.array(f(x + h / 2 * k1, u))
    k3 = np.array(f(x + h / 2 * k2, u))
    k4 = np.array(f(x + h * k3, u))
    return [x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)]


def batch_differences(batched: dict[str, ca.Function], ode: ca.Function, x, u) -> dict[str, float]:
    """max |batched - one-state| / max |one-state| of every batched function, on the states
    x (2m, count) and forces u (n, count) (repeated or cut to the batch size)."""
    batch = batched["ode_batch"].size2_in(0)
    out = {}
    for name, args in batch_arguments(x, u, batch).items():
        got = batched[name](*args)
        got = [np.array(g, float) for g in (got if isinstance(got, (list, tuple)) else [got])]
        want = one_state_reference(ode, name, args)
        scale = max(float(np.max(np.abs(w))) for w in want)
        diff = max(float(np.max(np.abs(g - w))) if np.all(np.isfinite(g)) else np.inf for g, w in zip(got, want))
        out[name] = diff / max(scale, 1e-300)
    return out
