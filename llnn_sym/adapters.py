"""Hand a :class:`~llnn_sym.mechanics.MechanicalSystem` (truth or ROM) to other control tools.

``to_do_mpc_model``          a set-up ``do_mpc.model.Model`` ('continuous', SX)
``acados_model_expressions`` the expressions an ``acados_template.AcadosModel`` needs

Both take an optional input matrix (n, n_u): the controller's inputs v act as
the physical force u = input_matrix v, so a controller that pushes only some
DOFs has only those inputs. Neither function imports torch; do-mpc is imported
only when its adapter is called.
"""
from __future__ import annotations

import re

import casadi as ca

from .errors import UserError
from .mechanics import MechanicalSystem
from .mpc import actuation_matrix


def to_do_mpc_model(system: MechanicalSystem, input_matrix=None):
    """A set-up continuous-time ``do_mpc.model.Model`` of a system, in SX.

    Parameters
    ----------
    system : MechanicalSystem
        The truth or a ROM; rebuilt with SX symbols so do-mpc's own
        derivatives and linearization work on scalar expressions.
    input_matrix : (n, n_u) array_like, optional
        Physical force = input_matrix @ u; identity (n_u = n) if omitted.

    Returns
    -------
    do_mpc.model.Model
        States ``x`` (2m,) = [q; qdot] in the system's (latent) coordinates,
        inputs ``u`` (n_u,), and the expressions ``y`` (2n,) = decoded
        [q; qdot] and ``u_phys`` (n,) = the physical force, for costs and bounds.
    """
    import do_mpc  # optional dependency (the "mpc" extra)

    B = ca.DM(actuation_matrix(system, input_matrix))
    sx = system.with_sym("SX")
    model = do_mpc.model.Model("continuous", "SX")
    x = model.set_variable("_x", "x", shape=(2 * sx.m, 1))
    v = model.set_variable("_u", "u", shape=(B.shape[1], 1))
    model.set_expression("y", sx.output(x))
    model.set_expression("u_phys", ca.mtimes(B, v))
    model.set_rhs("x", sx.ode(x, ca.mtimes(B, v)))
    model.setup()
    return model


def acados_model_expressions(system: MechanicalSystem, input_matrix=None, name: str | None = None) -> dict:
    """The CasADi expressions of an ``acados_template.AcadosModel``.

    Use as ``model = AcadosModel(); for k, v in d.items(): setattr(model, k, v)``.

    Parameters
    ----------
    system : MechanicalSystem
    input_matrix : (n, n_u) array_like, optional
        Physical force = input_matrix @ u; identity if omitted.
    name : str, optional
        Model name (a C identifier; acados names its generated files after it).
        Default: the system's name with non-identifier characters replaced by ``_``.

    Returns
    -------
    dict
        ``x`` (2m,) SX, ``xdot`` (2m,) SX, ``u`` (n_u,) SX,
        ``f_expl_expr`` = ode(x, B u) (2m,), ``f_impl_expr`` = the implicit
        residual (2m,), zero when xdot = f_expl (it contains no inverse of M),
        and ``name``.
    """
    B = ca.DM(actuation_matrix(system, input_matrix))
    sx = system.with_sym("SX")
    x, xdot = ca.SX.sym("x", 2 * sx.m), ca.SX.sym("xdot", 2 * sx.m)
    v = ca.SX.sym("u", B.shape[1])
    f_expl = sx.ode(x, ca.mtimes(B, v))
    f_impl = sx.ode_implicit(xdot, x, ca.mtimes(B, v))
    name = name or re.sub(r"\W", "_", system.name)
    if not re.fullmatch(r"[A-Za-z_]\w*", name):
        raise UserError(f"acados model name {name!r} is not a C identifier")
    return dict(x=x, xdot=xdot, u=v, f_expl_expr=f_expl, f_impl_expr=f_impl, name=name)
