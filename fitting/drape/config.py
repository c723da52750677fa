"""The drape capture's configuration: the ``drape:`` section of a YAML (pydantic schema).

Paths may hold environment variables (``${CUSICK_DATA}``), expanded when read; an unset variable
is an :class:`~clothjax.errors.InputError` naming it. Relative paths are relative to ``root``
(itself relative to the YAML's folder). Every key and its meaning is in ``fitting/README.md``
(section *drape*) and ``examples/cusick/drape.yaml``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from clothjax.errors import FileFormatError, InputError

CONSTANTS = ("k_bend", "k_shear", "k_stretch")


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CameraConfig(_Strict):
    """The silhouette camera (:class:`fitting.drape.silhouette.Camera`)."""

    height: float = Field(0.70, gt=0, description="m above the disc centre")
    focal: float = Field(538.0, gt=0, description="px")
    size: int = Field(256, gt=0, description="image side, px")


class DropConfig(_Strict):
    """One drop: its drape OBJ, its silhouette, or both; ``specimen`` groups drops of one specimen."""

    mesh: str | None = None
    silhouette: str | None = None
    specimen: str | None = None


class FitConfig(_Strict):
    """What is fitted and how."""

    modes: tuple[Literal["geometry", "silhouette"], ...] = ("geometry", "silhouette")
    free: tuple[Literal["k_bend", "k_shear", "k_stretch"], ...] = CONSTANTS
    start: dict[str, float] = Field(default_factory=lambda: {"k_bend": 2e-5, "k_shear": 10.0, "k_stretch": 100.0},
                                    description="constants at the given density, N·m and N/m")
    prior_sd_log10: dict[str, float] = Field(default_factory=lambda: {"k_bend": 3.0, "k_shear": 1.0, "k_stretch": 1.0},
                                             description="sd of the Gaussian prior on log10(k/ρ) about the start")
    sigma_geometry: float = Field(0.008, gt=0, description="m per coordinate: the drops' noise floor")
    sigma_silhouette: float = Field(1.5, gt=0, description="px per profile bin")
    profile_bins: int = Field(360, ge=16)
    silhouette_residual: Literal["profile", "sorted"] = Field(
        "profile", description="profile: ρ(φ − ψ) bin by bin, ψ fitted per drop; sorted: the profiles' sorted "
                               "values (the distribution of radii: blind to where the folds are, and to ψ)")
    max_iterations: int = Field(12, ge=1)

    @field_validator("start", "prior_sd_log10")
    @classmethod
    def _known(cls, v):
        bad = set(v) - set(CONSTANTS)
        if bad:
            raise ValueError(f"unknown constant(s) {sorted(bad)}; constants are {list(CONSTANTS)}")
        if any(not (x > 0) for x in v.values()):
            raise ValueError("values must be positive")
        return v


class DrapeConfig(_Strict):
    """The ``drape:`` section."""

    name: str = "drape"
    root: str = "."
    density: float = Field(..., gt=0, description="areal density, kg/m² (the user's: a drape fixes k/ρ only)")
    disc_radius: float = Field(0.09, gt=0, description="support disc radius, m; vertices with (u,v) radius ≤ it are held")
    vt_offset: Literal["auto", 0, 1] = "auto"
    meshes: str | None = Field(None, description="glob of drape OBJs under root")
    silhouettes: str | None = Field(None, description="glob of silhouettes under root, paired with meshes by file stem")
    specimen_pattern: str = Field(r"Sample_(\d+)", description="regex whose group 1 in a file stem names the specimen")
    drops: tuple[DropConfig, ...] = ()
    template_rings: int = Field(25, ge=3, description="rings of the disc mesh for drops without a mesh")
    camera: CameraConfig = CameraConfig()
    fit: FitConfig = FitConfig()
    output: str = "results/drape"


def _expand(s: str, where: str) -> str:
    out = os.path.expandvars(s)
    left = re.findall(r"\$\{?(\w+)\}?", out)
    if left:
        raise InputError(f"{where}: environment variable {left[0]} is not set (in {s!r})")
    return out


def load_drape_config(path) -> tuple[DrapeConfig, Path]:
    """The configuration in the YAML at ``path`` and its resolved root folder."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise FileFormatError(f"{path}: cannot be read as YAML ({exc})") from None
    if not isinstance(doc, dict) or "drape" not in doc:
        raise InputError(f"{path}: a drape configuration needs a top-level 'drape:' section")
    try:
        cfg = DrapeConfig(**(doc["drape"] or {}))
    except ValidationError as exc:
        raise InputError(f"{path}: drape: {exc}") from None
    root = Path(_expand(cfg.root, f"{path}: drape.root"))
    if not root.is_absolute():
        root = path.parent / root
    if not root.is_dir():
        raise InputError(f"{path}: drape.root {root} is not a folder")
    return cfg, root


def resolve_drops(cfg: DrapeConfig, root: Path) -> list[dict]:
    """Each drop as ``{"name", "mesh", "silhouette", "specimen"}`` (paths or None), from the
    globs (paired by file stem) and the explicit list. InputError when there is none, or a
    listed file is missing."""
    drops: dict[str, dict] = {}

    def specimen_of(stem):
        m = re.search(cfg.specimen_pattern, stem)
        return m.group(1) if m else stem

    for key in ("meshes", "silhouettes"):
        pattern = getattr(cfg, key)
        if pattern:
            files = sorted(root.glob(_expand(pattern, f"drape.{key}")))
            if not files:
                raise InputError(f"drape.{key}: no file matches {pattern!r} under {root}")
            for f in files:
                d = drops.setdefault(f.stem, {"name": f.stem, "mesh": None, "silhouette": None,
                                              "specimen": specimen_of(f.stem)})
                d["mesh" if key == "meshes" else "silhouette"] = f
    for i, dc in enumerate(cfg.drops):
        if dc.mesh is None and dc.silhouette is None:
            raise InputError(f"drape.drops[{i}]: give a mesh, a silhouette or both")
        paths = {k: (None if getattr(dc, k) is None else root / _expand(getattr(dc, k), f"drape.drops[{i}].{k}"))
                 for k in ("mesh", "silhouette")}
        for k, p in paths.items():
            if p is not None and not p.is_file():
                raise InputError(f"drape.drops[{i}].{k}: no such file {p}")
        stem = (paths["mesh"] or paths["silhouette"]).stem
        drops[stem] = {"name": stem, **paths, "specimen": dc.specimen or specimen_of(stem)}
    if not drops:
        raise InputError("drape: no drops; give meshes/silhouettes globs or a drops list")
    return list(drops.values())
