"""ICT-FaceKit ("ICT Face Model Light") loader: the shipped model or an OBJ folder -> :class:`MorphableModel`
in mm.

``load_ict_facekit()`` with no path reads the copy shipped with the package
(:mod:`~momoprt_torch.morphable.ict_asset`, MIT license of USC ICT in ``data/ict_facekit/LICENSE``).

Layout of a user's folder (``FaceXModel/`` of https://github.com/ICT-VGL/ICT-FaceKit):

- ``generic_neutral_mesh.obj``: 26,719 vertices, 26,384 polygons (25,836 quads + 548 triangles),
  centimetres, ``y`` up, the face looking along ``+z``, polygons counter-clockwise seen from outside.
- ``identityNNN.obj`` (N = 000..099): PCA identity modes; mode ``k`` is ``identityk - neutral`` and is
  already scaled to unit variance, so coefficients are ~N(0, 1).
- ``<name>.obj`` for the 53 expression blendshapes (ARKit names with ``_L``/``_R``): the delta is
  ``expression - neutral`` and weights live in [0, 1].
- ``vertex_indices.json``: landmark vertices (``idx_to_landmark_verts``, the 68 Multi-PIE/iBUG
  points) and vertex sets used by ICT's fitting code (``idx_to_fitting_verts``, ``idx_to_rigid_verts``).

Quads are split ``abcd -> abc, acd`` (winding preserved, so triangles stay counter-clockwise). Positions
are scaled cm -> mm (x10). ICT Light has no albedo model: the albedo is a constant skin colour (sRGB
``(0.8, 0.62, 0.52)`` decoded to linear RGB) with no colour components.
"""

from __future__ import annotations

import json
import logging
import os
import re
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from ..io import srgb_to_linear
from .ict_asset import (
    CM_TO_MM,
    GRID_MM,
    ICT_ASSET,
    ICTGeometry,
    dequantize_deltas,
    read_ict_asset,
    read_ict_source,
)
from .model import NUM_LANDMARKS, MorphableModel
from .obj import default_cache_dir, triangulate_polygons

__all__ = [
    "ICT_DEFAULT_REGIONS",
    "ICT_EXPRESSIONS",
    "ICT_EXPRESSION_REQUIREMENTS",
    "ICT_INCOMPATIBLE_EXPRESSIONS",
    "ICT_NUM_IDENTITIES",
    "ICT_NUM_VERTICES",
    "ICT_REGIONS",
    "ICT_SKIN_ALBEDO_SRGB",
    "find_ict_folder",
    "load_ict_facekit",
]

logger = logging.getLogger(__name__)

ICT_NUM_VERTICES = 26719
ICT_NUM_IDENTITIES = 100
ICT_SKIN_ALBEDO_SRGB = (0.8, 0.62, 0.52)

# Inclusive vertex ranges from the ICT-FaceKit README (geometry, face-area and eyeball tables).
ICT_REGIONS: dict[str, tuple[int, int]] = {
    "face": (0, 9408),
    "head_and_neck": (9409, 11247),
    "mouth_socket": (11248, 13293),
    "eye_socket_left": (13294, 13677),
    "eye_socket_right": (13678, 14061),
    "gums_and_tongue": (14062, 17038),
    "teeth": (17039, 21450),
    "eyeball_left": (21451, 23020),
    "eyeball_right": (23021, 24590),
    "lacrimal_fluid_left": (24591, 24794),
    "lacrimal_fluid_right": (24795, 24998),
    "eye_blend_left": (24999, 25022),
    "eye_blend_right": (25023, 25046),
    "eye_occlusion_left": (25047, 25198),
    "eye_occlusion_right": (25199, 25350),
    "eyelashes_left": (25351, 26034),
    "eyelashes_right": (26035, 26718),
    "narrow_face": (0, 6705),
    "sclera_left": (21451, 22220),
    "iris_left": (22221, 23020),
    "sclera_right": (23021, 23790),
    "iris_right": (23791, 24590),
}

