"""The simulated scene of a fit: mesh, model, initial state, handles and the frame grid.

Built from a :class:`~fitting.config.FitConfig` and the selected
:class:`~fitting.model.capture_data.CaptureData`:

* the mesh is a grid of ``cloth.patches`` over the (u,v) rectangle ``uv_origin`` +
  ``cloth.size``, so a captured (u,v) is a rest coordinate of the simulated cloth;
* the initial state is placed from the first fitted frame's dense map
  (:mod:`fitting.model.placement`), its velocity zero or the finite difference to the next frame;
* handles become pins (``fixed``) or scripted vertices (:class:`clothjax.Control`) moved along
  the capture's positions at their (u,v) (``follow: capture``) or along a ``trajectory``;
* the rollout starts at the first fitted frame's time t₀ and outputs frames every
  Δ = substeps·dt, so fitted frame k is rollout frame round((t_k − t₀)/Δ) − 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

import clothjax as cj

from fitting.model.capture_data import CaptureData, FrameData
from fitting.config import ClothConfig, ConfigError, FitConfig, HandleConfig, SceneConfig
from fitting.model.placement import place_frame

GRID_TOLERANCE = 1e-3
"""Largest mismatch between a frame time and the simulation's frame grid, in frame intervals."""


@dataclass(frozen=True)
class Handle:
    """A held part of the cloth: its name, how it is held, and its vertex indices."""

    name: str
    hold: str
    vertices: np.ndarray


@dataclass(frozen=True)
class Scene:
    """Everything the rollout of a fit needs besides the constants.

    frame_index: (K,) rollout frame of each fitted frame after the first (``frames[1:]``).
    n_frames: rollout frames simulated (the last fitted frame's index + 1).
    x0: (n, 3) initial positions, m; v0 (n, 3) m/s; placed: (n,) bool, vertices with data in
    an incident triangle (the rest were extended by the thin plate). correction_basis: (n, B) bilinear basis of the initial-position
    correction, or None.
    """

    cfg: FitConfig
    capture: CaptureData
    mesh: cj.Mesh
    model: cj.ClothModel
    state0: cj.State
    control: cj.Control | None
    solver: cj.SolverConfig
    dt: float
    substeps: int
    t0: float
    n_frames: int
    frame_index: np.ndarray
    handles: tuple[Handle, ...]
    x0: np.ndarray
    v0: np.ndarray
    placed: np.ndarray
    correction_basis: np.ndarray | None

    @property
    def frame_interval(self) -> float:
        return self.dt * self.substeps

    @property
    def fitted_frames(self) -> tuple[FrameData, ...]:
        """The frames whose residuals are fitted (every fitted frame after the first)."""
        return self.capture.frames[1:]

    def describe(self) -> str:
        """A few lines for ``--dry-run`` and the report."""
        m = self.mesh
        lines = [f"capture: {self.capture.path}",
                 f"  frames fitted: {self.capture.numbers} (t0 = {self.t0:.4f} s)",
                 f"  skipped by capture.run: {self.capture.skipped or 'none'}",
                 f"  features per frame: {[len(f.feat_uv) for f in self.capture.frames]}",
                 f"cloth: {m.n_vertices} vertices, {m.n_triangles} triangles",
                 f"  initial state: placed from frame {self.capture.frames[0].number}; "
                 f"{int((~self.placed).sum())} vertices without data, extended smoothly",
                 f"simulation: dt = {self.dt} s x {self.substeps} substeps per frame, "
                 f"{self.n_frames} rollout frames ({self.n_frames * self.substeps} steps), "
                 f"{self.solver.integrator}, jacobian {self.solver.jacobian}, cg_tol {self.solver.cg_tol}",
                 "handles: " + (", ".join(f"{h.name} ({h.hold}, {len(h.vertices)} vertices)"
                                           for h in self.handles) or "none"),
                 f"colliders: {len(self.model.colliders)}; gravity {self.cfg.scene.gravity} m/s^2"]
        return "\n".join(lines)


