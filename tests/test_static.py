"""clothjax.static: the static drape solver against the simulator's forces, a long damped rollout,
and central finite differences of its implicit-function-theorem derivative (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import clothjax as cj
from clothjax.errors import InputError
from clothjax.static import equilibrium_jacobian, solve_static, static_forces
from fitting.drape.specimen import disc_mesh, fold_guess, held_vertices

PARAMS = cj.ClothParams(k_stretch=100.0, k_shear=10.0, k_bend=2e-5, density=0.2, k_drag=2.0)


@pytest.fixture(scope="module")
def drape():
    """A 133-vertex disc (0.15 m) held on a 0.09 m disc, its model and a 5-fold start."""
    mesh = disc_mesh(rings=6)
    model = cj.make_model(mesh, pins=held_vertices(mesh.uv, 0.09))
    return mesh, model, fold_guess(np.asarray(mesh.uv), 5, phase=0.3)


def test_forces_are_the_simulators(drape):
    mesh, model, x0 = drape
    x = jnp.asarray(x0)
    f_sim = jax.jit(lambda x: cj.element_terms(model, PARAMS, x, jnp.zeros_like(x)).f)(x)
    f = jax.jit(lambda x: static_forces(model, PARAMS, x))(x)
    assert np.abs(np.asarray(f - f_sim)).max() < 1e-12 * np.abs(np.asarray(f_sim)).max()


def test_equilibrium_matches_a_long_damped_rollout(drape):
    mesh, model, x0 = drape
    out = cj.simulate(model, PARAMS, cj.initial_state(model, x=jnp.asarray(x0)), dt=0.02, n_frames=20,
                      substeps=25, solver=cj.SolverConfig(jacobian="projected", cg_tol=1e-10, cg_max_iter=5000))
    xs = np.asarray(out.x)
    x_rest = xs[-1]
    assert np.linalg.norm(xs[-1] - xs[-2], axis=1).max() < 2e-6          # the rollout has come to rest
    start = xs[1]                                                         # on its way, still moving
    assert np.linalg.norm(start - x_rest, axis=1).max() > 3e-3
    res = solve_static(model, PARAMS, start)
    assert res.converged and res.min_eigenvalue > 0
    assert np.linalg.norm(res.x - x_rest, axis=1).max() < 1e-4
    assert res.force_residual < 1e-8 * res.weight


def test_ift_derivative_matches_central_differences(drape):
    mesh, model, x0 = drape
    base = solve_static(model, PARAMS, x0)
    assert base.converged
    wrt = ("k_bend", "k_shear", "k_stretch", "density")
    J = equilibrium_jacobian(model, PARAMS, base.x, wrt=wrt)
    for j, name in enumerate(wrt):
        v = float(getattr(PARAMS, name))
        errs = []
        for rel in (1e-3, 1e-4, 1e-5):
            h = rel * v
            xp = solve_static(model, PARAMS.replace(**{name: v + h}), base.x, stability=False, force_tol=1e-11).x
            xm = solve_static(model, PARAMS.replace(**{name: v - h}), base.x, stability=False, force_tol=1e-11).x
            fd = (xp - xm) / (2 * h)
            errs.append(np.abs(fd - J[..., j]).max() / np.abs(J[..., j]).max())
        assert min(errs) < 1e-4, (name, errs)
        assert np.abs(J[..., j]).max() > 0


def test_unsupported_models_raise(drape):
    mesh, _, x0 = drape
    with pytest.raises(InputError, match="holds no vertex"):
        solve_static(cj.make_model(mesh), PARAMS, x0)
    with pytest.raises(InputError, match="colliders"):
        solve_static(cj.make_model(mesh, pins=[0], colliders=[cj.Plane((0, 0, -1), (0, 0, 1))]), PARAMS, x0)
    with pytest.raises(InputError, match="unknown field"):
        equilibrium_jacobian(cj.make_model(mesh, pins=[0]), PARAMS, x0, wrt=("k_nothing",))
