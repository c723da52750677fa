"""fitting.drape: the drape reader's checks, the silhouette camera and profiles, and a fit of a
drape that the project simulates itself on a coarse disc (float64)."""

import math

import jax.numpy as jnp
import numpy as np
import pytest
import yaml
from PIL import Image

import clothjax as cj
from clothjax.errors import FileFormatError, InputError
from clothjax.static import solve_static
from fitting.drape.config import DrapeConfig, FitConfig
from fitting.drape.fit import fit, make_drop
from fitting.drape.reader import read_drape
from fitting.drape.run import main
from fitting.drape.silhouette import (Camera, bin_angles, estimate_rotation, load_silhouette,
                                      measured_profile, render_mask, simulated_profile)
from fitting.drape.specimen import (count_nodes, disc_mesh, drape_coefficient, fold_guess,
                                    held_vertices)

TRUE = cj.ClothParams(k_stretch=100.0, k_shear=10.0, k_bend=3e-5, density=0.2)


def write_obj(path, x, uv, faces, *, dummy_vt=True, with_vt=True):
    lines = [f"v {a} {b} {c}" for a, b, c in x]
    if with_vt:
        lines += (["vt 0.0 0.0"] if dummy_vt else []) + [f"vt {u} {v}" for u, v in uv]
    lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in np.asarray(faces) + 1]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def truth():
    """A simulated drape: the equilibrium of a 133-vertex disc at TRUE from a 5-fold start."""
    mesh = disc_mesh(rings=6)
    uv, faces = np.asarray(mesh.uv), np.asarray(mesh.faces)
    model = cj.make_model(mesh, pins=held_vertices(uv))
    res = solve_static(model, TRUE, fold_guess(uv, 5, phase=0.3))
    assert res.converged
    return uv, faces, res.x


def test_reader_takes_the_off_by_one_vt_and_checks_the_file(tmp_path, truth):
    uv, faces, x = truth
    d = read_drape(write_obj(tmp_path / "a.obj", x, uv, faces))
    assert np.allclose(d.uv, uv) and np.allclose(d.x, x) and abs(d.radius - 0.15) < 1e-9
    assert np.allclose(read_drape(write_obj(tmp_path / "b.obj", x, uv, faces, dummy_vt=False)).uv, uv)
    with pytest.raises(FileFormatError, match="no texture coordinates"):
        read_drape(write_obj(tmp_path / "c.obj", x, uv, faces, with_vt=False))
    inner = np.flatnonzero(np.hypot(*uv.T) < 0.14)
    shifted = uv.copy()
    shifted[inner] = uv[np.random.default_rng(0).permutation(inner)]        # (u,v) of other vertices
    with pytest.raises(FileFormatError, match="not this drape's"):
        read_drape(write_obj(tmp_path / "d.obj", x, shifted, faces, dummy_vt=False))
    keep = ~np.any(faces == 0, axis=1)                                       # a hole at the centre
    with pytest.raises(FileFormatError, match="not a disc"):
        read_drape(write_obj(tmp_path / "e.obj", x, uv, faces[keep]))


def test_silhouette_size_is_checked(tmp_path):
    Image.fromarray(np.full((100, 120), 255, np.uint8)).save(tmp_path / "s.png")
    with pytest.raises(FileFormatError, match="120×100 px"):
        load_silhouette(tmp_path / "s.png", Camera())


def test_profiles_and_rotation(tmp_path, truth):
    uv, faces, x = truth
    cam = Camera()
    mask = render_mask(x, faces, cam)
    Image.fromarray(np.where(mask, 0, 255).astype(np.uint8)).save(tmp_path / "s.png")
    meas = measured_profile(load_silhouette(tmp_path / "s.png", cam), cam, 180)
    hem = np.flatnonzero(np.isclose(np.hypot(*uv.T), 0.15))
    hem = hem[np.argsort(np.arctan2(uv[hem, 1], uv[hem, 0]))]
    phi = bin_angles(180)
    sim = np.asarray(simulated_profile(jnp.asarray(x), hem, cam, jnp.asarray(phi)))
    assert np.sqrt(np.mean((sim - meas) ** 2)) < 1.0                         # px
    psi = math.radians(30.0)
    rot = np.array([[math.cos(psi), -math.sin(psi), 0], [math.sin(psi), math.cos(psi), 0], [0, 0, 1]])
    sim_rot = np.asarray(simulated_profile(jnp.asarray(x @ rot.T), hem, cam, jnp.asarray(phi)))
    assert abs(estimate_rotation(sim, sim_rot) - psi) < math.radians(2.0)
    assert count_nodes(sim) == 5
    dc = drape_coefficient(x, faces)
    assert 0.0 < dc < 1.0 and abs(drape_coefficient(np.c_[uv, 0 * uv[:, 0]], faces) - 1.0) < 0.02


def test_fit_recovers_the_bending_ratio_from_geometry_and_silhouette(truth):
    uv, faces, x = truth
    cam = Camera()
    cfg = DrapeConfig(density=0.2, fit=FitConfig(free=("k_bend",), start={"k_bend": 1.5e-5, "k_shear": 10.0,
                                                                          "k_stretch": 100.0}, max_iterations=6,
                                                 profile_bins=120))
    mask = render_mask(x, faces, cam)
    drop = make_drop("sim", "1", uv, faces, cfg, cam, x_meas=x, mask=mask)
    geo = fit([drop], cfg, cam, "geometry", log=lambda s: None)
    kb = geo["constants"]["k_bend"]
    assert abs(kb["per_density"] / (3e-5 / 0.2) - 1) < 0.01
    assert kb["interval95_per_density"][0] < 3e-5 / 0.2 < kb["interval95_per_density"][1]
    assert kb["determined"] and geo["per_drop"][0]["same_branch"]
    assert abs(geo["per_drop"][0]["dc_fitted"] - geo["per_drop"][0]["dc_measured"]) < 0.01
    drop = make_drop("sim", "1", uv, faces, cfg, cam, x_meas=x, mask=mask)
    sil = fit([drop], cfg, cam, "silhouette", log=lambda s: None)
    assert abs(sil["constants"]["k_bend"]["per_density"] / (3e-5 / 0.2) - 1) < 0.2


def test_cli_errors(tmp_path, capsys):
    (tmp_path / "a.yaml").write_text(yaml.safe_dump({"fabric": {}}))
    assert main_exit(tmp_path / "a.yaml") == 2
    assert "top-level 'drape:'" in capsys.readouterr().err
    (tmp_path / "b.yaml").write_text(yaml.safe_dump({"drape": {"density": 0.2, "root": "${CLOTHJAX_NO_SUCH_VAR}"}}))
    assert main_exit(tmp_path / "b.yaml") == 2
    assert "CLOTHJAX_NO_SUCH_VAR is not set" in capsys.readouterr().err
    Image.fromarray(np.full((64, 64), 255, np.uint8)).save(tmp_path / "s.jpg")
    (tmp_path / "c.yaml").write_text(yaml.safe_dump({"drape": {"density": 0.2, "silhouettes": "*.jpg"}}))
    assert main_exit(tmp_path / "c.yaml") == 2
    assert "64×64 px" in capsys.readouterr().err


def main_exit(path):
    from clothjax.errors import cli_errors
    return cli_errors(main, [str(path)])
