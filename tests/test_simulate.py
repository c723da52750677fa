"""Rollouts: frames, handles, pins, failure codes, vmap, saving."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import clothjax as cj

N = 4
MESH = cj.grid_mesh(N, N, 0.4, 0.4)
TOP = [N * (N + 1), (N + 1) * (N + 1) - 1]


def _run(model=None, state=None, control=None, **kw):
    model = model or cj.make_model(MESH, pins=TOP)
    state = state or cj.initial_state(model)
    return cj.simulate(model, cj.ClothParams(), state, control, dt=5e-3, n_frames=4, substeps=5, **kw)


def test_frames_and_statistics_shapes_and_pins():
    out = _run()
    assert out.x.shape == (4, MESH.n_vertices, 3) and out.stats.t.shape == (20,)
    np.testing.assert_allclose(np.asarray(out.times), 5e-3 * 5 * np.arange(1, 5))
    np.testing.assert_allclose(np.asarray(out.x[-1, TOP]), np.asarray(MESH.x_rest[np.array(TOP)]), atol=1e-14)
    assert float(out.x[-1, 0, 2]) < -1e-3          # the free corner falls
    assert bool(np.all(out.stats.cg_converged)) and int(out.result) == cj.SUCCESS
    # gravitational energy is released, kinetic energy appears
    assert float(out.stats.e_gravity[-1]) < float(out.stats.e_gravity[0])
    assert float(out.stats.e_kinetic[-1]) > 0


def test_scripted_handle_follows_its_trajectory():
    model = cj.make_model(MESH, pins=[TOP[1]])
    corner = TOP[0]
    start = np.asarray(MESH.x_rest[corner])
    keys = np.stack([start, start + np.array([0.1, 0.0, 0.2])])[:, None, :]
    control = cj.make_control([corner], [0.0, 0.1], keys, n_vertices=MESH.n_vertices)
    out = _run(model=model, control=control)
    for k, t in enumerate(np.asarray(out.times)):
        expect = start + min(t / 0.1, 1.0) * np.array([0.1, 0.0, 0.2])
        np.testing.assert_allclose(np.asarray(out.x[k, corner]), expect, atol=1e-12)


def test_nan_raises_naming_step_and_term():
    model = cj.make_model(MESH, pins=TOP)
    x = np.asarray(MESH.x_rest).copy()
    x[1] = x[0]                                   # collapse an edge: w_u = 0 -> stretch NaN
    with pytest.raises(cj.SimulationError, match=r"step 0 .*stretch"):
        _run(model=model, state=cj.initial_state(model, x=x))


def test_throw_false_returns_codes_and_vmap_isolates_bad_walker():
    model = cj.make_model(MESH, pins=TOP)
    x = np.asarray(MESH.x_rest).copy()
    bad = x.copy()
    bad[1] = bad[0]
    states = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), cj.initial_state(model, x=x),
                                    cj.initial_state(model, x=bad))
    run = lambda s: cj.simulate(model, cj.ClothParams(), s, dt=5e-3, n_frames=4, substeps=5, throw=False)
    out = jax.vmap(run)(states)
    np.testing.assert_array_equal(np.asarray(out.result), [cj.SUCCESS, cj.NONFINITE])
    np.testing.assert_array_equal(np.asarray(out.failed_step), [-1, 0])
    assert cj.results.FAILURE_TERMS[int(out.failed_term[1])] == "stretch"
    assert np.all(np.isfinite(np.asarray(out.x[0])))
    # the bad walker's state is frozen at its last finite value
    np.testing.assert_allclose(np.asarray(out.x[1, -1]), bad)


@pytest.mark.parametrize("term", ["stretch", "damping", "linear solve"])
def test_failed_term_is_named_from_the_frozen_state(term):
    # A failure in the forces is attributed after the rollout, at the state frozen at the
    # start of the failing step; a failure with finite forces is the linear solve's.
    from clothjax.simulate import _FORCE_TERM_PENDING, _Carry, _name_failed_term

    model = cj.make_model(MESH, pins=TOP)
    x, v = np.asarray(MESH.x_rest).copy(), np.zeros((MESH.n_vertices, 3))
    if term == "stretch":
        x[1] = x[0]
    elif term == "damping":
        v[5] = [0.0, 0.0, np.inf]                 # damping is the first term it reaches
    flags = cj.forces.force_terms_finite(model, cj.ClothParams(), jnp.asarray(x), jnp.asarray(v))
    assert bool(np.all(flags)) == (term == "linear solve")
    carry = _Carry(state=cj.initial_state(model, x=x, v=v), failed_step=jnp.asarray(7),
                   failed_term=jnp.asarray(_FORCE_TERM_PENDING), result=jnp.asarray(cj.NONFINITE),
                   n_done=jnp.asarray(9))
    named = _name_failed_term(model, cj.ClothParams(), carry)
    assert cj.results.FAILURE_TERMS[int(named.failed_term)] == term
    # an already-named failure is left alone
    done = eqx.tree_at(lambda c: c.failed_term, carry, jnp.asarray(0))
    assert int(_name_failed_term(model, cj.ClothParams(), done).failed_term) == 0


def test_bad_arguments_are_rejected():
    model = cj.make_model(MESH, pins=TOP)
    s = cj.initial_state(model)
    with pytest.raises(ValueError, match="dt"):
        cj.simulate(model, cj.ClothParams(), s, dt=-1.0, n_frames=2)
    with pytest.raises(ValueError, match="n_frames"):
        cj.simulate(model, cj.ClothParams(), s, dt=1e-3, n_frames=0)
    with pytest.raises(ValueError, match="integrator"):
        cj.SolverConfig(integrator="rk4")


def test_save_and_export(tmp_path):
    out = _run()
    out.save(tmp_path / "run.npz")
    data = np.load(tmp_path / "run.npz")
    np.testing.assert_allclose(data["x"], np.asarray(out.x))
    assert data["stats_cg_iterations"].shape == (20,)
    paths = cj.export.export_frames(tmp_path / "frames", out.x, MESH.faces, uv=MESH.uv)
    assert len(paths) == 4 and paths[0].exists()


def test_adaptive_run_respects_stretch_limit():
    model = cj.make_model(MESH, pins=TOP)
    res = cj.simulate_adaptive(model, cj.ClothParams(), cj.initial_state(model), t_end=0.05,
                               dt_init=5e-3, dt_max=1e-2, stretch_limit=5e-4, progress=False)
    np.testing.assert_allclose(res.times[-1], 0.05)
    assert np.all(res.dt > 0) and np.isclose(res.dt.sum(), 0.05)
    from clothjax.stretch_shear import stretch_magnitudes
    X = np.moveaxis(res.x[:, np.asarray(MESH.faces)], (2, 3), (0, 1))
    sm = np.stack([np.asarray(stretch_magnitudes(X[..., k, :], MESH.tri_duv_inv)) for k in range(len(res.times))])
    assert np.max(np.abs(np.diff(sm, axis=0))) <= 5e-4 + 1e-12


def test_guess_extrapolation_moves_the_start_not_the_solution():
    with pytest.raises(ValueError, match="guess_extrapolation"):
        cj.SolverConfig(guess_extrapolation=1.5)
    runs = {w: _run(solver=cj.SolverConfig(cg_tol=1e-11, guess_extrapolation=w)) for w in (0.0, 0.5)}
    np.testing.assert_allclose(np.asarray(runs[0.5].x), np.asarray(runs[0.0].x), atol=1e-9)
    # dv_prev carries the step before's Δv, which the extrapolation needs.
    model = cj.make_model(MESH, pins=TOP)
    run = lambda k: cj.simulate(model, cj.ClothParams(), cj.initial_state(model), dt=5e-3, n_frames=k)
    a, b = run(6).final_state, run(7).final_state
    np.testing.assert_array_equal(np.asarray(b.dv_prev), np.asarray(a.dv))
    assert np.abs(np.asarray(b.dv) - np.asarray(a.dv)).max() > 0


def test_active_frames_simulates_a_prefix_and_holds_the_rest():
    # The first k frames equal a k-frame rollout, in value and in forward- and reverse-mode
    # derivatives; the held frames repeat frame k and do not recompile when k changes.
    model = cj.make_model(MESH, pins=TOP)
    st = cj.initial_state(model)
    solver = cj.SolverConfig(jacobian="projected", cg_tol=1e-10)

    def frames(logk, n, active=None, **kw):
        p = cj.ClothParams(k_stretch=jnp.exp(logk[0]), d_bend=jnp.exp(logk[1]))
        return cj.simulate(model, p, st, dt=0.005, n_frames=n, substeps=2, solver=solver,
                           active_frames=active, **kw).x

    y = jnp.log(jnp.array([100.0, 2e-6]))
    short, held, full = frames(y, 3), frames(y, 6, 3), frames(y, 6, 6)
    # (separate compiled programs agree to roundoff; the held frames copy frame k exactly)
    np.testing.assert_allclose(np.asarray(held[:3]), np.asarray(short), rtol=1e-12, atol=1e-15)
    assert np.array_equal(np.asarray(held[3:]), np.broadcast_to(np.asarray(held[2]), (3,) + short.shape[1:]))
    np.testing.assert_allclose(np.asarray(full[:3]), np.asarray(short), rtol=1e-12, atol=1e-15)
    # Frame 2's derivatives with 3 active frames against all 6 active (whose frame 2 is the
    # 3-frame rollout's last): one compiled program, the active count traced.
    jf = jax.jit(lambda active: jax.jacfwd(lambda t: frames(t, 6, active)[2].sum())(y))
    jf_held, jf_short = jf(jnp.int32(3)), jf(jnp.int32(6))
    g_held = jax.grad(lambda t: frames(t, 6, 3, checkpoint_every=2)[-1].sum())(y)
    assert np.allclose(jf_held, jf_short, rtol=1e-9) and np.allclose(g_held, jf_short, rtol=1e-6)
    with pytest.raises(ValueError, match="active_frames"):
        frames(y, 6, 7)