def _frame_grid(cfg: FitConfig, times: np.ndarray) -> tuple[int, np.ndarray]:
    sim = cfg.simulation
    gaps = np.diff(times)
    if np.any(gaps <= 0):
        raise ConfigError(f"capture: frame times must increase; got {times.tolist()}")
    if sim.substeps == "auto":
        base = float(np.min(gaps))
        substeps = int(round(base / sim.dt))
        if substeps < 1 or abs(substeps * sim.dt - base) > GRID_TOLERANCE * base:
            raise ConfigError(f"simulation.dt: the frame interval {base:.6g} s is not a whole number of "
                              f"steps of dt = {sim.dt} s; choose dt = interval / n or set simulation.substeps")
    else:
        substeps = int(sim.substeps)
    interval = substeps * sim.dt
    rel = (times[1:] - times[0]) / interval
    idx = np.round(rel).astype(int)
    bad = np.flatnonzero(np.abs(rel - idx) > GRID_TOLERANCE)
    if bad.size:
        k = int(bad[0]) + 1
        raise ConfigError(f"simulation: frame {k} of the fit is at t = {times[k]:.6f} s, which is not on the "
                          f"rollout's frame grid t0 + j x {interval:.6g} s (dt x substeps); set "
                          "simulation.dt / substeps to match the capture's frame times")
    return substeps, idx - 1


def _on_cloth(cloth: ClothConfig, uv, key: str) -> None:
    (u0, v0), (w, h) = cloth.uv_origin, cloth.size
    tol = 1e-9 + 1e-6 * max(w, h)
    u, v = uv
    if not (u0 - tol <= u <= u0 + w + tol and v0 - tol <= v <= v0 + h + tol):
        raise ConfigError(f"{key}: ({u}, {v}) is off the cloth, whose (u,v) spans "
                          f"u in [{u0}, {u0 + w}], v in [{v0}, {v0 + h}] m (cloth.uv_origin + cloth.size)")


def _edge_segment(cloth: ClothConfig, edge) -> tuple[np.ndarray, np.ndarray]:
    (u0, v0), (w, h) = cloth.uv_origin, cloth.size
    if isinstance(edge, str):
        seg = {"u_min": ((u0, v0), (u0, v0 + h)), "u_max": ((u0 + w, v0), (u0 + w, v0 + h)),
               "v_min": ((u0, v0), (u0 + w, v0)), "v_max": ((u0, v0 + h), (u0 + w, v0 + h))}[edge]
    else:
        seg = edge
    return np.asarray(seg[0], float), np.asarray(seg[1], float)


def handle_vertices(cloth: ClothConfig, uv: np.ndarray, h: HandleConfig, key: str) -> np.ndarray:
    """Vertex indices of one handle (validated against the cloth's (u,v) extent)."""
    patch = min(cloth.size[0] / cloth.patches[0], cloth.size[1] / cloth.patches[1])
    if h.uv is not None:
        _on_cloth(cloth, h.uv, f"{key}.uv")
        d = np.linalg.norm(uv - np.asarray(h.uv), axis=1)
        sel = np.flatnonzero(d <= (h.radius or 0.0) + 1e-12)
        return sel if sel.size else np.array([int(np.argmin(d))])
    a, b = _edge_segment(cloth, h.edge)
    for end, name in ((a, "edge[0]"), (b, "edge[1]")):
        _on_cloth(cloth, end, f"{key}.{name}")
    ab = b - a
    t = np.clip((uv - a) @ ab / max(ab @ ab, 1e-300), 0.0, 1.0)
    d = np.linalg.norm(uv - (a + t[:, None] * ab), axis=1)
    sel = np.flatnonzero(d <= (0.5 * patch if h.radius is None else h.radius) + 1e-12)
    if sel.size == 0:
        raise ConfigError(f"{key}: no vertex lies within radius {h.radius} m of the edge")
    return sel


def _frame_samples(f: FrameData) -> tuple[np.ndarray, np.ndarray]:
    """A frame's (u,v) → xyz samples: its dense map's pixels and its verified features."""
    return np.concatenate([f.dense_uv, f.feat_uv]), np.concatenate([f.dense_xyz, f.feat_xyz])


