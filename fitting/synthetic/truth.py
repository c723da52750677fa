"""A synthetic capture with known constants (the command line: ``python -m fitting.synthetic truth.yaml OUT/``).

Simulates a scene with chosen constants (usually at a finer ``dt`` than a fit uses) and
writes what a capture of it would give, plus ``OUT/truth.json`` (the constants, the scene and
the true positions at the frames in ``OUT/truth_rollout.npz``). Two outputs:

* ``render:`` given — the rollout is rendered by ``capture.synth``
  (:func:`~capture.synth.surfaces.sequence_from_rollout`) into a capture folder ``OUT/``
  for ``python -m capture.run OUT`` (the rig's world frame: x right, y down, z away from
  the cameras, so gravity is +y);
* otherwise — no images: ``OUT/capture_out/capture.npz`` holds features sampled straight
  from the rollout at random (u,v) (``features``) and dense maps on a (u,v) lattice
  (``dense``), with Gaussian noise of the given σ. This checks the fitter without the
  capture stage.

The truth file's keys: ``name``, ``cloth`` and ``scene`` as in ``fabric.yaml`` (handles
``fixed`` or ``trajectory``), ``placement`` (the world position of the flat cloth at the
start: ``origin`` of (u,v) = uv_origin and the world directions ``u_axis``, ``v_axis``),
``settle`` (s simulated before frame 0, not recorded), ``constants`` (``ClothParams`` fields;
the rest Table 3.1), ``simulation`` (``dt``, solver), ``frames`` (``count``, ``fps``),
``features``, ``dense`` and ``render``. See ``examples/*/truth.yaml``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field, PositiveFloat, PositiveInt

from fitting.config import ClothConfig, ConfigError, SceneConfig, SolverKeys, Vec3, _Frozen, parse_config, read_yaml


class PlacementConfig(_Frozen):
    origin: Vec3 = (-0.315, -0.335, 1.5)
    u_axis: Vec3 = (1.0, 0.0, 0.0)
    v_axis: Vec3 = (0.0, 1.0, 0.0)


class TruthSimulation(SolverKeys):
    """The truth's ``dt`` (s) and solver (:class:`~fitting.config.SolverKeys`), by default
    tighter than a fit's."""

    dt: PositiveFloat = 1.25e-3
    cg_tol: float = Field(default=1e-8, gt=0, lt=1)


class TruthFrames(_Frozen):
    count: PositiveInt = 21
    fps: PositiveFloat = 40.0


class FeatureSampling(_Frozen):
    per_frame: PositiveInt = 400
    noise_mm: float = Field(default=0.0, ge=0)
    seed: int = 0


class DenseSampling(_Frozen):
    grid: tuple[PositiveInt, PositiveInt] = (48, 48)
    noise_mm: float = Field(default=0.0, ge=0)


class RenderConfig(_Frozen):
    size: tuple[PositiveInt, PositiveInt] = (640, 480)
    cameras: Literal[2, 3] = 2
    blur: bool = False
    noise: float = Field(default=2.0, ge=0)
    seed: int = 0


class TruthConfig(_Frozen):
    name: str = "synthetic"
    cloth: ClothConfig
    scene: SceneConfig = SceneConfig(gravity=(0.0, 9.81, 0.0))
    placement: PlacementConfig = PlacementConfig()
    settle: float = Field(default=0.0, ge=0)
    constants: dict[str, float] = {}
    simulation: TruthSimulation = TruthSimulation()
    frames: TruthFrames = TruthFrames()
    features: FeatureSampling = FeatureSampling()
    dense: DenseSampling = DenseSampling()
    render: RenderConfig | None = None


def truth_cost(cfg: TruthConfig):
    """The truth rollout's cost (clothjax.estimate) from ``cloth.patches``, the frames and ``dt``
    (and the settling time), before anything is built."""
    from clothjax.estimate import rollout_cost

    nu, nv = cfg.cloth.patches
    seconds = (cfg.frames.count - 1) / cfg.frames.fps + cfg.settle
    return rollout_cost((nu + 1) * (nv + 1), max(1, int(round(seconds / cfg.simulation.dt))), cfg.frames.count)


