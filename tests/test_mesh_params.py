import numpy as np
import pytest

import clothjax as cj
from clothjax import export


def test_grid_mesh_counts_areas_and_masses():
    mesh = cj.grid_mesh(4, 3, 2.0, 1.5)
    assert mesh.n_vertices == 5 * 4 and mesh.n_triangles == 2 * 12
    np.testing.assert_allclose(float(np.sum(mesh.tri_area)), 3.0)
    np.testing.assert_allclose(float(np.sum(mesh.vertex_area)), 3.0)
    p = cj.ClothParams(density=0.2)
    np.testing.assert_allclose(float(np.sum(cj.vertex_masses(mesh, p))), 0.6)
    # interior edges: horizontal + vertical + diagonals
    n_interior = 2 * 4 + 3 * 3 + 12
    assert mesh.bend_quads.shape == (n_interior, 4)


def test_degenerate_triangle_is_rejected_with_its_index():
    uv = np.array([[0, 0], [1, 0], [0, 1], [2, 0]], float)
    faces = np.array([[0, 1, 2], [0, 1, 3]])
    with pytest.raises(ValueError, match="triangle 1"):
        cj.mesh_from_arrays(uv, faces)


def test_non_manifold_edge_is_rejected():
    uv = np.array([[0, 0], [1, 0], [0, 1], [1, 1], [0.5, -1]], float)
    faces = np.array([[0, 1, 2], [1, 0, 4], [0, 1, 3]])
    with pytest.raises(ValueError, match="non-manifold edge"):
        cj.mesh_from_arrays(uv, faces)


def test_obj_round_trip_with_texture_coordinates(tmp_path):
    mesh = cj.grid_mesh(3, 2, 0.6, 0.4)
    x = np.asarray(mesh.x_rest) + np.array([0.0, 0.0, 0.1])
    path = export.write_obj(tmp_path / "cloth.obj", x, mesh.faces, uv=mesh.uv)
    loaded = cj.load_obj_mesh(path)
    np.testing.assert_allclose(np.asarray(loaded.uv), np.asarray(mesh.uv))
    np.testing.assert_allclose(np.asarray(loaded.x_rest), x)
    np.testing.assert_allclose(np.asarray(loaded.tri_area), np.asarray(mesh.tri_area))


def test_obj_without_uv_is_rejected(tmp_path):
    path = tmp_path / "plain.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(ValueError, match="texture coordinates"):
        cj.load_obj_mesh(path)


def test_refine_preserves_area_and_quadruples_triangles():
    mesh = cj.grid_mesh(2, 2)
    fine, x = cj.refine_1to4(mesh)
    assert fine.n_triangles == 4 * mesh.n_triangles
    np.testing.assert_allclose(float(np.sum(fine.tri_area)), float(np.sum(mesh.tri_area)))


def test_params_defaults_are_table_3_1():
    p = cj.ClothParams()
    expected = dict(k_stretch=100, k_shear=10, k_bend=1e-5, d_stretch=20, d_shear=2, d_bend=2e-6,
                    k_drag=0.1)
    for k, v in expected.items():
        assert float(getattr(p, k)) == pytest.approx(v)


@pytest.mark.parametrize("field,value", [("k_bend", -1.0), ("d_stretch", float("nan")),
                                         ("density", 0.0), ("k_drag", float("inf"))])
def test_bad_params_are_rejected_naming_the_field(field, value):
    with pytest.raises(ValueError, match=f"ClothParams.{field}"):
        cj.ClothParams(**{field: value})


def test_params_replace_and_unknown_field():
    p = cj.ClothParams().replace(k_shear=3.0)
    assert float(p.k_shear) == 3.0
    with pytest.raises(ValueError, match="no field"):
        cj.ClothParams().replace(k_sheer=3.0)


def test_model_rejects_bad_inputs():
    mesh = cj.grid_mesh(2, 2)
    with pytest.raises(ValueError, match="pins"):
        cj.make_model(mesh, pins=[100])
    with pytest.raises(ValueError, match="area_scaling"):
        cj.make_model(mesh, area_scaling="cube")
    with pytest.raises(ValueError, match="gravity"):
        cj.make_model(mesh, gravity=(0, 0))