def _placer(cfg: FitConfig, mesh: cj.Mesh, smoothing: float | None = None):
    """``place(frame) -> (X (n, 3), seen (n,))``: :func:`~fitting.model.placement.place_frame` with
    ``smoothing`` (default: ``initial_state.smoothing`` and ``strain_weight``; given: a handle's,
    without the strain term)."""
    from matplotlib.tri import Triangulation

    uv, faces = np.asarray(mesh.uv), np.asarray(mesh.faces)
    finder = Triangulation(uv[:, 0], uv[:, 1], faces).get_trifinder()
    loss = cfg.fit.loss
    noise = 1e-3 * min(loss.features.noise_mm, loss.dense.noise_mm)

    def place(f: FrameData) -> tuple[np.ndarray, np.ndarray]:
        suv, sxyz = _frame_samples(f)
        return place_frame(uv, faces, cfg.cloth.patches, suv, sxyz, noise=noise, finder=finder,
                           smoothing=cfg.initial_state.smoothing if smoothing is None else smoothing,
                           strain_weight=cfg.initial_state.strain_weight if smoothing is None else 0.0)

    return place


def _capture_track(capture: CaptureData, verts: np.ndarray, x_first: np.ndarray, place,
                   key: str) -> tuple[np.ndarray, np.ndarray]:
    """Key times (F,) and positions (F, m, 3) of the handle ``verts`` in every fitted frame,
    placed from that frame's data (frames with no sample on the handle's triangles are left
    out and interpolated; the first frame uses ``x_first``)."""
    times, pos, missing = [capture.frames[0].time], [x_first], []
    for f in capture.frames[1:]:
        try:
            x, seen = place(f)
        except ValueError:
            seen = np.zeros(0, bool)
        if seen.size and seen[verts].any():
            times.append(f.time)
            pos.append(x[verts])
        else:
            missing.append(f.number)
    if missing:
        print(f"warning: {key}: the capture shows no data at the handle in frame(s) {missing}; "
              "the handle is interpolated in time there")
    return np.asarray(times), np.asarray(pos)