def load_truth(path: Path | str) -> TruthConfig:
    """Read and validate a truth file; :class:`~fitting.config.ConfigError` naming the key."""
    return parse_config(read_yaml(path), source=path, model=TruthConfig)


def truth_params(cfg: TruthConfig):
    """The true ``ClothParams`` (Table 3.1 where not given, ``cloth.density`` for density)."""
    import clothjax as cj

    given = dict(cfg.constants)
    given.setdefault("density", cfg.cloth.density)
    try:
        return cj.ClothParams(**given)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"constants: {exc}") from None


def simulate_truth(cfg: TruthConfig) -> dict:
    """The true motion: ``mesh``, frame ``times`` (F,) s, positions ``x`` (F, n, 3) m (frame 0
    is the state after ``settle``), and the ``params``."""
    import clothjax as cj

    from fitting.model.scene import cloth_mesh, handle_vertices, make_colliders, merge_controls

    mesh = cloth_mesh(cfg.cloth)
    uv = np.asarray(mesh.uv)
    pl = cfg.placement
    d = uv - np.asarray(cfg.cloth.uv_origin)
    x0 = np.asarray(pl.origin) + d[:, :1] * np.asarray(pl.u_axis) + d[:, 1:] * np.asarray(pl.v_axis)
    pins, tracks = [], []
    for i, h in enumerate(cfg.scene.handles):
        key = f"scene.handles[{i}]"
        verts = handle_vertices(cfg.cloth, uv, h, key)
        if h.hold == "fixed":
            pins.extend(verts.tolist())
        elif h.hold == "trajectory":
            traj = np.asarray(h.trajectory, float)
            tracks.append((verts, traj[:, 0], x0[verts][None] + traj[:, None, 1:] - traj[0, None, None, 1:]))
        else:
            raise ConfigError(f"{key}: a truth file's handles are 'fixed' or 'trajectory', not 'follow: capture'")
    model = cj.make_model(mesh, pins=np.asarray(pins, int), colliders=make_colliders(cfg.scene),
                          gravity=cfg.scene.gravity, contact_thickness=cfg.scene.contact_thickness)
    control = merge_controls(tracks)
    params = truth_params(cfg)
    sim = cfg.simulation
    solver = sim.solver()
    substeps = int(round(1.0 / (cfg.frames.fps * sim.dt)))
    if abs(substeps * sim.dt * cfg.frames.fps - 1.0) > 1e-6:
        raise ConfigError(f"simulation.dt: 1/fps = {1 / cfg.frames.fps:.6g} s is not a whole number of steps "
                          f"of dt = {sim.dt} s")
    state = cj.initial_state(model, x=x0, t=-cfg.settle)
    if cfg.settle > 0:
        n_settle = int(round(cfg.settle / sim.dt))
        out = cj.simulate(model, params, state, control, dt=sim.dt, n_frames=n_settle, solver=solver)
        state = cj.initial_state(model, x=out.final_state.x, v=out.final_state.v, t=0.0)
    out = cj.simulate(model, params, state, control, dt=sim.dt, n_frames=cfg.frames.count - 1,
                      substeps=substeps, solver=solver)
    x = np.concatenate([np.asarray(state.x)[None], np.asarray(out.x)])
    times = np.concatenate([[float(state.t)], np.asarray(out.times)])
    return {"mesh": mesh, "times": times, "x": x, "params": params}


