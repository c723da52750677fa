"""Tests for clothjax.export: atomic NPZ / OBJ / PLY writers and the OBJ reader."""

import numpy as np
import pytest

from clothjax.export import atomic_output, export_frames, read_obj, save_npz, write_obj, write_ply


def grid_mesh(m=10, size=0.5):
    """m x m vertex grid in the z=0 plane: x (m*m, 3) metres, faces (2(m-1)^2, 3), uv (m*m, 2)."""
    u, v = np.meshgrid(np.linspace(0, size, m), np.linspace(0, size, m), indexing="ij")
    uv = np.stack([u, v], -1).reshape(-1, 2)
    rng = np.random.default_rng(1)
    x = np.column_stack([uv, 0.01 * rng.standard_normal(m * m)])
    i = np.arange(m * m).reshape(m, m)
    a, b, c, d = i[:-1, :-1].ravel(), i[1:, :-1].ravel(), i[1:, 1:].ravel(), i[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return x, faces, uv


def no_temp_files(folder):
    return [p.name for p in folder.iterdir() if ".tmp" in p.name]


def test_obj_round_trip_without_uv(tmp_path):
    x, f, _ = grid_mesh()
    p = write_obj(tmp_path / "a" / "b" / "m.obj", x, f)  # parent folders are created
    x2, f2, uv2 = read_obj(p)
    np.testing.assert_array_equal(x2, x)  # 17 significant digits: bit-exact
    np.testing.assert_array_equal(f2, f)
    assert uv2 is None
    assert no_temp_files(p.parent) == []


def test_obj_round_trip_with_uv(tmp_path):
    x, f, uv = grid_mesh()
    p = write_obj(tmp_path / "m.obj", x, f, uv=uv)
    text = p.read_text()
    assert text.count("\nvt ") == len(uv)
    assert "f 1/1 " in text
    x2, f2, uv2 = read_obj(p)
    np.testing.assert_array_equal(x2, x)
    np.testing.assert_array_equal(f2, f)
    np.testing.assert_array_equal(uv2, uv)


def test_write_obj_accepts_jax_arrays(tmp_path):
    jnp = pytest.importorskip("jax.numpy")
    x, f, uv = grid_mesh(4)
    p = write_obj(tmp_path / "j.obj", jnp.asarray(x), jnp.asarray(f), uv=jnp.asarray(uv))
    x2, f2, uv2 = read_obj(p)
    np.testing.assert_allclose(x2, x)
    np.testing.assert_array_equal(f2, f)


def test_read_obj_quads_slashes_negative_indices_and_comments(tmp_path):
    p = tmp_path / "q.obj"
    p.write_text(
        "# a unit square as one quad\n"
        "o square\n"
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0  # trailing comment\n"
        "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
        "vn 0 0 1\n"
        "usemtl cloth\n"
        "f 1/1/1 2/2/1 -2/-2/1 -1/-1/1\n"
    )
    x, f, uv = read_obj(p)
    assert x.shape == (4, 3)
    np.testing.assert_array_equal(f, [[0, 1, 2], [0, 2, 3]])
    np.testing.assert_array_equal(uv, [[0, 0], [1, 0], [1, 1], [0, 1]])


def test_read_obj_normals_without_texture(tmp_path):
    p = tmp_path / "n.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1\n")
    x, f, uv = read_obj(p)
    np.testing.assert_array_equal(f, [[0, 1, 2]])
    assert uv is None


def test_read_obj_seam_raises(tmp_path):
    p = tmp_path / "seam.obj"
    p.write_text(
        "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
        "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nvt 0.5 0.5\n"
        "f 1/1 2/2 3/3\n"
        "f 1/5 3/3 4/4\n"  # vertex 1 gets a second, different texture coordinate
    )
    with pytest.raises(ValueError, match=r"seam.obj:11: vertex 1 .* at line 10; per-vertex uv is required"):
        read_obj(p)


def test_read_obj_duplicate_identical_vt_is_not_a_seam(tmp_path):
    p = tmp_path / "dup.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nvt 0 0\nf 1/1 2/2 3/3\nf 1/4 3/3 2/2\n")
    _, f, uv = read_obj(p)
    assert f.shape == (2, 3)
    np.testing.assert_array_equal(uv, [[0, 0], [1, 0], [0, 1]])


