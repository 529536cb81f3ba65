"""ICT-FaceKit loader and the fast OBJ reader: synthetic ICT-layout folders, plus the shared real data."""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from momoprt_torch import load_model
from momoprt_torch.io import srgb_to_linear
from momoprt_torch.mesh import vertex_normals
from momoprt_torch.morphable.ict import (
    ICT_DEFAULT_REGIONS,
    ICT_EXPRESSIONS,
    ICT_NUM_VERTICES,
    ICT_REGIONS,
    ICT_SKIN_ALBEDO_SRGB,
    find_ict_folder,
    load_ict_facekit,
)
from momoprt_torch.morphable.ict_asset import GRID_MM
from momoprt_torch.morphable.obj import read_obj, read_obj_vertices, triangulate_polygons

# Mode deltas sit on a 1/256 mm grid (ict_asset.quantize_deltas): at most half a step off the source.
GRID_TOL = GRID_MM / 2 + 1e-5

# The shared data sits beside the checkout (shared/ next to the repository), or where MOMOPRT_ICT_DIR says.
ICT_ROOT = Path(
    os.environ.get("MOMOPRT_ICT_DIR", Path(__file__).resolve().parents[2] / "shared/data/ict-facekit")
)
HAVE_ICT = (ICT_ROOT / "FaceXModel" / "generic_neutral_mesh.obj").exists()
needs_ict = pytest.mark.skipif(not HAVE_ICT, reason=f"ICT-FaceKit data not found at {ICT_ROOT}")