# Opaque, shading-relevant geometry. Eyelash strips, eye-blend/occlusion meshes and lacrimal fluid are
# render-engine tricks (alpha-blended cards) that would cast wrong shadows in a PRT bake; the mouth
# interior (mouth_socket, teeth, gums_and_tongue) is only visible with an open mouth: add it then.
ICT_DEFAULT_REGIONS = (
    "face",
    "head_and_neck",
    "eye_socket_left",
    "eye_socket_right",
    "eyeball_left",
    "eyeball_right",
)

# The 53 expression blendshapes, in the order of vertex_indices.json["expressions"].
ICT_EXPRESSIONS = (
    "browDown_L",
    "browDown_R",
    "browInnerUp_L",
    "browInnerUp_R",
    "browOuterUp_L",
    "browOuterUp_R",
    "cheekPuff_L",
    "cheekPuff_R",
    "cheekSquint_L",
    "cheekSquint_R",
    "eyeBlink_L",
    "eyeBlink_R",
    "eyeLookDown_L",
    "eyeLookDown_R",
    "eyeLookIn_L",
    "eyeLookIn_R",
    "eyeLookOut_L",
    "eyeLookOut_R",
    "eyeLookUp_L",
    "eyeLookUp_R",
    "eyeSquint_L",
    "eyeSquint_R",
    "eyeWide_L",
    "eyeWide_R",
    "jawForward",
    "jawLeft",
    "jawOpen",
    "jawRight",
    "mouthClose",
    "mouthDimple_L",
    "mouthDimple_R",
    "mouthFrown_L",
    "mouthFrown_R",
    "mouthFunnel",
    "mouthLeft",
    "mouthLowerDown_L",
    "mouthLowerDown_R",
    "mouthPress_L",
    "mouthPress_R",
    "mouthPucker",
    "mouthRight",
    "mouthRollLower",
    "mouthRollUpper",
    "mouthShrugLower",
    "mouthShrugUpper",
    "mouthSmile_L",
    "mouthSmile_R",
    "mouthStretch_L",
    "mouthStretch_R",
    "mouthUpperUp_L",
    "mouthUpperUp_R",
    "noseSneer_L",
    "noseSneer_R",
)

# Blendshapes a face cannot show together (opposite movements of the same muscles or of the same eye),
# for samplers of plausible faces (:func:`momoprt_torch.morphable.faces_as_they_occur`); ICT's own
# ``vertex_indices.json["incompatibilities"]`` (empty in the release) is added to these when loading.
ICT_INCOMPATIBLE_EXPRESSIONS: tuple[tuple[str, str], ...] = (
    *((f"eyeBlink_{s}", f"eyeWide_{s}") for s in "LR"),
    *((f"eyeSquint_{s}", f"eyeWide_{s}") for s in "LR"),
    *((f"eyeLookIn_{s}", f"eyeLookOut_{s}") for s in "LR"),
    *((f"eyeLookUp_{s}", f"eyeLookDown_{s}") for s in "LR"),
    *((f"browDown_{s}", f"browInnerUp_{s}") for s in "LR"),
    *((f"browDown_{s}", f"browOuterUp_{s}") for s in "LR"),
    *((f"mouthSmile_{s}", f"mouthFrown_{s}") for s in "LR"),
    ("jawLeft", "jawRight"),
    ("mouthLeft", "mouthRight"),
    ("mouthPucker", "mouthStretch_L"),
    ("mouthPucker", "mouthStretch_R"),
    ("mouthRollLower", "mouthShrugLower"),
    ("mouthRollUpper", "mouthShrugUpper"),
)
# ARKit's mouthClose closes the lips of an open jaw; alone it pushes the lips into each other.
ICT_EXPRESSION_REQUIREMENTS: dict[str, str] = {"mouthClose": "jawOpen"}

# Alternative jawline landmarks from the README (indices into the full mesh): substitutes for Multi-PIE
# points 0-7 (right) and 9-16 (left) that lie on the jaw rather than on the cheek silhouette.
ICT_JAWLINE = {
    "right": [1278, 1272, 12, 1834, 243, 781, 2199, 1447],
    "left": [3661, 4390, 3022, 2484, 4036, 2253, 3490, 3496],
}