def _interp(mesh, x: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from fitting.model.observe import barycentric

    b = barycentric(np.asarray(mesh.uv), np.asarray(mesh.faces), uv, tolerance=0.0)
    return np.einsum("ma,mak->mk", b.weights, x[b.vertices]), b.kept


def sampled_capture(cfg: TruthConfig, truth: dict) -> dict:
    """A ``capture.npz`` dictionary sampled straight from the true rollout (no images)."""
    from capture.outputs import rig_arrays
    from capture.synth.cameras import synthetic_rig

    rng = np.random.default_rng(cfg.features.seed)
    (u0, v0), (w, h) = cfg.cloth.uv_origin, cfg.cloth.size
    gw, gh = cfg.dense.grid
    gu, gv = np.meshgrid(u0 + (np.arange(gw) + 0.5) * w / gw, v0 + (np.arange(gh) + 0.5) * h / gh)
    grid_uv = np.stack([gu, gv], -1).reshape(-1, 2)
    F = len(truth["times"])
    points = np.full((F, gh * gw, 3), np.nan, np.float32)
    fuv, fxyz, fframe = [], [], []
    for k in range(F):
        xk = truth["x"][k]
        p, _ = _interp(truth["mesh"], xk, grid_uv)
        points[k] = p + rng.normal(0.0, cfg.dense.noise_mm * 1e-3, p.shape)
        uvk = np.column_stack([rng.uniform(u0, u0 + w, cfg.features.per_frame),
                               rng.uniform(v0, v0 + h, cfg.features.per_frame)])
        q, _ = _interp(truth["mesh"], xk, uvk)
        fuv.append(uvk)
        fxyz.append(q + rng.normal(0.0, cfg.features.noise_mm * 1e-3, q.shape))
        fframe.append(np.full(len(uvk), k))
    M = F * cfg.features.per_frame
    data = {"points": points.reshape(F, gh, gw, 3),
            "uv": np.broadcast_to(grid_uv.reshape(gh, gw, 2), (F, gh, gw, 2)).astype(np.float32),
            "mask": np.ones((F, gh, gw), bool),
            "disparity_raw": np.full((F, gh, gw), np.nan, np.float32),
            "disparity": np.full((F, gh, gw), np.nan, np.float32),
            "feat_pixel": np.zeros((M, 2)), "feat_uv": np.concatenate(fuv), "feat_xyz": np.concatenate(fxyz),
            "feat_seed_group": np.zeros(M, np.int64), "feat_frame": np.concatenate(fframe),
            "frame_numbers": np.arange(F), "frame_times": truth["times"],
            "count_visible_area": np.full(F, gh * gw), "count_initial": np.full(F, cfg.features.per_frame),
            "count_matched": np.full(F, cfg.features.per_frame),
            "count_verified": np.full(F, cfg.features.per_frame),
            "failed_frames": np.zeros(0, np.int64), "failed_reasons": np.zeros(0, str),
            "metres_per_pixel": np.float64(1e-3)}
    data.update(rig_arrays(synthetic_rig(2, (640, 480))))
    return data


def write_synthetic(cfg: TruthConfig, out: Path, *, progress: bool = True) -> Path:
    """Simulate ``cfg`` and write the capture (folder or ``capture_out/capture.npz``) and
    ``truth.json`` / ``truth_rollout.npz`` into ``out``."""
    from clothjax.atomic import savez, write_json
    from capture.outputs import write_capture

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    truth = simulate_truth(cfg)
    mesh = truth["mesh"]
    if cfg.render is None:
        write_capture(out / "capture_out" / "capture.npz", sampled_capture(cfg, truth))
    else:
        from capture.synth.scene import make_synthetic_capture
        from capture.synth.surfaces import sequence_from_rollout

        r = cfg.render
        seq = sequence_from_rollout(mesh, truth["x"], truth["times"])
        make_synthetic_capture(out, sequence=seq, size=tuple(r.size), cameras=r.cameras, blur=r.blur,
                               noise=r.noise, seed=r.seed, progress=progress)
    savez(out / "truth_rollout.npz", times=truth["times"], x=truth["x"], uv=np.asarray(mesh.uv),
          faces=np.asarray(mesh.faces))
    write_json(out / "truth.json", {
        "name": cfg.name, "constants": truth["params"].as_dict(), "dt": cfg.simulation.dt,
        "integrator": cfg.simulation.integrator, "jacobian": cfg.simulation.jacobian,
        "frames": cfg.frames.count, "fps": cfg.frames.fps,
        "config": cfg.model_dump(mode="json")}, indent=2)
    return out