def merge_controls(tracks: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> cj.Control | None:
    """One Control from several handles' (vertices, key_times, key_positions)."""
    if not tracks:
        return None
    times = np.unique(np.concatenate([t for _, t, _ in tracks]))
    verts, keys = [], []
    for v, t, p in tracks:
        flat = p.reshape(len(t), -1)
        keys.append(np.stack([np.interp(times, t, flat[:, j]) for j in range(flat.shape[1])], axis=1
                             ).reshape(len(times), len(v), 3))
        verts.append(v)
    if len(times) == 1:
        times = np.array([times[0], times[0] + 1.0])
        keys = [np.repeat(k, 2, axis=0) for k in keys]
    return cj.make_control(np.concatenate(verts), times, np.concatenate(keys, axis=1))


def bilinear_basis(uv: np.ndarray, origin, size, grid) -> np.ndarray:
    """(n, mu·mv) tensor-product hat functions on a ``grid`` of nodes spanning the cloth."""
    mu, mv = grid
    s = np.clip((uv[:, 0] - origin[0]) / size[0], 0, 1) * (mu - 1)
    t = np.clip((uv[:, 1] - origin[1]) / size[1], 0, 1) * (mv - 1)
    hu = np.maximum(0.0, 1.0 - np.abs(s[:, None] - np.arange(mu)[None, :]))
    hv = np.maximum(0.0, 1.0 - np.abs(t[:, None] - np.arange(mv)[None, :]))
    return (hv[:, :, None] * hu[:, None, :]).reshape(len(uv), mu * mv)


def make_colliders(scene: SceneConfig) -> list[cj.Collider]:
    """The simulator's colliders of a ``scene`` section."""
    out = []
    for c in scene.colliders:
        kw = c.contact_kwargs()
        if c.type == "plane":
            out.append(cj.Plane(c.point, c.normal, **kw))
        elif c.type == "sphere":
            out.append(cj.Sphere(c.center, c.radius, **kw))
        else:
            out.append(cj.RoundTable(c.center_of_top, c.radius, thickness=c.thickness,
                                     edge_radius=c.edge_radius, **kw))
    return out


def cloth_mesh(cloth: ClothConfig) -> cj.Mesh:
    """The grid of ``cloth.patches`` over the (u,v) rectangle ``uv_origin`` + ``size``."""
    (u0, v0), (w, h) = cloth.uv_origin, cloth.size
    grid = cj.grid_mesh(cloth.patches[0], cloth.patches[1], w, h)
    return cj.mesh_from_arrays(np.asarray(grid.uv) + np.array([u0, v0]), np.asarray(grid.faces))


def build_scene(cfg: FitConfig, capture: CaptureData) -> Scene:
    """The scene of ``cfg`` over ``capture``'s frames; :class:`ConfigError` naming the key for
    handles off the cloth, overlapping handles, or frames off the simulation's time grid."""
    (u0, v0), (w, h) = cfg.cloth.uv_origin, cfg.cloth.size
    mesh = cloth_mesh(cfg.cloth)
    uv = np.asarray(mesh.uv)
    place = _placer(cfg, mesh)
    first = capture.frames[0]
    try:
        x0, placed = place(first)
    except ValueError as exc:
        raise ConfigError(f"initial_state: frame {first.number} of {capture.path}: {exc} "
                          f"(cloth.size/uv_origin may not match the capture's (u,v))") from None
    v0_ = np.zeros_like(x0)
    if cfg.initial_state.velocity == "finite_difference":
        nxt = capture.frames[1]
        x1, _ = place(nxt)
        v0_ = (x1 - x0) / (nxt.time - first.time)

    substeps, frame_index = _frame_grid(cfg, capture.times)
    t0 = first.time
    pins, tracks, handles, used = [], [], [], {}
    for i, hc in enumerate(cfg.scene.handles):
        key = f"scene.handles[{i}]"
        verts = handle_vertices(cfg.cloth, uv, hc, key)
        clash = sorted(set(verts.tolist()) & set(used))
        if clash:
            raise ConfigError(f"{key}: vertices {clash[:5]} are already held by {used[clash[0]]}")
        name = hc.name or f"handle{i}"
        used.update({int(v): key for v in verts})
        handles.append(Handle(name=name, hold=hc.hold, vertices=verts))
        if hc.hold == "fixed":
            pins.extend(verts.tolist())
        elif hc.hold == "capture":
            # placed with the handle's own (smaller) smoothing, the first frame included
            track_place = _placer(cfg, mesh, smoothing=hc.smoothing)
            x0[verts] = track_place(first)[0][verts]
            t, p = _capture_track(capture, verts, x0[verts], track_place, key)
            tracks.append((verts, t, p))
            v0_[verts] = 0.0 if cfg.initial_state.velocity == "zero" else v0_[verts]
        else:
            traj = np.asarray(hc.trajectory, float)
            start = np.array([np.interp(t0, traj[:, 0], traj[:, j]) for j in (1, 2, 3)])
            pos = x0[verts][None] + (traj[:, None, 1:] - start[None, None, :])
            tracks.append((verts, traj[:, 0], pos))
    v0_[pins] = 0.0
    control = merge_controls(tracks)

    try:
        model = cj.make_model(mesh, pins=np.asarray(pins, int), colliders=make_colliders(cfg.scene),
                              gravity=cfg.scene.gravity, contact_thickness=cfg.scene.contact_thickness)
    except ValueError as exc:
        raise ConfigError(f"scene: {exc}") from None
    sim = cfg.simulation
    solver = sim.solver()
    state0 = cj.initial_state(model, x=x0, v=v0_, t=t0)
    corr = cfg.initial_state.correction
    basis = bilinear_basis(uv, (u0, v0), (w, h), corr.grid) if corr is not None else None
    return Scene(cfg=cfg, capture=capture, mesh=mesh, model=model, state0=state0, control=control, solver=solver,
                 dt=sim.dt, substeps=substeps, t0=t0, n_frames=int(frame_index.max()) + 1,
                 frame_index=frame_index, handles=tuple(handles), x0=x0, v0=v0_, placed=placed,
                 correction_basis=basis)