_IDENTITY_FILE = re.compile(r"^identity(\d+)\.obj$")


def find_ict_folder(path: str | os.PathLike) -> Path:
    """The folder holding ``generic_neutral_mesh.obj``: ``path`` itself or ``path/FaceXModel``.

    Raises:
        FileNotFoundError: neither holds the neutral mesh.
    """
    path = Path(path).expanduser()
    for folder in (path, path / "FaceXModel"):
        if (folder / "generic_neutral_mesh.obj").is_file():
            return folder
    if not path.exists():
        raise FileNotFoundError(
            f"ICT-FaceKit folder not found: {path} (resolved from {Path.cwd()}); pass its folder as "
            "model.path=... "
            "or set MOMOPRT_ICT_PATH (it holds FaceXModel/ or generic_neutral_mesh.obj), or leave the "
            "path out to "
            "load the model shipped with the package"
        )
    raise FileNotFoundError(
        f"{path}: no generic_neutral_mesh.obj here or in {path / 'FaceXModel'}; expected the FaceXModel "
        "folder of ICT-FaceKit (https://github.com/ICT-VGL/ICT-FaceKit) or the folder that contains it"
    )


def _ranges(indices: Sequence[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``"0-2, 5"`` for short log messages."""
    out, idx = [], sorted(indices)
    i = 0
    while i < len(idx):
        j = i
        while j + 1 < len(idx) and idx[j + 1] == idx[j] + 1:
            j += 1
        out.append(str(idx[i]) if i == j else f"{idx[i]}-{idx[j]}")
        i = j + 1
    return ", ".join(out)


def _is_count(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _select_identities(found: Sequence[int], identities) -> list[int]:
    if identities is None or identities == "all":
        return sorted(found)
    if _is_count(identities):
        if identities < 0:
            raise ValueError(f"identities: expected a count >= 0, got {identities}")
        wanted = list(range(int(identities)))
    else:
        wanted = [int(i) for i in identities]
    missing = [i for i in wanted if i not in set(found)]
    if missing:
        raise FileNotFoundError(
            f"identities: identity modes {_ranges(missing)} (identityNNN.obj) are not in the source; "
            f"found {len(found)} ({_ranges(list(found)) or 'none'})"
        )
    return wanted


def _select_expressions(found: Sequence[str], expressions) -> list[str]:
    """``found`` is in canonical order (ICT's blendshapes, then extras by name)."""
    if expressions is None or expressions == "all":
        return list(found)
    if _is_count(expressions):
        if expressions < 0:
            raise ValueError(f"expressions: expected a count >= 0, got {expressions}")
        return list(found)[: int(expressions)]
    if isinstance(expressions, str):
        expressions = [expressions]
    wanted = list(expressions)
    missing = [n for n in wanted if n not in set(found)]
    if missing:
        raise FileNotFoundError(
            f"expressions: {missing} not found (as <name>.obj) in the source; found {sorted(found)}"
        )
    return wanted


def _resolve_regions(regions) -> list[str] | None:
    if regions is None or (isinstance(regions, str) and regions == "all"):
        return None
    if isinstance(regions, str):
        regions = ICT_DEFAULT_REGIONS if regions == "default" else [regions]
    regions = list(regions)
    if not regions:
        raise ValueError("regions: expected region names, 'default' or 'all' (None); got an empty list")
    return regions


def _folder_contents(folder: Path, known: Sequence[str]) -> tuple[list[int], list[str]]:
    """Identity mode numbers and expression names (canonical order) of an OBJ folder, from file names."""
    ids = sorted(int(m.group(1)) for p in folder.iterdir() if (m := _IDENTITY_FILE.match(p.name)))
    others = {p.stem for p in folder.glob("*.obj")} - {"generic_neutral_mesh"}
    others = {n for n in others if not _IDENTITY_FILE.match(n + ".obj")}
    return ids, [n for n in known if n in others] + sorted(others - set(known))


def _triangles(polygons: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """``(P, 4)`` corners of triangles and quads (``sizes`` 3 or 4) -> ``(F, 3)`` int64 (``abcd -> abc, acd``,
    the winding kept); also for texture corners, with the sizes of the vertex polygons."""
    corners = polygons[np.arange(4)[None, :] < sizes[:, None]]
    return triangulate_polygons(corners, sizes)[0]


def _geometry(path, identities, expressions, cache_dir) -> tuple[ICTGeometry, list[int], list[str], dict]:
    """The geometry to build from (only the selected modes), the selection, and where it came from."""
    if path is None or Path(path).suffix == ".npz":
        geom = read_ict_asset(ICT_ASSET if path is None else path)
        source = {"source": "embedded" if path is None else str(path), "asset": str(path or ICT_ASSET)}
    else:
        root = Path(path).expanduser()
        if any((f / "ict_facekit_vertices.npz").is_file() for f in (root, root / "FaceXModel")):
            geom = read_ict_source(root)
            source = {"source": str(root)}
        else:
            folder = find_ict_folder(root)
            index = folder / "vertex_indices.json"
            info = json.loads(index.read_text()) if index.is_file() else {}
            if not info:
                warnings.warn(f"{index} not found: no landmarks, ICT's default expression list", stacklevel=3)
            known = list(info.get("expressions", ICT_EXPRESSIONS))
            found_ids, found_expr = _folder_contents(folder, known)
            id_list = _select_identities(found_ids, identities)
            expr_list = _select_expressions(found_expr, expressions)
            missing = {"missing_identities": [i for i in range(ICT_NUM_IDENTITIES) if i not in found_ids],
                       "missing_expressions": [n for n in known if n not in found_expr]}
            if missing["missing_identities"] or missing["missing_expressions"]:
                logger.info(
                    "ICT-FaceKit at %s: %d/%d identity files (missing %s), %d/%d expression files "
                    "(missing %s)",
                    folder, len(found_ids), ICT_NUM_IDENTITIES,
                    _ranges(missing["missing_identities"]) or "none",
                    len(known) - len(missing["missing_expressions"]), len(known),
                    ", ".join(missing["missing_expressions"]) or "none")
            geom = read_ict_source(folder, identities=id_list, expressions=expr_list, cache_dir=cache_dir)
            return geom, list(range(len(id_list))), list(range(len(expr_list))), {
                "source": str(folder), "identity_indices": id_list, **missing,
                "num_identity_files": len(found_ids), "num_expression_files": len(found_expr)}
    found_ids = [int(n.removeprefix("identity")) for n in geom.identity_names]
    id_list = _select_identities(found_ids, identities)
    expr_list = _select_expressions(list(geom.expression_names), expressions)
    source.update(identity_indices=id_list, missing_identities=[], missing_expressions=[],
                  num_identity_files=len(found_ids), num_expression_files=len(geom.expression_names))
    names = list(geom.expression_names)
    return geom, [found_ids.index(i) for i in id_list], [names.index(n) for n in expr_list], source


def _ict_landmarks(info: dict, nv: int) -> torch.Tensor:
    """The iBUG-68 vertex indices of ``vertex_indices.json`` (all -1 when it has none)."""
    lm = info.get("idx_to_landmark_verts")
    if lm is None:
        return torch.full((NUM_LANDMARKS,), -1, dtype=torch.int64)
    lm = torch.as_tensor(lm, dtype=torch.int64)
    if lm.shape != (NUM_LANDMARKS,) or int(lm.max()) >= nv or int(lm.min()) < 0:
        raise ValueError(
            f"vertex_indices.json: idx_to_landmark_verts: expected {NUM_LANDMARKS} vertex indices "
            f"in [0, {nv})"
        )
    return lm


def _ict_regions(info: dict, nv: int) -> dict[str, torch.Tensor]:
    """Vertex masks: ICT's region table (for its own vertex count) and the ``fitting`` / ``rigid`` sets of
    ``vertex_indices.json``."""
    masks: dict[str, torch.Tensor] = {}
    if nv == ICT_NUM_VERTICES:
        for name, (a, b) in ICT_REGIONS.items():
            m = torch.zeros(nv, dtype=torch.bool)
            m[a : b + 1] = True
            masks[name] = m
    for name, key in (("fitting", "idx_to_fitting_verts"), ("rigid", "idx_to_rigid_verts")):
        if key in info:
            idx = torch.as_tensor(info[key], dtype=torch.int64)
            if idx.numel() and (int(idx.max()) >= nv or int(idx.min()) < 0):
                raise ValueError(f"vertex_indices.json: {key}: vertex indices outside [0, {nv})")
            m = torch.zeros(nv, dtype=torch.bool)
            m[idx] = True
            masks[name] = m
    return masks


def load_ict_facekit(
    path: str | os.PathLike | None = None,
    regions: str | Sequence[str] | None = "default",
    identities: int | Sequence[int] | str | None = None,
    expressions: int | Sequence[str] | str | None = None,
    cache: bool | str | os.PathLike = True,
    albedo_srgb: Sequence[float] = ICT_SKIN_ALBEDO_SRGB,
) -> MorphableModel:
    """Load ICT-FaceKit's light face model as a :class:`MorphableModel` in millimetres (float32).

    With no ``path`` the model shipped with the package is loaded (all 100 identity modes, all 57
    expression OBJs, UVs; ~0.3 s, no OBJ parsing). A ``path`` loads a user's copy: an upstream
    ``FaceXModel/`` folder (or the folder holding it) or the compact ``ict_facekit_vertices.npz``
    re-encoding. Mode deltas from every source go through the same 1/256 mm grid
    (:func:`~momoprt_torch.morphable.ict_asset.quantize_deltas`), so the same content gives the same model
    and model hash. An OBJ folder may hold only some modes: absent ones are listed in an INFO log message
    and in ``metadata`` (``missing_identities``, ``missing_expressions``).

    Args:
        path: ``None`` for the shipped model, a folder (see above), or a file written by
            :func:`~momoprt_torch.morphable.ict_asset.write_ict_asset`.
        regions: regions to keep (see :data:`ICT_REGIONS`): ``"default"`` (:data:`ICT_DEFAULT_REGIONS`,
            the opaque skin and eyes), a list of names, or ``None``/``"all"`` for the whole mesh
            (26,719 vertices, 52,220 triangles). Every region stays available as a mask in the result.
        identities: ``None``/``"all"`` for every identity mode of the source, a count ``n`` for modes
            ``0..n-1``, or a list of mode numbers. Requested but absent modes raise.
        expressions: ``None``/``"all"`` for every expression of the source (ICT's 53 blendshapes in its
            order, then other expression OBJs by name), a count for the first ``n`` of those, or a list
            of names.
        cache: OBJ folders only: ``True`` caches parsed OBJ arrays under ``$MOMOPRT_CACHE`` (default
            ``~/.cache/momoprt_torch``), a path caches there, ``False`` parses every time.
        albedo_srgb: the constant sRGB skin colour; it is decoded to linear RGB.

    Returns:
        The model: ``shape_basis`` ``(V, 3, Ks)`` from the identity modes, ``expression_basis``
        ``(V, 3, Ke)`` from the blendshapes (``expression_range = (0, 1)``), 68 landmarks, UVs, region
        masks for every name in :data:`ICT_REGIONS` plus ``fitting`` and ``rigid`` (from
        ``vertex_indices.json``).

    Raises:
        FileNotFoundError: no neutral mesh, or requested identity/expression files are missing.
        ValueError: an OBJ has a different vertex count than the neutral mesh; unknown region names.
        ICTAssetError: the shipped file is missing, corrupt or of another version (the message gives
            the rebuild command).

    Example:
        >>> model = load_ict_facekit(identities=10)
        >>> model(model.sample(batch=1)["shape"]).shape
        torch.Size([1, 15156, 3])
    """
    if cache is True:
        cache_dir = default_cache_dir()
    elif cache is False or cache is None:
        cache_dir = None
    else:
        cache_dir = Path(cache).expanduser()
    keep = _resolve_regions(regions)
    if keep is not None:
        unknown = [r for r in keep if r not in ICT_REGIONS and r not in ("fitting", "rigid")]
        if unknown:
            raise ValueError(
                f"regions: unknown ICT-FaceKit regions {unknown}; expected names from {list(ICT_REGIONS)}"
            )
    albedo = srgb_to_linear(torch.tensor(albedo_srgb, dtype=torch.float64)).to(torch.float32)
    if albedo.shape != (3,):
        raise ValueError(f"albedo_srgb: expected 3 values (r, g, b), got {tuple(albedo.shape)}")

    geom, id_idx, expr_idx, source = _geometry(path, identities, expressions, cache_dir)
    info = geom.vertex_indices
    nv = geom.num_vertices
    landmarks = _ict_landmarks(info, nv)
    region_masks = _ict_regions(info, nv)
    if nv != ICT_NUM_VERTICES:
        warnings.warn(
            f"{source['source']}: {nv} vertices, not ICT-FaceKit's {ICT_NUM_VERTICES}; the region "
            "table does not "
            "apply and only the 'fitting'/'rigid' sets of vertex_indices.json are available as regions",
            stacklevel=2,
        )
        if keep is not None and regions == "default":
            keep = None
    if keep is not None:
        absent = [r for r in keep if r not in region_masks]
        if absent:
            raise ValueError(
                f"regions: {absent} not available for this mesh; available: {list(region_masks)}"
            )

    metadata = {
        "format": "ict-facekit",
        **source,
        "units": "mm",
        "source_units": "cm",
        "scale_to_mm": CM_TO_MM,
        "delta_grid_mm": GRID_MM,
        "albedo": f"constant: sRGB {tuple(float(c) for c in albedo_srgb)} decoded to linear "
        "(ICT Light has no albedo model)",
        "triangulation": "quads abcd -> abc, acd (source winding kept: counter-clockwise from outside)",
        "jawline_landmarks": {k: list(v) for k, v in ICT_JAWLINE.items()} if nv == ICT_NUM_VERTICES else {},
        "rigid_landmark_idx": list(info.get("idx_to_rigid_landmark_idx", [])),
        "expression_incompatibilities": [list(p) for p in ICT_INCOMPATIBLE_EXPRESSIONS]
        + [list(p) for p in info.get("incompatibilities", []) if len(p) == 2],
        "expression_requirements": dict(ICT_EXPRESSION_REQUIREMENTS),
    }
    expression_names = [geom.expression_names[i] for i in expr_idx]
    sizes = 4 - (geom.polygons[:, 3] < 0).astype(np.int64)
    model = MorphableModel(
        mean=torch.from_numpy((geom.neutral.astype(np.float64) * CM_TO_MM).astype(np.float32)),
        shape_basis=torch.from_numpy(dequantize_deltas(geom.identity[id_idx])),
        expression_basis=torch.from_numpy(dequantize_deltas(geom.expression[expr_idx])),
        faces=torch.from_numpy(_triangles(geom.polygons, sizes)),
        albedo_mean=albedo.expand(nv, 3).clone(),
        albedo_basis=torch.zeros(nv, 3, 0),
        landmarks=landmarks,
        regions=region_masks,
        name="ict-facekit",
        expression_names=expression_names,
        expression_range=(0.0, 1.0),
        uv=torch.from_numpy(geom.uv),
        face_uv=torch.from_numpy(_triangles(geom.polygon_uv, sizes)) if geom.uv.size else None,
        metadata=metadata,
    )
    if keep is not None:
        model = model.subset(regions=keep)
        model.metadata["regions_kept"] = keep
    else:
        model.metadata["regions_kept"] = "all"
    return model
