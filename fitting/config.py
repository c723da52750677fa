"""``fabric.yaml``: the typed, frozen configuration of a fit (every key: ``fitting/README.md``).

YAML is parsed here and nowhere else. :func:`load_config` turns the file into a
:class:`FitConfig` of frozen pydantic models; an unknown key, a wrong type or a bad value
raises :class:`ConfigError` naming the file, the key path (``fit.parameters.k_bend.init``)
and what was expected. Checks that need the capture (frames it lacks, handles off the cloth)
are made when the scene is built (:mod:`fitting.model.scene`), with the same error type.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Literal, Union

import yaml
from pydantic import (BaseModel, ConfigDict, Field, NonNegativeInt, PositiveFloat, PositiveInt, ValidationError,
                      field_validator, model_validator)

from clothjax.errors import InputError
from clothjax.params import PARAM_FIELDS, TABLE_3_1

FITTABLE = PARAM_FIELDS
"""``ClothParams`` fields a fit may free (``b_u``, ``b_v`` and ``density`` included)."""

DEFAULT_FREE = ("k_stretch", "k_shear", "k_bend", "d_stretch", "d_shear", "d_bend", "k_drag")
"""The seven constants freed when ``fit.parameters`` is not given."""


class ConfigError(InputError):
    """A bad ``fabric.yaml`` (or truth file): the message names the file and the key path."""


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


Vec2 = tuple[float, float]
Vec3 = tuple[float, float, float]


class FrameRange(_Frozen):
    """Frame numbers ``start, start + step, ...`` below ``stop`` (as Python's ``range``)."""

    start: int = 0
    stop: int
    step: PositiveInt = 1

    def numbers(self) -> list[int]:
        return list(range(self.start, self.stop, self.step))


class CaptureConfig(_Frozen):
    """``capture``: path (a ``capture.run`` output folder or its ``capture.npz``), the frames to
    fit (``all``, a list of frame numbers, or ``{start, stop, step}``), and ``time_offset``
    (s, added to the capture's frame times)."""

    path: Path
    frames: Literal["all"] | list[int] | FrameRange = "all"
    time_offset: float = 0.0


class ClothConfig(_Frozen):
    """``cloth``: size [width, height] in metres (the (u,v) extent), patches [nu, nv], density
    in kg/m², and ``uv_origin`` (the (u,v) of the cloth's corner, m)."""

    size: tuple[PositiveFloat, PositiveFloat]
    patches: tuple[PositiveInt, PositiveInt]
    density: PositiveFloat = TABLE_3_1["density"]
    uv_origin: Vec2 = (0.0, 0.0)


class HandleConfig(_Frozen):
    """One held part of the cloth: a point ``uv`` (with ``radius``, m: every vertex within it,
    at least the nearest one) or an ``edge`` (``u_min``/``u_max``/``v_min``/``v_max`` or a
    segment [[u0, v0], [u1, v1]], with the vertices within ``radius`` of it, default half a
    patch), held by exactly one of ``fixed: true`` (where frame 0 shows it), ``follow:
    capture`` (along the captured positions of its (u,v), linear in time) or ``trajectory``
    ([[t, x, y, z], ...], world metres: the handle is translated along it). ``smoothing``: for
    ``follow: capture``, the thin plate's weight when the handle's positions are placed from each
    frame (:mod:`fitting.model.placement`), smaller than ``initial_state.smoothing`` so that a pulled
    corner is not smoothed away."""

    name: str | None = None
    uv: Vec2 | None = None
    edge: Literal["u_min", "u_max", "v_min", "v_max"] | tuple[Vec2, Vec2] | None = None
    radius: float | None = Field(default=None, ge=0)
    fixed: bool = False
    follow: Literal["capture"] | None = None
    trajectory: list[tuple[float, float, float, float]] | None = None
    smoothing: PositiveFloat = 1e-4

    @model_validator(mode="after")
    def _one_shape_one_hold(self):
        if (self.uv is None) == (self.edge is None):
            raise ValueError("give exactly one of 'uv' (a point) or 'edge'")
        holds = [self.fixed, self.follow is not None, self.trajectory is not None]
        if sum(holds) != 1:
            raise ValueError("give exactly one of 'fixed: true', 'follow: capture' or 'trajectory'")
        if self.trajectory is not None:
            ts = [row[0] for row in self.trajectory]
            if len(ts) < 2 or any(b <= a for a, b in zip(ts, ts[1:])):
                raise ValueError("trajectory needs at least two rows [t, x, y, z] with increasing t")
        return self

    @property
    def hold(self) -> str:
        return "fixed" if self.fixed else ("capture" if self.follow else "trajectory")


class _ColliderBase(_Frozen):
    friction: float | None = Field(default=None, ge=0)
    contact: Literal["hard", "smooth"] = "hard"
    smoothing: PositiveFloat | None = None
    stiffness: PositiveFloat | None = None
    damping: float | None = Field(default=None, ge=0)
    slip_smoothing: PositiveFloat | None = None

    def contact_kwargs(self) -> dict:
        keys = ("friction", "contact", "smoothing", "stiffness", "damping", "slip_smoothing")
        return {k: getattr(self, k) for k in keys if getattr(self, k) is not None}


class PlaneConfig(_ColliderBase):
    type: Literal["plane"]
    point: Vec3
    normal: Vec3


class SphereConfig(_ColliderBase):
    type: Literal["sphere"]
    center: Vec3
    radius: PositiveFloat


class RoundTableConfig(_ColliderBase):
    type: Literal["round_table"]
    center_of_top: Vec3
    radius: PositiveFloat
    thickness: PositiveFloat = 0.04
    edge_radius: PositiveFloat = 0.02


ColliderConfig = Annotated[Union[PlaneConfig, SphereConfig, RoundTableConfig], Field(discriminator="type")]


class SceneConfig(_Frozen):
    """``scene``: gravity (m/s², in the capture's world frame), handles and colliders."""

    gravity: Vec3 = (0.0, 0.0, -9.81)
    handles: list[HandleConfig] = []
    colliders: list[ColliderConfig] = []
    contact_thickness: PositiveFloat = 2e-3


class CorrectionConfig(_Frozen):
    """A smooth correction of the initial positions, fitted with the constants: a bilinear
    field on a ``grid`` [mu, mv] of nodes over the cloth's (u,v), three components each."""

    grid: tuple[Annotated[int, Field(ge=2)], Annotated[int, Field(ge=2)]] = (3, 3)


class InitialStateConfig(_Frozen):
    """``initial_state``: placed from the first fitted frame of the capture; ``velocity`` ``zero`` or
    ``finite_difference`` (frames 0-1); ``correction``: null or a :class:`CorrectionConfig`;
    ``smoothing``: the thin plate's weight when vertices are placed from a frame's samples,
    relative to the data's weight per vertex (:mod:`fitting.model.placement`); ``strain_weight``:
    the weight of the placed cloth's stretch and shear against the data (≥ 0; 0: the thin
    plate alone), so that (u,v) errors along the surface do not pre-strain the initial state."""

    velocity: Literal["zero", "finite_difference"] = "zero"
    correction: CorrectionConfig | None = None
    smoothing: PositiveFloat = 1.0
    strain_weight: float = Field(default=0.0, ge=0.0)


class SolverKeys(_Frozen):
    """The :class:`clothjax.SolverConfig` fields a YAML section may set, under the same names;
    ``newton_iterations`` > 0 converges each implicit step (BDF2 and midpoint then reach
    second order with the projected Jacobian), to ``newton_tol`` (default: the simulator's)."""

    integrator: Literal["backward_euler", "bdf2", "midpoint"] = "backward_euler"
    jacobian: Literal["exact", "projected"] = "projected"
    cg_tol: float = Field(default=1e-6, gt=0, lt=1)
    newton_iterations: NonNegativeInt = 0
    newton_tol: float | None = Field(default=None, gt=0, lt=1)

    def solver(self) -> cj.SolverConfig:
        """The simulator's solver configuration of this section."""
        import dataclasses

        import clothjax as cj

        names = {f.name for f in dataclasses.fields(cj.SolverConfig)}
        return cj.SolverConfig(**{k: getattr(self, k) for k in type(self).model_fields if k in names})


class SimulationConfig(SolverKeys):
    """``simulation``: ``dt`` (s) and ``substeps`` per captured frame interval (``auto``:
    interval / dt, which must be whole), and the solver (:class:`SolverKeys`, plus the
    derivative solves' ``derivative_cg_tol`` and ``cg_max_iter``)."""

    dt: PositiveFloat = 5e-3
    substeps: PositiveInt | Literal["auto"] = "auto"
    derivative_cg_tol: float = Field(default=1e-7, gt=0, lt=1)
    cg_max_iter: PositiveInt = 1500


class ParameterConfig(_Frozen):
    """One ``fit.parameters`` entry: free (``init``, optional ``bounds`` [lo, hi], ``log``) or
    ``fixed`` at a value."""

    init: PositiveFloat | None = None
    bounds: tuple[PositiveFloat, PositiveFloat] | None = None
    log: bool = True
    fixed: float | None = None

    @model_validator(mode="after")
    def _free_or_fixed(self):
        if (self.init is None) == (self.fixed is None):
            raise ValueError("give exactly one of 'init' (a free constant) or 'fixed' (a value)")
        if self.fixed is not None and (not math.isfinite(self.fixed) or self.fixed < 0):
            raise ValueError(f"fixed must be a finite non-negative number, got {self.fixed}")
        if self.bounds is not None:
            lo, hi = self.bounds
            if not lo < hi:
                raise ValueError(f"bounds must be [lo, hi] with lo < hi, got {list(self.bounds)}")
            if self.init is not None and not lo <= self.init <= hi:
                raise ValueError(f"init {self.init} lies outside bounds {list(self.bounds)}")
        return self


class TermConfig(_Frozen):
    """A loss term: ``weight`` (0 switches it off) and ``noise_mm``, the noise scale σ its
    residuals are divided by."""

    weight: float = Field(default=1.0, ge=0)
    noise_mm: PositiveFloat = 1.0


class DenseTermConfig(TermConfig):
    """The dense term samples the capture's (u,v)/points maps on a (u,v) lattice of
    ``spacing_mm`` (one pixel per cell), at most ``max_points`` per frame."""

    weight: float = Field(default=0.0, ge=0)
    noise_mm: PositiveFloat = 2.0
    spacing_mm: PositiveFloat = 20.0
    max_points: PositiveInt = 2000


class GeometryTermConfig(DenseTermConfig):
    """The geometry-only term (Jojic; Bhat et al.): distance from each sampled captured point
    to the simulated surface, no (u,v) used."""


class RobustConfig(_Frozen):
    """``kind`` ``none``, ``huber`` or ``cauchy``, with ``scale_mm`` in units of the residual
    (mm before division by σ)."""

    kind: Literal["none", "huber", "cauchy"] = "none"
    scale_mm: PositiveFloat = 3.0


class LossConfig(_Frozen):
    features: TermConfig = TermConfig()
    dense: DenseTermConfig = DenseTermConfig()
    geometry: GeometryTermConfig = GeometryTermConfig(weight=0.0)
    robust: RobustConfig = RobustConfig()

    @model_validator(mode="after")
    def _some_term(self):
        if self.features.weight == 0 and self.dense.weight == 0 and self.geometry.weight == 0:
            raise ValueError("every loss term has weight 0: nothing to fit")
        return self


class OptimiserConfig(_Frozen):
    """``method``: ``levenberg_marquardt`` (optimistix, forward-mode Jacobian), ``bfgs``
    (optimistix, reverse-mode gradient) or ``lbfgsb`` (jaxopt, needs bounds). ``max_steps``
    per window stage, ``rtol``/``atol`` (on the log-constants), ``restarts`` (extra starts drawn
    log-uniformly within the bounds), ``seed``, ``windows`` (the growing time windows, in
    fitted frames after the first: ``auto`` doubles from 4, or a list ending at the total)."""

    method: Literal["levenberg_marquardt", "bfgs", "lbfgsb"] = "levenberg_marquardt"
    max_steps: PositiveInt = 60
    rtol: PositiveFloat = 1e-6
    atol: PositiveFloat = 1e-8
    restarts: Annotated[int, Field(ge=0)] = 0
    seed: int = 0
    windows: Literal["auto", "all"] | list[PositiveInt] = "auto"
    stall_steps: PositiveInt = 15


class FitSection(_Frozen):
    """``fit``: the free constants, the loss, the optimiser, and ``intervals``: the covariance
    the reported intervals come from, ``sandwich`` (frame blocks: errors correlated within a
    frame; Gauss–Newton's where there are too few frames) or ``gauss_newton`` (independent
    residuals) (:mod:`fitting.optimise.covariance`); ``capture_calibration``: fit a global
    scale error and an offset of the capture with the constants (four nuisances, reported with
    their SEs and profiled out of the constants' intervals), so that the stereo's systematic
    shrink is not read as stiffness (:meth:`fitting.model.problem.Problem.to_sim_frame`);
    ``discretisation_check``: report the constants one Gauss–Newton step would move to at dt/2
    (:mod:`fitting.optimise.discretisation`)."""

    parameters: dict[str, ParameterConfig] | None = None
    loss: LossConfig = LossConfig()
    optimiser: OptimiserConfig = OptimiserConfig()
    intervals: Literal["sandwich", "gauss_newton"] = "sandwich"
    capture_calibration: bool = False
    discretisation_check: bool = True

    @field_validator("parameters")
    @classmethod
    def _known_fields(cls, value):
        if value is not None:
            unknown = sorted(set(value) - set(FITTABLE))
            if unknown:
                raise ValueError(f"unknown constant(s) {unknown}; ClothParams fields are {list(FITTABLE)}")
        return value


class NutsConfig(_Frozen):
    """``posterior.nuts``: blackjax's NUTS (:mod:`fitting.posterior.nuts`). ``chains`` chains
    started at the fit with the Laplace covariance as a dense inverse mass matrix; ``warmup``
    transitions adapt the step size (dual averaging, from ``initial_step``, towards
    ``target_accept``) and, with ``adapt_metric``, the metric in Stan's windows; then blocks
    of ``check_every`` transitions (each checkpointed) until R̂ ≤ ``max_rhat`` and the minimum
    bulk ESS ≥ ``min_ess``, or ``max_samples`` draws per chain. Each trajectory has at most
    2^``max_depth`` leapfrog steps; ``gradient`` is reverse or forward mode through the rollout;
    ``max_seconds`` caps warm-up plus sampling's wall time (checked after warm-up) as ``max_samples`` the draws;
    ``transform: logit`` samples logit coordinates of the prior's box (``none``: z itself)."""

    chains: PositiveInt = 4
    warmup: PositiveInt = 150
    adapt_metric: bool = False
    max_samples: PositiveInt = 2000
    check_every: PositiveInt = 25
    min_ess: PositiveFloat = 400.0
    max_rhat: float = Field(default=1.01, gt=1.0)
    max_depth: Annotated[int, Field(ge=1, le=12)] = 8
    target_accept: float = Field(default=0.8, gt=0, lt=1)
    initial_step: PositiveFloat = 0.5
    gradient: Literal["reverse", "forward"] = "reverse"
    max_seconds: PositiveFloat | None = None
    transform: Literal["logit", "none"] = "logit"


class PosteriorConfig(_Frozen):
    """``posterior``: MCMC over the free constants after the fit (:mod:`fitting.posterior`;
    every key: ``fitting/README.md``, "Posteriors"). ``sampler`` emcee, nuts or both;
    ``prior`` log-uniform or uniform within each constant's ``bounds`` (required);
    ``parameterisation`` of emcee's coordinates (``log`` of the constants or their ``linear``
    values); ``moves``, emcee's proposals (:data:`fitting.posterior.emcee.MOVES`); ``noise`` ``fixed`` (σ as configured), ``estimated`` (the fit's s²) or ``sampled``
    (a scale s on every σ, log-uniform in ``noise_bounds``); the stopping rule: N > ``tau_factor``·τ
    with τ changed by < ``tau_rtol`` between checks every ``check_every`` steps, at most
    ``max_steps``; ``runs`` independent ensembles (R̂ across them); ``ensemble``: how one compiled
    call evaluates the walkers (``vmap``, ``map`` = a loop, ``auto`` = vmap on an accelerator or
    for a small cloth, the loop for a large one on a CPU)."""

    sampler: Literal["emcee", "nuts", "both"] = "emcee"
    prior: Literal["log_uniform", "uniform"] = "log_uniform"
    parameterisation: Literal["log", "linear"] = "log"
    moves: Literal["stretch", "de"] = "stretch"
    noise: Literal["fixed", "estimated", "sampled"] = "fixed"
    noise_bounds: tuple[PositiveFloat, PositiveFloat] = (0.1, 10.0)
    walkers: PositiveInt = 32
    init_scale: PositiveFloat = 0.1
    max_steps: PositiveInt = 20000
    check_every: PositiveInt = 100
    tau_factor: PositiveFloat = 50.0
    tau_rtol: PositiveFloat = 0.01
    runs: PositiveInt = 2
    ensemble: Literal["auto", "vmap", "map"] = "auto"
    seed: int = 0
    nuts: NutsConfig = NutsConfig()

    @field_validator("walkers")
    @classmethod
    def _even(cls, value):
        if value % 2:
            raise ValueError(f"must be even (emcee moves half the ensemble at a time), got {value}")
        return value

    @field_validator("noise_bounds")
    @classmethod
    def _around_one(cls, value):
        if not value[0] < 1.0 < value[1]:
            raise ValueError(f"must be [lo, hi] with lo < 1 < hi (multiples of noise_mm), got {list(value)}")
        return value


class FitConfig(_Frozen):
    """The whole ``fabric.yaml``. ``source`` is the file it was read from (paths in it are
    relative to that file's folder)."""

    name: str = Field(min_length=1)
    output: Path | None = None
    capture: CaptureConfig
    cloth: ClothConfig
    scene: SceneConfig = SceneConfig()
    initial_state: InitialStateConfig = InitialStateConfig()
    simulation: SimulationConfig = SimulationConfig()
    fit: FitSection = FitSection()
    posterior: PosteriorConfig | None = None
    source: Path | None = None

    @property
    def base_dir(self) -> Path:
        return self.source.parent if self.source is not None else Path(".")

    def resolve(self, path: Path) -> Path:
        return path if path.is_absolute() else (self.base_dir / path)

    @property
    def capture_path(self) -> Path:
        return self.resolve(self.capture.path)

    @property
    def output_dir(self) -> Path:
        return self.resolve(self.output) if self.output is not None else self.base_dir / "results" / self.name

    def parameter_specs(self) -> dict[str, ParameterConfig]:
        """Every ``ClothParams`` field's entry: the YAML's, else fixed at the Table 3.1 value
        (``density`` at ``cloth.density``); without ``fit.parameters``, the seven constants of
        :data:`DEFAULT_FREE` are free from Table 3.1."""
        given = self.fit.parameters
        out = {}
        for name in FITTABLE:
            default = self.cloth.density if name == "density" else TABLE_3_1[name]
            if given is not None and name in given:
                out[name] = given[name]
            elif given is None and name in DEFAULT_FREE:
                out[name] = ParameterConfig(init=default)
            else:
                out[name] = ParameterConfig(fixed=default)
        return out


def _format_errors(source, exc: ValidationError) -> str:
    lines = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"] if not str(p).startswith("function-"))
        got = err.get("input")
        got_txt = "" if isinstance(got, dict) or got is None else f" (got {got!r})"
        msg = err["msg"].removeprefix("Value error, ")
        lines.append(f"  {loc or '<top level>'}: {msg}{got_txt}")
    return f"{source}: invalid configuration\n" + "\n".join(lines)


def parse_config(data: dict, *, source: Path | str = "<dict>", model=FitConfig):
    """Validate a mapping (already read from YAML) into ``model``; :class:`ConfigError`."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping of keys at the top level, got {type(data).__name__}")
    try:
        return model.model_validate({**data, "source": Path(source)} if model is FitConfig else data)
    except ValidationError as exc:
        raise ConfigError(_format_errors(source, exc)) from None


def read_yaml(path: Path | str) -> dict:
    """The mapping in a YAML file; :class:`ConfigError` naming the file if it is missing or
    not valid YAML."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: configuration file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from None
    if "source" in (data or {}):
        raise ConfigError(f"{path}: 'source' is not a configuration key")
    return {} if data is None else data


def load_config(path: Path | str) -> FitConfig:
    """Read and validate ``fabric.yaml``."""
    path = Path(path)
    return parse_config(read_yaml(path), source=path)


def dump_config(cfg: FitConfig) -> dict:
    """The resolved configuration as plain JSON-able data (defaults filled in)."""
    return cfg.model_dump(mode="json", exclude={"source"})
