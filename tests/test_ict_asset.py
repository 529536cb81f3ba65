"""The ICT-FaceKit model shipped with the package: contents, speed, fidelity to the source, rebuild,
damage."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from momoprt_torch import load_model
from momoprt_torch.morphable.ict import (
    ICT_DEFAULT_REGIONS,
    ICT_EXPRESSIONS,
    ICT_NUM_VERTICES,
    load_ict_facekit,
)
from momoprt_torch.morphable.ict_asset import (
    GRID_MM,
    ICT_ASSET,
    ICTAssetError,
    build_ict_asset,
    main,
    read_ict_asset,
    read_ict_source,
    write_ict_asset,
)

SHARED = Path(os.environ.get("MOMOPRT_SHARED_DATA", Path(__file__).resolve().parents[2] / "shared/data"))
FULL = SHARED / "ict-facekit-full"
SUBSET = SHARED / "ict-facekit"
needs_full = pytest.mark.skipif(not (FULL / "ict_facekit_vertices.npz").is_file(),
                                reason=f"ICT-FaceKit source (ict-facekit-full) not found at {FULL}")
needs_subset = pytest.mark.skipif(not (SUBSET / "FaceXModel" / "generic_neutral_mesh.obj").is_file(),
                                  reason=f"ICT-FaceKit OBJ subset not found at {SUBSET}")
# A blendshape of every kind: jaw, mouth, eyes, brows, cheeks.
SUBSET_EXPRESSIONS = ["browDown_L", "browDown_R", "browInnerUp_L", "browInnerUp_R", "cheekPuff_L",
                      "cheekPuff_R",
                      "eyeBlink_L", "eyeBlink_R", "jawOpen", "mouthFunnel", "mouthSmile_L", "mouthSmile_R"]


def test_shipped_file_is_small_and_licensed():
    assert ICT_ASSET.is_file(), f"{ICT_ASSET} missing from the package"
    size_mb = ICT_ASSET.stat().st_size / 2**20
    assert size_mb <= 16.0, f"the embedded model must stay <= 16 MB in git, is {size_mb:.1f} MB"
    licence = (ICT_ASSET.parent / "LICENSE").read_text()
    assert "MIT License" in licence and "USC Institute for Creative Technologies" in licence


def test_load_without_path_is_the_whole_model():
    m = load_model("ict")
    assert (m.num_shape, m.num_expression, m.num_color) == (100, 57, 0)
    assert m.expression_names[:53] == list(ICT_EXPRESSIONS)
    assert sorted(m.expression_names[53:]) == ["PupilDilate_L", "PupilDilate_R", "cheekRaiser_L",
                                               "cheekRaiser_R"]
    assert (m.num_vertices, m.num_faces) == (15156, 30168)  # the default regions
    assert int(m.landmark_mask.sum()) == 68 and m.metadata["source"] == "embedded"
    assert m.uv.shape == (28911, 2) and m.face_uv.shape == (m.num_faces, 3) and int(m.face_uv.min()) >= 0
    # UDIM layout: skin in the first two tiles, the mouth interior and eye parts in tiles to their right.
    assert float(m.uv.min()) >= 0.0 and float(m.uv[:, 1].max()) <= 1.0 and float(m.uv[:, 0].max()) < 8.0
    face_uv = m.uv[m.face_uv[m.region("narrow_face")[m.faces].all(1)]]
    assert float(face_uv.max()) <= 1.0
    assert load_model().model_hash() == m.model_hash()  # ICT is load_model's default


def test_options_select_identities_expressions_and_regions():
    m = load_model("ict", identities=10, expressions=["jawOpen", "eyeBlink_L"], regions=["face"])
    assert (m.num_shape, m.num_expression, m.num_vertices) == (10, 2, 9409)
    assert m.expression_names == ["jawOpen", "eyeBlink_L"]
    full = load_model("ict", regions="all")
    assert full.num_vertices == ICT_NUM_VERTICES and full.num_faces == 52220
    # A selection is the same numbers as the whole model's columns.
    k = full.expression_names.index("eyeBlink_L")
    src = torch.tensor(m.metadata["source_vertices"])
    torch.testing.assert_close(m.expression_basis[..., 1], full.expression_basis[src, :, k], rtol=0, atol=0)
    torch.testing.assert_close(m.shape_basis, full.shape_basis[src, :, :10], rtol=0, atol=0)
    assert load_model("ict", identities=[3, 1]).metadata["identity_indices"] == [3, 1]
    with pytest.raises(FileNotFoundError, match="identity modes 100-119"):
        load_model("ict", identities=120)
    with pytest.raises(FileNotFoundError, match="mouthWhistle"):
        load_model("ict", expressions=["mouthWhistle"])
    with pytest.raises(ValueError, match="regions: expected region names"):
        load_model("ict", regions=[])


def test_load_is_fast(one_thread):
    from momoprt_torch.morphable import ict_asset

    ict_asset._read_asset_cached.cache_clear()
    t0 = time.process_time()
    load_model("ict")  # cold: decompress, verify, build
    cold = time.process_time() - t0
    t0 = time.process_time()
    load_model("ict")
    warm = time.process_time() - t0
    # Goal 0.5 s; measured ~0.30 s cold / ~0.12 s warm (CPU time, 1 thread, this 2-core VM).
    assert cold < 0.5 and warm < 0.3, (cold, warm)


@needs_full
def test_matches_the_source_within_the_grid():
    """Reconstruction error against the float source: at most half a grid step (1/512 mm <= 0.01 mm goal)."""
    m = load_model("ict", regions="all")
    with np.load(FULL / "ict_facekit_vertices.npz") as z:
        neutral = z["neutral"].astype(np.float64)
        ids = (z["identity"].astype(np.float64) - neutral) * 10.0
        names = [str(n) for n in z["expression_names"]]
        exprs = (z["expression"].astype(np.float64) - neutral) * 10.0
        faces = z["faces"]
    assert np.array_equal(m.mean.numpy(), (neutral * 10).astype(np.float32))
    err_id = np.abs(m.shape_basis.double().numpy().transpose(2, 0, 1) - ids).max()
    order = [names.index(n) for n in m.expression_names]
    err_ex = np.abs(m.expression_basis.double().numpy().transpose(2, 0, 1) - exprs[order]).max()
    assert max(err_id, err_ex) <= GRID_MM / 2 + 1e-5 <= 0.01, (err_id, err_ex)
    assert m.num_faces == int((faces >= 0).sum() - 2 * len(faces))  # quads -> 2, triangles -> 1


@needs_full
def test_rebuild_is_bit_for_bit(tmp_path):
    out = tmp_path / "ict_facekit.npz"
    main(["--source", str(FULL), "--out", str(out)])
    assert out.read_bytes() == ICT_ASSET.read_bytes(), "rebuilding from the source changed the shipped file"


@needs_subset
def test_same_content_same_hash_from_a_folder():
    """An upstream OBJ folder and the shipped file give the same model for the same modes."""
    folder = load_model("ict", path=SUBSET, cache=False)
    assert folder.expression_names == SUBSET_EXPRESSIONS and folder.num_shape == 20
    embedded = load_model("ict", identities=20, expressions=SUBSET_EXPRESSIONS)
    assert folder.model_hash() == embedded.model_hash()
    for name in ("mean", "shape_basis", "expression_basis", "faces", "uv", "face_uv", "landmarks"):
        assert torch.equal(getattr(folder, name), getattr(embedded, name)), name


@needs_subset
def test_asset_built_from_an_obj_folder_round_trips(tmp_path):
    out = tmp_path / "subset.npz"
    build_ict_asset(SUBSET, out)
    again = load_ict_facekit(out)
    folder = load_ict_facekit(SUBSET, cache=False)
    assert again.model_hash() == folder.model_hash() and again.expression_names == folder.expression_names
    assert torch.equal(again.face_uv, folder.face_uv)


def test_region_table_and_defaults_are_consistent():
    m = load_model("ict", regions="all")
    default = m.region_mask(ICT_DEFAULT_REGIONS)
    assert int(default.sum()) == 15156
    assert m.region_names[:2] == ["face", "head_and_neck"]


# ----------------------------------------------------------------------------------------- damage
def _copy(tmp_path) -> Path:
    dst = tmp_path / "ict_facekit.npz"
    shutil.copy(ICT_ASSET, dst)
    return dst


def test_truncated_file_names_file_and_rebuild_command(tmp_path):
    f = _copy(tmp_path)
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    with pytest.raises(ICTAssetError,
                       match=r"ict_facekit\.npz.*python -m momoprt_torch\.morphable\.ict_asset"):
        load_ict_facekit(f)


def test_flipped_bit_is_caught(tmp_path):
    f = _copy(tmp_path)
    data = bytearray(f.read_bytes())
    data[len(data) // 3] ^= 0x10  # inside the compressed identity planes
    f.write_bytes(bytes(data))
    with pytest.raises(ICTAssetError, match="ict_facekit.npz"):
        load_ict_facekit(f)


def _rewrite(src: Path, dst: Path, change) -> None:
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            zout.writestr(info, change(info.filename, zin.read(info.filename)))


def test_other_version_and_modified_content_are_refused(tmp_path):
    def other_format(name, data):
        if name != "meta.npy":
            return data
        old, new = ('"format": 1', '"format": 9')  # numpy stores str as UTF-32
        return data.replace(old.encode("utf-32-le"), new.encode("utf-32-le"))

    _rewrite(ICT_ASSET, tmp_path / "v9.npz", other_format)
    with pytest.raises(ICTAssetError, match="format 9.*reads format 1.*Rebuild"):
        load_ict_facekit(tmp_path / "v9.npz")

    geom = read_ict_asset()
    write_ict_asset(geom, tmp_path / "ok.npz")
    meta_changed = tmp_path / "changed.npz"

    def swap_neutral(name, data):
        if name != "neutral.npy":
            return data
        return data[:-4] + bytes(4)  # last vertex coordinate zeroed: a valid zip, other content

    _rewrite(tmp_path / "ok.npz", meta_changed, swap_neutral)
    with pytest.raises(ICTAssetError, match="checksum"):
        load_ict_facekit(meta_changed)
    with pytest.raises(ICTAssetError, match="file not found"):
        load_ict_facekit(tmp_path / "absent.npz")


def test_write_is_deterministic(tmp_path):
    geom = read_ict_asset()
    small = type(geom)(**{**geom.__dict__, "identity": geom.identity[:3],
                          "identity_names": geom.identity_names[:3],
                          "expression": geom.expression[:2], "expression_names": geom.expression_names[:2]})
    a = write_ict_asset(small, tmp_path / "a.npz")
    time.sleep(1.1)  # a zip timestamp would change here
    b = write_ict_asset(small, tmp_path / "b.npz")
    assert a == b == hashlib.sha256((tmp_path / "a.npz").read_bytes()).hexdigest()
    m = load_ict_facekit(tmp_path / "a.npz")
    assert (m.num_shape, m.num_expression) == (3, 2)
    assert json.loads(np.load(tmp_path / "a.npz")["meta"].item())["grid_mm"] == GRID_MM


def test_source_folder_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="ict_facekit_vertices.npz or generic_neutral_mesh.obj"):
        read_ict_source(tmp_path)