# ------------------------------------------------------------------------- slow, obvious references
def reference_obj(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Line-by-line OBJ reading and fan triangulation: the obvious version of obj.read_obj."""
    verts, faces = [], []
    for line in path.read_text().splitlines():
        tok = line.split()
        if not tok:
            continue
        if tok[0] == "v":
            verts.append([float(t) for t in tok[1:4]])
        elif tok[0] == "f":
            c = [int(t.split("/")[0]) for t in tok[1:]]
            c = [i - 1 if i > 0 else len(verts) + i for i in c]
            faces.extend([c[0], c[i], c[i + 1]] for i in range(1, len(c) - 1))
    return np.array(verts), np.array(faces, dtype=np.int64)


# ------------------------------------------------------------------------- synthetic ICT-layout folders
def uv_sphere(n_lon: int = 12, n_lat: int = 8, radius: float = 10.0):
    """A closed sphere of quads with triangle fans at the poles, counter-clockwise from outside (cm)."""
    lat = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    ring = np.stack([np.sin(la) * np.sin(lo), np.cos(la), np.sin(la) * np.cos(lo)], -1).reshape(-1, 3)
    verts = np.concatenate([[[0, 1, 0]], ring, [[0, -1, 0]]]) * radius
    idx = np.arange(ring.shape[0]).reshape(n_lat - 1, n_lon) + 1
    nxt = np.roll(idx, -1, axis=1)
    # Counter-clockwise from outside (verified by the outward-normal test below).
    quads = np.stack([idx[:-1], idx[1:], nxt[1:], nxt[:-1]], -1).reshape(-1, 4)
    top = [[0, idx[0, j], nxt[0, j]] for j in range(n_lon)]
    bottom = [[len(verts) - 1, nxt[-1, j], idx[-1, j]] for j in range(n_lon)]
    return verts, [*top, *quads.tolist(), *bottom]


def write_obj(path: Path, verts: np.ndarray, polys, header: bool = True) -> Path:
    lines = ["# synthetic ICT-layout OBJ", "mtllib ICTFaceModelMaterial.mtl"] if header else []
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in verts]
    lines += [f"vt {0.5:.3f} {0.5:.3f}"] * 3
    for i, p in enumerate(polys):
        if i % 7 == 0:
            lines.append(f"usemtl M_{i % 3}")
        lines.append("f " + " ".join(f"{c + 1}/{(c % 3) + 1}" for c in p))
    path.write_text("\n".join(lines) + "\n")
    return path


def synthetic_ict(
    folder: Path, n_id: int = 3, expressions=("jawOpen", "eyeBlink_L"), seed: int = 0, with_json: bool = True
):
    """A FaceXModel folder with a small sphere: neutral, identityNNN and expression OBJs, JSON indices."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    verts, polys = uv_sphere()
    write_obj(folder / "generic_neutral_mesh.obj", verts, polys)
    deltas = {}
    for k in range(n_id):
        d = rng.normal(0, 0.3, verts.shape)
        deltas[f"identity{k:03d}"] = d
        write_obj(folder / f"identity{k:03d}.obj", verts + d, polys)
    for name in expressions:
        d = rng.normal(0, 0.1, verts.shape)
        deltas[name] = d
        write_obj(folder / f"{name}.obj", verts + d, polys)
    if with_json:
        info = {
            "expressions": list(ICT_EXPRESSIONS),
            "idx_to_landmark_verts": rng.integers(0, len(verts), 68).tolist(),
            "idx_to_fitting_verts": list(range(0, len(verts), 2)),
            "idx_to_rigid_verts": [0, 1, 2],
            "idx_to_rigid_landmark_idx": [0, 36, 45],
        }
        (folder / "vertex_indices.json").write_text(json.dumps(info))
    return verts, polys, deltas


@pytest.fixture()
def synth(tmp_path):
    root = tmp_path / "ict"
    verts, polys, deltas = synthetic_ict(root / "FaceXModel")
    return root, verts, polys, deltas


# ------------------------------------------------------------------------- OBJ reader
def test_obj_reader_matches_reference(tmp_path):
    verts, polys = uv_sphere()
    path = write_obj(tmp_path / "s.obj", verts, polys)
    mesh = read_obj(path)
    ref_v, ref_f = reference_obj(path)
    np.testing.assert_allclose(mesh.vertices, ref_v, rtol=1e-6)
    assert np.array_equal(mesh.faces, ref_f)
    assert np.bincount(mesh.polygon_sizes).tolist()[3:] == [24, 12 * 6]
    assert mesh.faces.shape[0] == 24 + 2 * 72 and np.array_equal(
        mesh.polygon[:16], [*range(12), 12, 12, 13, 13]
    )
    np.testing.assert_array_equal(read_obj_vertices(path), mesh.vertices)


def test_obj_reader_edge_cases(tmp_path):
    p = tmp_path / "e.obj"
    # CRLF, tabs, extra spaces, vertex colours, relative (negative) indices, a pentagon, split v runs.
    p.write_bytes(
        b"v 0 0 0 1 0 0\r\nv 1 0 0 1 0 0\r\n# gap\r\nv\t1 1 0 1 0 0\r\nv 0 1 0 1 0 0\r\nv 0.5 2 0 0 0 0\r\n"
        b"f  1//1 2//2   3//3 4//4 5//5 \r\nf -1 -2 -3\r\n"
    )
    mesh = read_obj(p)
    assert mesh.vertices.shape == (5, 3)
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 3, 4], [4, 3, 2]]
    assert mesh.polygon.tolist() == [0, 0, 0, 1]
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0\nv 1 1 1\nf 1 2 3\n")
    with pytest.raises(ValueError, match="'v' lines"):
        read_obj(bad)
    bad.write_text("v 0 0 0\nv 1 zero 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(ValueError, match="'v' lines"):
        read_obj(bad)
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 x\n")
    with pytest.raises(ValueError, match="'f' lines"):
        read_obj(bad)
    bad.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with pytest.raises(ValueError, match="outside"):
        read_obj(bad)
    bad.write_text("hello\n")
    with pytest.raises(ValueError, match="no vertex"):
        read_obj(bad)
    with pytest.raises(FileNotFoundError):
        read_obj(tmp_path / "none.obj")
    with pytest.raises(ValueError, match="at least 3"):
        triangulate_polygons(np.arange(5), np.array([3, 2]))


def test_obj_cache_is_keyed_by_file_state(tmp_path):
    verts, polys = uv_sphere()
    path = write_obj(tmp_path / "s.obj", verts, polys)
    cache = tmp_path / "cache"
    first = read_obj(path, cache)
    assert len(list((cache / "obj").glob("*.npz"))) == 1
    again = read_obj(path, cache)
    assert np.array_equal(first.vertices, again.vertices) and np.array_equal(first.faces, again.faces)
    write_obj(path, verts * 2, polys)  # new content (and size): must be re-parsed
    os.utime(path, ns=(time.time_ns(), time.time_ns() + 10**9))
    np.testing.assert_allclose(read_obj(path, cache).vertices, 2 * first.vertices, atol=1e-4)


# ------------------------------------------------------------------------- synthetic ICT folders
def test_synthetic_ict_sizes_units_and_bases(synth, tmp_path):
    root, verts, _polys, deltas = synth
    with pytest.warns(UserWarning, match="region table"):
        m = load_ict_facekit(root, cache=tmp_path / "cache")
    nv = len(verts)
    assert (m.num_vertices, m.num_faces) == (nv, 24 + 2 * 72)
    assert (m.num_shape, m.num_expression, m.num_color) == (3, 2, 0)
    # The expression order follows ICT's list, not the order of the files.
    assert m.expression_names == ["eyeBlink_L", "jawOpen"] and m.expression_range == (0.0, 1.0)
    torch.testing.assert_close(m.mean.double(), torch.from_numpy(verts) * 10, atol=1e-4, rtol=1e-5)
    for k in range(3):
        torch.testing.assert_close(
            m.shape_basis[..., k].double(),
            torch.from_numpy(deltas[f"identity{k:03d}"]) * 10,
            atol=GRID_TOL,
            rtol=0,
        )
    torch.testing.assert_close(
        m.expression_basis[..., 1].double(), torch.from_numpy(deltas["jawOpen"]) * 10, atol=GRID_TOL, rtol=0
    )
    info = json.loads((root / "FaceXModel" / "vertex_indices.json").read_text())
    assert m.landmarks.tolist() == info["idx_to_landmark_verts"]
    assert m.region_names == ["fitting", "rigid"] and int(m.region("rigid").sum()) == 3
    alb = srgb_to_linear(torch.tensor(ICT_SKIN_ALBEDO_SRGB))
    torch.testing.assert_close(m.albedo()[0], alb.expand(nv, 3))
    assert m.metadata["units"] == "mm" and m.metadata["num_identity_files"] == 3
    assert m.metadata["num_expression_files"] == 2 and len(m.metadata["missing_expressions"]) == 51
    # Quads and pole triangles keep their counter-clockwise winding: every normal points outward.
    n = vertex_normals(m.mean.double(), m.faces)
    assert bool(((n * m.mean.double()).sum(-1) > 0).all())
    # FaceXModel itself or its parent; load_model dispatches on the folder.
    assert find_ict_folder(root) == find_ict_folder(root / "FaceXModel")
    with pytest.warns(UserWarning):
        again = load_model(root / "FaceXModel", cache=False, dtype=torch.float64)
    assert again.dtype == torch.float64 and again.model_hash() == m.model_hash()


def test_synthetic_ict_selection_and_errors(synth):
    root, *_ = synth
    with pytest.warns(UserWarning):
        m = load_ict_facekit(root, identities=[2, 0], expressions=["jawOpen"], cache=False)
    assert m.num_shape == 2 and m.metadata["identity_indices"] == [2, 0] and m.expression_names == ["jawOpen"]
    with pytest.warns(UserWarning):
        assert load_ict_facekit(root, identities=1, expressions=0, cache=False).num_shape == 1
    with pytest.raises(FileNotFoundError, match="identity modes 3-4"):
        load_ict_facekit(root, identities=5, cache=False)
    with pytest.raises(FileNotFoundError, match="mouthPucker"):
        load_ict_facekit(root, expressions=["mouthPucker"], cache=False)
    with pytest.raises(ValueError, match="unknown ICT-FaceKit regions"):
        load_ict_facekit(root, regions=["nose"], cache=False)


def test_synthetic_ict_partial_folder_is_reported(tmp_path, caplog):
    root = tmp_path / "FaceXModel"
    synthetic_ict(root, n_id=2, expressions=("mouthSmile_R",))
    (root / "identity001.obj").unlink()
    shutil.copy(root / "identity000.obj", root / "identity005.obj")
    with caplog.at_level(logging.INFO, logger="momoprt_torch.morphable.ict"), pytest.warns(UserWarning):
        m = load_ict_facekit(root, cache=False)
    assert m.metadata["identity_indices"] == [0, 5]
    text = caplog.text
    assert "2/100 identity files" in text and "missing 1-4, 6-99" in text
    assert "1/53 expression files" in text and "browDown_L" in text


@pytest.mark.filterwarnings("ignore:.*region table")
def test_synthetic_ict_missing_neutral_and_mismatched_files(tmp_path):
    root = tmp_path / "FaceXModel"
    synthetic_ict(root)
    with pytest.raises(FileNotFoundError, match="no such|not found"):
        load_ict_facekit(tmp_path / "nowhere", cache=False)
    (root / "identity001.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(ValueError, match="identity001.obj: expected 86 vertices"):
        load_ict_facekit(root, cache=False)
    (root / "generic_neutral_mesh.obj").unlink()
    with pytest.raises(FileNotFoundError, match="generic_neutral_mesh.obj"):
        load_ict_facekit(tmp_path, cache=False)


def test_synthetic_ict_without_json_has_no_landmarks(tmp_path):
    root = tmp_path / "FaceXModel"
    synthetic_ict(root, with_json=False)
    with pytest.warns(UserWarning, match="vertex_indices.json"):
        m = load_ict_facekit(root, cache=False)
    assert int(m.landmark_mask.sum()) == 0 and m.num_expression == 2


def test_full_size_synthetic_regions(tmp_path):
    """A mesh with ICT's vertex count: the region table applies and 'regions' selects what is kept."""
    rng = np.random.default_rng(3)
    verts = rng.normal(size=(ICT_NUM_VERTICES, 3))
    tris = []
    for name in (
        "face",
        "head_and_neck",
        "mouth_socket",
        "eye_socket_left",
        "eye_socket_right",
        "gums_and_tongue",
        "teeth",
        "eyeball_left",
        "eyeball_right",
        "lacrimal_fluid_left",
        "lacrimal_fluid_right",
        "eye_blend_left",
        "eye_blend_right",
        "eye_occlusion_left",
        "eye_occlusion_right",
        "eyelashes_left",
        "eyelashes_right",
    ):
        a, b = ICT_REGIONS[name]
        i = np.arange(a, b - 1)
        tris.append(np.stack([i, i + 1, i + 2], 1))
    tris = np.concatenate(tris)
    folder = tmp_path / "FaceXModel"
    folder.mkdir()
    write_obj(folder / "generic_neutral_mesh.obj", verts, tris.tolist())
    (folder / "vertex_indices.json").write_text(json.dumps({"idx_to_landmark_verts": list(range(100, 168))}))
    cache = tmp_path / "cache"
    full = load_ict_facekit(tmp_path, regions=None, cache=cache)
    assert full.num_vertices == ICT_NUM_VERTICES and full.num_faces == len(tris)
    assert set(ICT_REGIONS) <= set(full.region_names)
    m = load_ict_facekit(tmp_path, cache=cache)
    sizes = {n: b - a + 1 for n, (a, b) in ICT_REGIONS.items()}
    assert m.num_vertices == sum(sizes[n] for n in ICT_DEFAULT_REGIONS)
    assert m.num_faces == sum(sizes[n] - 2 for n in ICT_DEFAULT_REGIONS)
    assert m.metadata["regions_kept"] == list(ICT_DEFAULT_REGIONS)
    assert int(m.landmark_mask.sum()) == 68
    with pytest.warns(UserWarning, match="landmarks"):
        teeth = load_ict_facekit(tmp_path, regions="teeth", cache=cache)
    assert teeth.num_vertices == sizes["teeth"] and int(teeth.landmark_mask.sum()) == 0
    assert load_ict_facekit(tmp_path, regions="all", cache=cache).num_vertices == ICT_NUM_VERTICES


# ------------------------------------------------------------------------- the real (shared) data
@pytest.fixture(scope="module")
def ict_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("ict_cache")


@pytest.fixture(scope="module")
def ict_full(ict_cache):
    if not HAVE_ICT:
        pytest.skip(f"ICT-FaceKit data not found at {ICT_ROOT}")
    return load_ict_facekit(ICT_ROOT, regions=None, cache=ict_cache)


@needs_ict
def test_real_ict_sizes(ict_full):
    m = ict_full
    assert (m.num_vertices, m.num_faces) == (26719, 52220)
    assert int(m.landmark_mask.sum()) == 68
    assert (m.num_shape, m.num_expression, m.num_color) == (20, 12, 0)
    assert m.expression_names[:3] == ["browDown_L", "browDown_R", "browInnerUp_L"]
    assert m.metadata["num_identity_files"] == 20 and m.metadata["num_expression_files"] == 12


@needs_ict
def test_real_ict_units_orientation_and_regions(ict_full):
    m = ict_full
    v = m.mean.double()
    head_height = float(v[:, 1].max() - v[int(m.landmarks[8]), 1])  # crown to chin
    assert 200.0 < head_height < 300.0
    n = vertex_normals(v, m.faces)
    nose = int(m.landmarks[30])
    assert float(n[nose, 2]) > 0.9 and float(v[nose, 2]) > float(v[:, 2].quantile(0.99))
    # Most of the skin faces away from the head's centre (a flipped winding would give ~16 %).
    skin = m.region_mask(["face", "head_and_neck"])
    outward = ((n[skin] * (v[skin] - v[skin].mean(0))).sum(-1) > 0).double().mean()
    assert float(outward) > 0.8
    # "left" is the subject's left (+x), y up.
    assert (
        float(v[m.region("eyeball_left"), 0].mean())
        > 20
        > -20
        > float(v[m.region("eyeball_right"), 0].mean())
    )
    # Closed eyeballs: positive signed volume means outward winding.
    eye = m.subset(regions=["eyeball_left"], warn_missing_landmarks=False)
    p = eye.mean.double()[eye.faces] - eye.mean.double().mean(0)
    assert float(torch.linalg.det(p).sum()) > 0


@needs_ict
def test_real_ict_default_subset_matches_reference(ict_full, ict_cache):
    m = load_ict_facekit(ICT_ROOT, cache=ict_cache)
    keep = np.zeros(ICT_NUM_VERTICES, bool)
    for name in ICT_DEFAULT_REGIONS:
        a, b = ICT_REGIONS[name]
        keep[a : b + 1] = True
    faces = ict_full.faces.numpy()
    assert m.num_vertices == int(keep.sum()) == 15156
    assert m.num_faces == int(keep[faces].all(1).sum())
    assert int(m.landmark_mask.sum()) == 68
    src = np.asarray(m.metadata["source_vertices"])
    torch.testing.assert_close(m.mean, ict_full.mean[src])
    assert torch.equal(ict_full.landmarks, torch.from_numpy(src)[m.landmarks])


@needs_ict
def test_real_ict_matches_reference_parser(ict_full):
    folder = ICT_ROOT / "FaceXModel"
    ref_v, ref_f = reference_obj(folder / "generic_neutral_mesh.obj")
    assert np.array_equal(ict_full.faces.numpy(), ref_f)
    np.testing.assert_allclose(ict_full.mean.numpy(), ref_v * 10, atol=1e-4)
    id0, _ = reference_obj(folder / "identity000.obj")
    np.testing.assert_allclose(ict_full.shape_basis[..., 0].numpy(), (id0 - ref_v) * 10, atol=GRID_TOL,
                               rtol=0)
    smile, _ = reference_obj(folder / "mouthSmile_L.obj")
    k = ict_full.expression_names.index("mouthSmile_L")
    np.testing.assert_allclose(ict_full.expression_basis[..., k].numpy(), (smile - ref_v) * 10, atol=GRID_TOL,
                               rtol=0)


@needs_ict
def test_real_ict_load_time(tmp_path, one_thread):
    # CPU time (a loaded machine stretches wall time several-fold): measured 1.4 s cold, 0.07 s warm.
    t0 = time.process_time()
    load_ict_facekit(ICT_ROOT, cache=tmp_path)  # cold: parses and fills the cache
    cold = time.process_time() - t0
    t0 = time.process_time()
    warm_model = load_ict_facekit(ICT_ROOT, cache=tmp_path)
    warm = time.process_time() - t0
    assert cold < 3.0 and warm < 0.5
    assert warm < cold
    assert warm_model.num_shape == 20


@needs_ict
def test_real_ict_partial_copy(tmp_path, caplog):
    src = ICT_ROOT / "FaceXModel"
    dst = tmp_path / "FaceXModel"
    dst.mkdir()
    for name in (
        "generic_neutral_mesh.obj",
        "vertex_indices.json",
        "identity000.obj",
        "identity003.obj",
        "jawOpen.obj",
    ):
        shutil.copy(src / name, dst / name)
    with caplog.at_level(logging.INFO, logger="momoprt_torch.morphable.ict"):
        m = load_ict_facekit(tmp_path, cache=False)
    assert (m.num_shape, m.num_expression) == (2, 1) and m.expression_names == ["jawOpen"]
    assert "2/100 identity files (missing 1-2, 4-99)" in caplog.text and "mouthSmile_L" in caplog.text
    assert m.metadata["missing_identities"][:3] == [1, 2, 4]
    (dst / "generic_neutral_mesh.obj").unlink()
    with pytest.raises(FileNotFoundError, match="generic_neutral_mesh.obj"):
        load_ict_facekit(tmp_path, cache=False)


@needs_ict
def test_real_ict_extreme_coefficients_finite(ict_full):
    m = ict_full
    shape = torch.tensor([[5.0] * m.num_shape, [-5.0] * m.num_shape])
    expr = torch.tensor([[1.0] * m.num_expression, [0.0] * m.num_expression])
    v = m(shape, expr)
    assert torch.isfinite(v).all() and torch.isfinite(m.vertex_normals(v)).all()
    # Still a head: it moved, and its extent stays within human-ish bounds.
    assert float((v - m.mean).norm(dim=-1).max()) > 1.0
    extent = v.amax(1) - v.amin(1)
    assert bool((extent > 100.0).all() and (extent < 600.0).all())
    s = m.sample(torch.Generator().manual_seed(0), batch=3)
    assert float(s["expression"].min()) >= 0.0 and float(s["expression"].max()) <= 1.0
