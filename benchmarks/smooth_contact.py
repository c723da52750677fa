"""Benchmark: what smooth contact (``contact="smooth"``) costs against hard contact.

    python -m benchmarks.smooth_contact [--parts drape,gradient] [--smoothing 0.002,0.005,0.01]
                                        [--repeats 3] [--cpu-cores 1] [--json out.json]

Parts:
  drape    — two drapes, each run with hard contact and with smooth contact at every
             ``--smoothing`` ℓ (m; the other smooth parameters at their defaults):
             *sphere*: the issue's 10×10-vertex 0.4 m cloth dropped from 2 cm onto a Sphere of
             radius 0.2 m (μ = 0.3), 200 steps; *table*: a 20×20-patch 1.4 m tablecloth dropped
             from 2 cm onto the RoundTable (radius 0.45 m at 0.75 m, μ = 0.3) over a floor, 400
             steps (the experiments' scene). Solved at MPCG tolerance 1e-6: the final
             positions' RMS and largest distance from the hard run's, the RMS distance from the
             same run at 1e-7 (how much the drape moves with the solves' error alone), the mean
             φ of the vertices resting on a collider (hard contact holds them at the skin
             δ = 2 mm), the deepest penetration over all steps (max of −φ, and of δ − φ) and the
             final kinetic energy. At the default tolerance 1e-2: CG iterations per step and
             the median ms per step of ``--repeats`` runs after the compile.
  gradient — the issue's 40-step loss on the sphere scene: the reverse-mode gradient w.r.t. log
             k_stretch, log k_bend, log d_stretch and log k_drag against central differences at
             eps = 1e-2, 1e-3, 1e-4 and 1e-5 (largest relative difference), for hard contact and
             each smoothing, and the median gradient time over the forward's.
Backward Euler, h = 5 ms, projected Jacobian for the drapes, float64; the gradient part solves
at MPCG tolerance 1e-10, so that central differences measure the loss, not the solver.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

SKIN = 2e-3
ACCURACY_TOL = 1e-6
NAMES = ("k_stretch", "k_bend", "d_stretch", "k_drag")


def _sphere_scene(cj, contact, smoothing):
    mesh = cj.grid_mesh(9, 9, 0.4, 0.4)
    x0 = np.asarray(mesh.x_rest) + np.array([-0.2, -0.2, 0.22])
    kw = {} if contact == "hard" else dict(contact="smooth", smoothing=smoothing)
    colliders = [cj.Sphere(center=(0.0, 0.0, 0.0), radius=0.2, friction=0.3, **kw)]
    return mesh, cj.make_model(mesh, colliders=colliders, contact_thickness=SKIN), x0


def _table_scene(cj, contact, smoothing):
    mesh = cj.grid_mesh(20, 20, 1.4, 1.4)
    x0 = np.asarray(mesh.x_rest) + np.array([-0.7, -0.7, 0.77])
    kw = {} if contact == "hard" else dict(contact="smooth", smoothing=smoothing)
    colliders = [cj.RoundTable(center=(0.0, 0.0, 0.75), radius=0.45, friction=0.3, **kw),
                 cj.Plane(friction=0.3, **kw)]
    return mesh, cj.make_model(mesh, colliders=colliders, contact_thickness=SKIN), x0


def _nearest_phi(model, xs):
    """φ of the nearest collider at every frame and vertex, ``(frames, n)``."""
    import jax
    import jax.numpy as jnp

    phi = jnp.full(xs.shape[:2], jnp.inf)
    for c in model.colliders:
        phi = jnp.minimum(phi, jax.vmap(lambda x: c.distance_and_normal(x)[0])(xs))
    return np.asarray(phi)


def _drape(cj, scene, steps, smoothings, repeats):
    import jax

    def rollout(model, x0, cg_tol):
        solver = cj.SolverConfig(jacobian="projected", cg_tol=cg_tol)
        return cj.simulate(model, cj.ClothParams(), cj.initial_state(model, x=x0), dt=5e-3, n_frames=steps,
                           solver=solver)

    rows, hard_x = [], None
    for contact, ell in [("hard", None)] + [("smooth", s) for s in smoothings]:
        mesh, model, x0 = scene(cj, contact, ell)
        # Accuracy at a tight tolerance, and the same run 10× tighter: how far the drape itself
        # moves with the solves' error (the floor under any comparison of two drapes).
        out = rollout(model, x0, ACCURACY_TOL)
        tighter = np.asarray(rollout(model, x0, ACCURACY_TOL / 10).x[-1])
        xs = np.asarray(out.x)
        phi = _nearest_phi(model, xs)
        final = xs[-1]
        if hard_x is None:
            hard_x = final
        rms = lambda a, b: float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))
        top = phi[-1] < 0.02   # vertices resting on a collider at the end
        # Cost at the default tolerance.
        timed = jax.block_until_ready(rollout(model, x0, 1e-2))
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(rollout(model, x0, 1e-2))
            times.append(time.perf_counter() - t)
        rows.append({"contact": contact, "smoothing_m": ell,
                     "rms_from_hard_m": rms(final, hard_x),
                     "max_from_hard_m": float(np.linalg.norm(final - hard_x, axis=1).max()),
                     "rms_from_own_tighter_tol_m": rms(final, tighter),
                     "mean_rest_phi_m": float(phi[-1][top].mean()) if top.any() else None,
                     "deepest_below_surface_m": float(max(-phi.min(), 0.0)),
                     "deepest_below_skin_m": float(max(SKIN - phi.min(), 0.0)),
                     "final_kinetic_J": float(out.stats.e_kinetic[-1]),
                     "cg_iterations_per_step": float(np.mean(np.asarray(timed.stats.cg_iterations))),
                     "ms_per_step": 1e3 * float(np.median(times)) / steps,
                     "result": int(out.result)})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def _gradient(cj, smoothings, repeats):
    import jax
    import jax.numpy as jnp

    solver = cj.SolverConfig(cg_tol=1e-10, derivative_precision="double")
    P0 = cj.ClothParams()
    log_p = jnp.log(jnp.array([float(getattr(P0, n)) for n in NAMES]))
    rows = []
    for contact, ell in [("hard", None)] + [("smooth", s) for s in smoothings]:
        mesh, model, x0 = _sphere_scene(cj, contact, ell)
        target = jnp.asarray(x0 - np.array([0.0, 0.0, 0.1])
                             + 0.01 * np.random.default_rng(0).standard_normal(x0.shape))

        def loss(lp, model=model, x0=x0, target=target):
            p = P0.replace(**{n: jnp.exp(v) for n, v in zip(NAMES, lp)})
            out = cj.simulate(model, p, cj.initial_state(model, x=jnp.asarray(x0)), dt=5e-3, n_frames=40,
                              solver=solver)
            return jnp.sum((out.x[-1] - target) ** 2)

        f, vg = jax.jit(loss), jax.jit(jax.value_and_grad(loss))
        g = np.asarray(jax.block_until_ready(vg(log_p))[1])
        jax.block_until_ready(f(log_p))
        t_f, t_g = [], []
        for _ in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(f(log_p))
            t_f.append(time.perf_counter() - t)
            t = time.perf_counter()
            jax.block_until_ready(vg(log_p))
            t_g.append(time.perf_counter() - t)
        errors = {}
        for eps in (1e-2, 1e-3, 1e-4, 1e-5):
            fd = np.array([(float(f(log_p.at[i].add(eps))) - float(f(log_p.at[i].add(-eps)))) / (2 * eps)
                           for i in range(len(NAMES))])
            errors[f"{eps:g}"] = float(np.max(np.abs(fd - g) / np.abs(g)))
        rows.append({"contact": contact, "smoothing_m": ell, "gradient": g.tolist(),
                     "max_relative_fd_error": errors, "forward_s": float(np.median(t_f)),
                     "gradient_over_forward": float(np.median(t_g) / np.median(t_f))})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--parts", default="drape,gradient")
    ap.add_argument("--smoothing", default="0.002,0.005,0.01", help="comma-separated smoothing lengths, m")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cpu-cores", type=int, default=1, help="cores for XLA (0: all)")
    ap.add_argument("--json", default=None, help="also write the results here")
    args = ap.parse_args(argv)
    parts = args.parts.split(",")
    if not set(parts) <= {"drape", "gradient"}:
        ap.error(f"--parts: expected drape and/or gradient, got {args.parts!r}")
    try:
        smoothings = [float(s) for s in args.smoothing.split(",")]
    except ValueError:
        ap.error(f"--smoothing: expected comma-separated lengths in metres, got {args.smoothing!r}")
    if any(not s > 0 for s in smoothings):
        ap.error(f"--smoothing: lengths must be positive, got {args.smoothing!r}")
    if args.repeats < 1:
        ap.error(f"--repeats must be at least 1, got {args.repeats}")

    from clothjax.cpu import use_cpu_cores

    cores = use_cpu_cores(args.cpu_cores or None)
    import jax

    jax.config.update("jax_enable_x64", True)
    import clothjax as cj

    out = {"cpu_cores": len(cores)}
    if "drape" in parts:
        out["sphere"] = _drape(cj, _sphere_scene, 200, smoothings, args.repeats)
        out["table"] = _drape(cj, _table_scene, 400, smoothings, args.repeats)
    if "gradient" in parts:
        out["gradient"] = _gradient(cj, smoothings, args.repeats)
    if args.json:
        from clothjax import atomic  # the package is imported after JAX is set up
        atomic.write_json(args.json, out)


if __name__ == "__main__":
    main()