@pytest.mark.parametrize(
    "body, message",
    [
        ("v 0 0\n", r"bad.obj:1.*at least 3"),
        ("v 0 zero 0\n", r"bad.obj:1.*non-numeric"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n", r"bad.obj:4.*vertex index 4"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n", r"bad.obj:4.*not an integer"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n", r"bad.obj:4.*index 0"),
        ("v 0 0 0\nv 1 0 0\nf 1 2\n", r"bad.obj:3.*at least 3 corners"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2 3\n", r"bad.obj:5.*all faces must have vt or none"),
        ("# nothing here\n", r"bad.obj.*no vertices"),
    ],
)
def test_read_obj_malformed_names_file_and_line(tmp_path, body, message):
    p = tmp_path / "bad.obj"
    p.write_text(body)
    with pytest.raises(ValueError, match=message):
        read_obj(p)


def test_read_obj_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.obj"):
        read_obj(tmp_path / "nope.obj")


def test_ply_header_and_body(tmp_path):
    x, f, _ = grid_mesh(5)
    colors = np.linspace(0, 1, len(x) * 3).reshape(-1, 3)
    p = write_ply(tmp_path / "m.ply", x, f, vertex_colors=colors)
    lines = p.read_text().splitlines()
    end = lines.index("end_header")
    header = lines[:end]
    assert header[0] == "ply" and header[1] == "format ascii 1.0"
    assert f"element vertex {len(x)}" in header
    assert f"element face {len(f)}" in header
    assert any(h.endswith(" red") for h in header) and any(h.endswith(" blue") for h in header)
    body = lines[end + 1 :]
    assert len(body) == len(x) + len(f)
    first = body[0].split()
    np.testing.assert_allclose([float(v) for v in first[:3]], x[0])
    assert [int(v) for v in first[3:]] == [0, 3, 7]  # round(255 * [0, 1/74, 2/74])
    assert body[len(x)].split() == ["3"] + [str(i) for i in f[0]]
    assert no_temp_files(tmp_path) == []


def test_save_npz_atomic_and_loadable(tmp_path):
    x, f, _ = grid_mesh(4)
    p = save_npz(tmp_path / "out" / "state.npz", x=x, faces=f, t=np.float64(0.5))
    with np.load(p) as d:
        np.testing.assert_array_equal(d["x"], x)
        np.testing.assert_array_equal(d["faces"], f)
        assert float(d["t"]) == 0.5
    assert no_temp_files(p.parent) == []
    with pytest.raises(ValueError, match="'bad'.*object"):
        save_npz(tmp_path / "o.npz", bad=np.array([{}, 1], dtype=object))
    assert not (tmp_path / "o.npz").exists()


def test_failed_write_keeps_old_file_and_leaves_no_temp(tmp_path):
    x, f, _ = grid_mesh(4)
    p = write_obj(tmp_path / "m.obj", x, f)
    before = p.read_text()
    x_bad = x.copy()
    x_bad[3, 1] = np.nan
    with pytest.raises(ValueError, match=r"x: 1 vertex positions are not finite.*row 3"):
        write_obj(p, x_bad, f)
    assert p.read_text() == before
    assert no_temp_files(tmp_path) == []


def test_atomic_output_interrupted_mid_write(tmp_path):
    p = tmp_path / "result.txt"
    p.write_text("old")
    with pytest.raises(RuntimeError, match="crash"):
        with atomic_output(p) as tmp:
            assert tmp.parent == tmp_path and tmp.suffix == ".txt"
            tmp.write_text("half-writ")
            raise RuntimeError("crash")
    assert p.read_text() == "old"
    assert [q.name for q in tmp_path.iterdir()] == ["result.txt"]
    with atomic_output(p) as tmp:
        tmp.write_text("new")
    assert p.read_text() == "new"
    assert [q.name for q in tmp_path.iterdir()] == ["result.txt"]


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"x": np.zeros((4, 2))}, r"x: expected shape \(n, 3\)"),
        ({"faces": np.zeros((2, 4), int)}, r"faces: expected shape \(F, 3\)"),
        ({"faces": np.zeros((2, 3))}, r"faces: expected an integer array"),
        ({"faces": np.array([[0, 1, 16]])}, r"faces: indices must lie in \[0, 16\)"),
        ({"uv": np.zeros((16, 3))}, r"uv: expected shape \(16, 2\)"),
        ({"uv": np.full((16, 2), np.inf)}, r"uv: contains non-finite"),
    ],
)
def test_write_obj_bad_shapes(tmp_path, kwargs, message):
    x, f, _ = grid_mesh(4)
    args = {"x": x, "faces": f, "uv": None, **kwargs}
    with pytest.raises(ValueError, match=message):
        write_obj(tmp_path / "m.obj", args["x"], args["faces"], uv=args["uv"])
    assert list(tmp_path.iterdir()) == []


def test_write_ply_bad_colors(tmp_path):
    x, f, _ = grid_mesh(4)
    with pytest.raises(ValueError, match=r"vertex_colors: expected shape \(16, 3\)"):
        write_ply(tmp_path / "m.ply", x, f, vertex_colors=np.zeros((16, 4)))
    with pytest.raises(ValueError, match=r"vertex_colors: .*\[0, 1\]"):
        write_ply(tmp_path / "m.ply", x, f, vertex_colors=np.full((16, 3), 2.0))


def test_export_frames(tmp_path):
    x, f, uv = grid_mesh(4)
    frames = np.stack([x + [0, 0, -0.1 * k] for k in range(3)])
    paths = export_frames(tmp_path / "frames", frames, f, uv=uv)
    assert [p.name for p in paths] == ["frame_0000.obj", "frame_0001.obj", "frame_0002.obj"]
    for k, p in enumerate(paths):
        xk, fk, uvk = read_obj(p)
        np.testing.assert_array_equal(xk, frames[k])
        np.testing.assert_array_equal(uvk, uv)
    plys = export_frames(tmp_path / "ply", frames, f, fmt="ply", stem="drape")
    assert [p.name for p in plys] == ["drape_0000.ply", "drape_0001.ply", "drape_0002.ply"]
    with pytest.raises(ValueError, match=r"frames_x: expected shape \(T, n, 3\)"):
        export_frames(tmp_path, x, f)
    with pytest.raises(ValueError, match="fmt"):
        export_frames(tmp_path, frames, f, fmt="stl")
    bad = frames.copy()
    bad[2, 0, 0] = np.nan
    with pytest.raises(ValueError, match=r"frames_x\[2\]: x: 1 vertex positions are not finite"):
        export_frames(tmp_path / "bad", bad, f)


def test_demo_writes_its_outputs(tmp_path):
    """The README's main job (``make demo``), on a small cloth and a short drop."""
    from clothjax import demo

    demo.main(["--out", str(tmp_path), "--patches", "10", "--seconds", "0.2", "--frames", "2"])
    for name in ("drape.png", "rollout.npz"):
        assert (tmp_path / name).stat().st_size > 0
    assert list((tmp_path / "frames").glob("*.obj"))
