"""LLP26 real-anatomy knees: the 26 CT-derived lower limbs of the LLP26 shape model.

Source and license. The bone shapes come from the LLP26 shape model of the PyPI
package ``musculoskeletal-models==0.2.4`` (Auckland Bioengineering Institute,
https://github.com/musculoskeletal/models), licensed under the **Mozilla Public
License 2.0**; see ``LICENSES/LLP26-MPL-2.0.txt``. kneereg does not redistribute
the model: it reads the installed package (``pip install kneereg[llp26]`` or
``pip install musculoskeletal-models==0.2.4``) at run time. The package is an
optional extra, never a runtime dependency; without it this module imports but
``make_llp26_knee`` raises an ``ImportError`` saying what to install.

What the package holds (formats decoded here, no gias3 needed):

* ``shape_models/LLP26_rigid.pc``: a pickled dict of numpy arrays (read with a
  restricted unpickler that only admits numpy's array reconstruction):
  ``mean`` (9675,), ``modes`` (9675, 26) orthonormal, ``weights`` (26,) variances,
  ``projectedWeights`` (26 modes, 26 subjects). Subject ``s`` is exactly
  ``mean + modes @ projectedWeights[:, s]`` (26 modes for 26 subjects: the PCA
  keeps everything). The vector is blocked -- all x, then all y, then all z --
  over 3225 mesh nodes: pelvis (1946), femur (634), patella (74), tibia+fibula
  (571), in that order (checked against the atlas ``*_mean_rigid_LLP26.geof``
  files to 1e-13 mm). Coordinates are mm, left leg (the package's "right"
  model is a mirror). Each bone was rigidly aligned on its own before the PCA
  (every subject's bone centroid agrees to < 1 mm, its principal axis to
  < 0.5 deg), so the stored bones are not in the subjects' joint positions -- the
  tibia overlaps the femur by ~4 cm and the patella touches it. The shapes are
  the subjects' own; the joint is rebuilt here (``_articulate``: tibia on the
  femoral condyles with a cartilage gap and the subject's own coronal alignment,
  flexion from ``seed``, patella seated in the trochlear groove).
* ``atlas_meshes/*.mesh`` + ``*.ens`` (JSON): fieldwork element topology. Element
  ``e`` has basis ``ens['basis'][type]``; ``connectivity["e_p"]`` lists the other
  element points coincident with point ``p`` of element ``e``. Global node numbers
  follow fieldwork's mapper: walk the element points in sorted ``(e, p)`` order and
  give the next number to each one not yet numbered, together with all points
  connected to it; ``ens['custom_map']`` (when present) then renumbers
  ``global -> parameter index``.
* Element bases (all interpolating Lagrange with equispaced nodes, evaluated here):
  ``quad_Lm_Ln`` -- tensor product of 1D Lagrange of orders m (xi0, fastest) and n
  (xi1); ``simplex_Ln_Ln`` -- triangle Lagrange of order n with nodes at
  ``(i/n, j/n)``, ``i + j <= n``, ``j`` outer and ``i`` inner, barycentric
  ``(1 - xi0 - xi1, xi0, xi1)``. The femur uses quartic elements, the patella and
  tibia+fibula cubic ones. The tibia+fibula mesh is two closed surfaces: elements
  0-45 tibia, 46-87 fibula. Each bone triangulates to a closed, consistently
  oriented 2-manifold (every edge shared by exactly two triangles, opposite
  directions) -- the check that the numbering and bases above are right.

Pipeline per subject: rebuild the nodes from the PCA weights -> sample every
element on a uniform xi lattice and weld coincident points -> anatomical frame
(below) -> articulate tibia+fibula and patella against the femur -> voxel grid
-> inside test by ray parity along axis 2 (every column's crossings with the
triangles; exact for voxel centres) -> signed distance near
the surface from the nearest dense surface vertex (projected on its normal), the
Euclidean distance transform further in -> cortical shell, trabecular interior
with texture and fatty marrow in the shafts with :mod:`kneereg.phantom.tissue`,
as the procedural phantoms -> optional soft tissue (skin, fat, muscle with septa,
popliteal and infrapatellar fat pads, patellar and quadriceps tendons) around
the bones.

Frames (DESIGN.md, as :mod:`kneereg.phantom.knee`). Axis 2 = the femoral shaft
axis (a line through the centroids of cross-sections 60-200 mm above the distal
femur), superior +; axis 0 = the posterior condylar axis (the line tangent to
both posterior condyles) made orthogonal to it; axis 1 = axis 2 x axis 0,
anterior + (the patella's side). Axis 0 = axis 1 x
axis 2 points to the patient's right. z = 0 at the femur's most distal point
(the joint line); the volume keeps ``params.femur_extent`` mm of femur above and
``params.tibia_extent`` mm of tibia below, and is centred on 0. The LLP26 knees
are left knees (lateral toward -axis 0); ``side='right'`` mirrors along axis 0
exactly as ``make_knee`` does. Flexion is ``params.flexion`` (drawn from
``seed``, 0-30 deg, about axis 0 through the epicondyles' midpoint); varus/valgus is the
subject's own femorotibial shaft angle that results from seating the tibial
plateau evenly on both condyles (measured, stored in ``params.varus_valgus`` and
``info``; anatomical axes, so a normal knee reads several degrees of valgus).

Per-knee variation beyond the shape: ``seed`` draws the tissue parameters
(cortical thickness, bone density and HU, marrow, fat thickness, muscle bulk and
HU, volume extents), the flexion, the tibiofemoral joint gap and the patellar
height (``patella_alta``) from :class:`~kneereg.phantom.params.KneeParams`
ranges, and the texture/noise. The other procedural shape fields of ``params``
are unused here.

Split by subject (fixed; never changes between versions): ``LLP26_HELD_OUT``
subjects are for evaluation only, ``LLP26_TRAIN`` for training.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from . import shapes as S
from . import tissue
from .grid import Grid, Rigid
from .knee import FIBULA_GAP_MM, PATELLA_FLEXION_SHARE, Knee, _as_spacing
from .params import KneeParams

Array = np.ndarray

LLP26_PACKAGE = "musculoskeletal-models==0.2.4"
LLP26_LICENSE = "MPL-2.0"
N_SUBJECTS = 26
# Fixed subject split (chosen once, spread over the subject numbering).
LLP26_HELD_OUT: tuple[int, ...] = (4, 9, 14, 19, 22, 25)
LLP26_TRAIN: tuple[int, ...] = tuple(s for s in range(N_SUBJECTS) if s not in LLP26_HELD_OUT)

_PC_PATH = "shape_models/LLP26_rigid.pc"
# (name, mesh, ens) in the order of the PCA vector.
_MESHES = (
    ("pelvis", "atlas_meshes/pelvis_combined_cubic_flat.mesh", "atlas_meshes/pelvis_combined_cubic_flat.ens"),
    ("femur", "atlas_meshes/femur_left_quartic_flat.mesh", "atlas_meshes/femur_left_quartic_flat.ens"),
    ("patella", "atlas_meshes/patella_11_left.mesh", "atlas_meshes/patella_11_left.ens"),
    ("tibiafibula", "atlas_meshes/tibia_fibula_left_cubic_flat.mesh", "atlas_meshes/tibia_fibula_left_cubic_flat.ens"),
)
_TIBIA_ELEMENTS = range(0, 46)
_FIBULA_ELEMENTS = range(46, 88)
# (bone, mesh, elements of that mesh) -- the tibia+fibula mesh holds two bones
BONE_MESHES: tuple[tuple[str, str, range | None], ...] = (
    ("femur", "femur", None),
    ("patella", "patella", None),
    ("tibia", "tibiafibula", _TIBIA_ELEMENTS),
    ("fibula", "tibiafibula", _FIBULA_ELEMENTS),
)
_LABEL = {"femur": 1, "tibia": 2, "fibula": 3, "patella": 4}
EMINENCE_HALF_MM = 12.0  # half-width of the tibial eminence band left out of the contact
_COARSE_MM = 2.0  # surface sampling for the frame and the articulation
_RAY_JITTER = (1.2345e-4 * math.sqrt(2.0), 0.9876e-4 * math.sqrt(3.0))  # mm: keeps rays off mesh edges


class _NumpyOnlyUnpickler(pickle.Unpickler):
    """Unpickler that admits only what a pickled dict of numpy arrays needs."""

    _ALLOWED = {
        ("numpy.core.multiarray", "_reconstruct"),
        ("numpy._core.multiarray", "_reconstruct"),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.multiarray", "scalar"),
        ("numpy._core.multiarray", "scalar"),
    }

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) not in self._ALLOWED:
            raise pickle.UnpicklingError(f"LLP26 model file refers to {module}.{name}; only numpy arrays are allowed")
        if name == "ndarray":
            return np.ndarray
        if name == "dtype":
            return np.dtype
        try:
            from numpy._core import multiarray as ma  # numpy >= 2
        except ImportError:  # pragma: no cover - numpy 1.x
            from numpy.core import multiarray as ma  # type: ignore[no-redef]
        return getattr(ma, name)


# ----------------------------------------------------------------------------- model files


@dataclass(frozen=True)
class _Mesh:
    """Topology of one fieldwork mesh: per element its basis and node indices."""

    name: str
    elements: tuple[tuple[str, np.ndarray], ...]  # (basis type, (n_elem_nodes,) int parameter indices)
    n_nodes: int


@dataclass(frozen=True)
class _Model:
    mean: np.ndarray  # (3 * n,)
    modes: np.ndarray  # (3 * n, 26)
    weights: np.ndarray  # (26 modes, 26 subjects)
    meshes: dict[str, _Mesh]
    offsets: dict[str, int]  # first node of each mesh in the PCA vector


def _package_root() -> Path:
    try:
        import musculoskeletal.models as mm  # type: ignore[import-untyped]
    except ImportError as e:
        raise ImportError(
            f"the LLP26 source needs the optional package {LLP26_PACKAGE} (MPL-2.0): "
            "pip install 'kneereg[llp26]'  or  pip install musculoskeletal-models==0.2.4"
        ) from e
    path = mm.get_model_path(_PC_PATH)
    if path is None:
        raise FileNotFoundError(f"musculoskeletal-models is installed but has no {_PC_PATH}; need {LLP26_PACKAGE}")
    return Path(path).parent.parent


def _read_mesh(name: str, mesh_path: Path, ens_path: Path) -> _Mesh:
    """Decode a fieldwork ``.mesh``/``.ens`` pair (see the module docstring)."""
    with open(mesh_path) as f:
        mesh = json.load(f)
    with open(ens_path) as f:
        ens = json.load(f)
    basis = ens["basis"]
    conn: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for key, val in mesh["connectivity"].items():
        e, p = key.split("_")
        conn[(int(e), int(p))] = [(int(a), int(b)) for a, b in (s.split("_") for s in val.split())]
    number: dict[tuple[int, int], int] = {}
    n_global = 0
    for point in sorted(conn):
        if point in number:
            continue
        number[point] = n_global
        for other in conn[point]:
            number.setdefault(other, n_global)
        n_global += 1
    if n_global != int(mesh["number_of_points"]):
        raise ValueError(f"{mesh_path}: numbered {n_global} nodes, file says {mesh['number_of_points']}")
    cmap = ens.get("custom_map")
    custom = None if cmap in (None, "None") else {int(k): int(v) for k, v in cmap.items()}
    n_points: dict[int, int] = {}
    for e, p in conn:
        n_points[e] = max(n_points.get(e, 0), p + 1)
    elements = []
    for e in sorted(int(k) for k in mesh["elements"]):
        kind = basis[mesh["elements"][str(e)].split()[1]]
        idx = [number[(e, p)] for p in range(n_points[e])]
        if custom is not None:
            idx = [custom[i] for i in idx]
        elements.append((kind, np.asarray(idx, dtype=np.int64)))
    return _Mesh(name=name, elements=tuple(elements), n_nodes=n_global)


@functools.lru_cache(maxsize=1)
def _model() -> _Model:
    root = _package_root()
    with open(root / _PC_PATH, "rb") as f:
        pc = _NumpyOnlyUnpickler(f).load()
    mean = np.asarray(pc["mean"], dtype=np.float64)
    modes = np.asarray(pc["modes"], dtype=np.float64)
    weights = np.asarray(pc["projectedWeights"], dtype=np.float64)
    meshes: dict[str, _Mesh] = {}
    offsets: dict[str, int] = {}
    total = 0
    for name, mesh_file, ens_file in _MESHES:
        if name == "pelvis":  # only its node count is needed (it comes first in the vector)
            with open(root / mesh_file) as f:
                n = int(json.load(f)["number_of_points"])
        else:
            meshes[name] = _read_mesh(name, root / mesh_file, root / ens_file)
            n = meshes[name].n_nodes
        offsets[name] = total
        total += n
    if mean.shape != (3 * total,) or modes.shape != (3 * total, N_SUBJECTS) or weights.shape != (N_SUBJECTS, N_SUBJECTS):
        raise ValueError(
            f"{root / _PC_PATH}: unexpected shapes mean {mean.shape}, modes {modes.shape}, "
            f"projectedWeights {weights.shape} for {total} nodes; need {LLP26_PACKAGE}"
        )
    return _Model(mean=mean, modes=modes, weights=weights, meshes=meshes, offsets=offsets)


def llp26_subjects() -> list[int]:
    """All LLP26 subject ids (0..25), training and held-out."""
    return list(range(N_SUBJECTS))


def _check_subject(subject: int) -> int:
    if isinstance(subject, bool) or not isinstance(subject, (int, np.integer)):
        raise ValueError(f"subject must be an int in 0..{N_SUBJECTS - 1}, got {subject!r}")
    if not 0 <= int(subject) < N_SUBJECTS:
        raise ValueError(f"subject must be in 0..{N_SUBJECTS - 1}, got {subject}")
    return int(subject)


@dataclass(frozen=True)
class ShapeNodes:
    """A bone shape that is not one of the 26 subjects (a shape-model sample, a warped
    subject): node arrays per mesh ('femur', 'patella', 'tibiafibula'), model frame, mm.
    ``key`` names it uniquely (the mesh cache is keyed by it); ``subject`` is the
    subject it was derived from, or -1 for a shape-model sample."""

    key: str
    nodes: dict[str, np.ndarray] = field(compare=False, hash=False)
    subject: int = -1


Shape = int | ShapeNodes


def shape_nodes(shape: Shape, bone: str) -> np.ndarray:
    """(n, 3) nodes of one mesh of a subject id or a :class:`ShapeNodes`."""
    if isinstance(shape, ShapeNodes):
        if bone not in shape.nodes:
            raise ValueError(f"shape {shape.key!r} has no {bone!r} nodes; has {sorted(shape.nodes)}")
        return np.ascontiguousarray(shape.nodes[bone], dtype=np.float64)
    return subject_nodes(shape, bone)


def subject_nodes(subject: int, bone: str) -> np.ndarray:
    """(n, 3) float64 mesh nodes (mm, model CT frame) of one bone mesh of one subject.

    ``bone``: 'femur', 'patella' or 'tibiafibula'.
    """
    s = _check_subject(subject)
    m = _model()
    if bone not in m.meshes:
        raise ValueError(f"bone must be one of {sorted(m.meshes)}, got {bone!r}")
    x = (m.mean + m.modes @ m.weights[:, s]).reshape(3, -1).T
    o = m.offsets[bone]
    return np.ascontiguousarray(x[o : o + m.meshes[bone].n_nodes])


# ----------------------------------------------------------------------------- element bases


def _lagrange_1d(order: int, t: Array) -> Array:
    """(order + 1, len(t)) equispaced 1D Lagrange basis on [0, 1]."""
    nodes = np.arange(order + 1) / order
    out = np.ones((order + 1, t.size))
    for i in range(order + 1):
        for j in range(order + 1):
            if j != i:
                out[i] *= (t - nodes[j]) / (nodes[i] - nodes[j])
    return out


def _lagrange_simplex(order: int, x0: Array, x1: Array) -> Array:
    """(n_nodes, len(x0)) triangle Lagrange basis of ``order`` (node order: module docstring)."""
    bary = (1.0 - x0 - x1, x0, x1)

    def factor(k: int, lam: Array) -> Array:
        r = np.ones_like(lam)
        for m in range(k):
            r = r * (order * lam - m) / (m + 1)
        return r

    rows = []
    for j in range(order + 1):
        for i in range(order + 1 - j):
            rows.append(factor(i, bary[1]) * factor(j, bary[2]) * factor(order - i - j, bary[0]))
    return np.array(rows)


@functools.lru_cache(maxsize=32)
def _element_sampling(kind: str, res: int) -> tuple[Array, Array]:
    """Basis matrix (n_nodes, n_samples) and triangles (n_tri, 3) of one element type
    sampled on a uniform xi lattice with ``res`` intervals per side."""
    family, *orders_s = kind.split("_")
    orders = [int(o[1:]) for o in orders_s]
    if family == "quad" and len(orders) == 2:
        t = np.linspace(0.0, 1.0, res + 1)
        x0, x1 = (a.ravel() for a in np.meshgrid(t, t, indexing="xy"))  # xi0 fastest
        basis = (_lagrange_1d(orders[1], x1)[:, None, :] * _lagrange_1d(orders[0], x0)[None, :, :]).reshape(-1, x0.size)
        idx = np.arange((res + 1) ** 2).reshape(res + 1, res + 1)
        a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
        tris = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    elif family == "simplex" and len(orders) == 2 and orders[0] == orders[1]:
        jj, ii = np.meshgrid(np.arange(res + 1), np.arange(res + 1), indexing="ij")
        keep = (ii + jj) <= res
        ii, jj = ii[keep], jj[keep]  # j outer, i inner
        lut = -np.ones((res + 1, res + 1), dtype=np.int64)
        lut[ii, jj] = np.arange(ii.size)
        basis = _lagrange_simplex(orders[0], ii / res, jj / res)
        up_i, up_j = np.nonzero((np.add.outer(np.arange(res), np.arange(res))) <= res - 1)
        up = np.stack([lut[up_i, up_j], lut[up_i + 1, up_j], lut[up_i, up_j + 1]], 1)
        dn_i, dn_j = np.nonzero((np.add.outer(np.arange(res), np.arange(res))) <= res - 2)
        dn = np.stack([lut[dn_i + 1, dn_j], lut[dn_i + 1, dn_j + 1], lut[dn_i, dn_j + 1]], 1)
        tris = np.concatenate([up, dn])
    else:
        raise ValueError(f"unsupported fieldwork basis {kind!r}")
    return basis, tris


def triangulate(mesh: _Mesh, nodes: Array, res: int, elements: range | None = None) -> tuple[Array, Array]:
    """Triangulate (a subset of) a fieldwork mesh: ``res`` intervals per element side.

    Returns vertices (V, 3) float64 (coincident element-boundary points welded)
    and triangles (F, 3) int64, oriented as the mesh (outward for LLP26 bones).
    """
    verts, faces, off = [], [], 0
    for e, (kind, idx) in enumerate(mesh.elements):
        if elements is not None and e not in elements:
            continue
        basis, tris = _element_sampling(kind, res)
        if basis.shape[0] != idx.size:
            raise ValueError(f"{mesh.name} element {e}: basis {kind} has {basis.shape[0]} nodes, element has {idx.size}")
        verts.append(basis.T @ nodes[idx])
        faces.append(tris + off)
        off += basis.shape[1]
    v = np.concatenate(verts)
    f = np.concatenate(faces)
    # Weld: points shared by neighbouring elements agree to rounding error.
    rep = np.arange(len(v))
    pairs = cKDTree(v).query_pairs(1e-6, output_type="ndarray")
    if len(pairs):
        np.minimum.at(rep, pairs[:, 1], pairs[:, 0])
        rep = rep[rep]  # coincident sets are cliques: one hop reaches the smallest index
    keep, new = np.unique(rep, return_inverse=True)
    f = new[f]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    return v[keep], f


def closed_manifold(faces: Array) -> bool:
    """True when every edge is shared by exactly two triangles with opposite directions."""
    n = int(faces.max()) + 1
    a = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]]).astype(np.int64)
    b = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]]).astype(np.int64)
    directed = a * n + b
    undirected = np.minimum(a, b) * n + np.maximum(a, b)
    _, cnt = np.unique(undirected, return_counts=True)
    return bool(np.all(cnt == 2) and np.unique(directed).size == directed.size)


def mesh_volume(verts: Array, faces: Array) -> float:
    """Signed enclosed volume (mm^3; > 0 for outward-oriented triangles)."""
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def _vertex_normals(verts: Array, faces: Array) -> Array:
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    vn = np.zeros_like(verts)
    for k in range(3):
        np.add.at(vn, faces[:, k], fn)
    return vn / np.maximum(np.linalg.norm(vn, axis=1, keepdims=True), 1e-12)


# ----------------------------------------------------------------------------- voxelisation


def _inside(verts: Array, faces: Array, grid: Grid, box: tuple[slice, slice, slice]) -> Array:
    """Boolean (n0, n1, n2): voxel centres of ``box`` inside the closed mesh, by the
    parity of crossings along +axis 2 (rays jittered off the lattice so none meets
    an edge or vertex exactly). Crossings below the box toggle from its first voxel."""
    gx, gy, gz = (np.asarray(a).ravel().astype(np.float64) for a in grid.axes(box))
    n0, n1, n2 = gx.size, gy.size, gz.size
    sx, sy, sz = grid.spacing
    tri = verts[faces]  # (T, 3, 3)
    lo, hi = tri.min(axis=1), tri.max(axis=1)
    i0 = np.clip(np.ceil((lo[:, 0] - _RAY_JITTER[0] - gx[0]) / sx).astype(np.int64), 0, n0)
    i1 = np.clip(np.floor((hi[:, 0] - _RAY_JITTER[0] - gx[0]) / sx).astype(np.int64) + 1, 0, n0)
    j0 = np.clip(np.ceil((lo[:, 1] - _RAY_JITTER[1] - gy[0]) / sy).astype(np.int64), 0, n1)
    j1 = np.clip(np.floor((hi[:, 1] - _RAY_JITTER[1] - gy[0]) / sy).astype(np.int64) + 1, 0, n1)
    ni, nj = np.maximum(i1 - i0, 0), np.maximum(j1 - j0, 0)
    count = ni * nj
    t = np.repeat(np.arange(len(tri)), count)
    local = np.arange(int(count.sum())) - np.repeat(np.cumsum(count) - count, count)
    ii = i0[t] + local // np.maximum(nj[t], 1)
    jj = j0[t] + local % np.maximum(nj[t], 1)
    px = gx[ii] + _RAY_JITTER[0]
    py = gy[jj] + _RAY_JITTER[1]
    a, b, c = tri[t, 0], tri[t, 1], tri[t, 2]
    det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        w1 = ((px - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (py - a[:, 1])) / det
        w2 = ((b[:, 0] - a[:, 0]) * (py - a[:, 1]) - (px - a[:, 0]) * (b[:, 1] - a[:, 1])) / det
    w0 = 1.0 - w1 - w2
    hit = (det != 0) & (w0 >= 0) & (w1 >= 0) & (w2 >= 0)
    zc = w0[hit] * a[hit, 2] + w1[hit] * b[hit, 2] + w2[hit] * c[hit, 2]
    kk = np.clip(np.ceil((zc - gz[0]) / sz).astype(np.int64), 0, n2)  # first voxel above the crossing
    flat = (ii[hit] * n1 + jj[hit]) * (n2 + 1) + kk
    toggles = np.bincount(flat, minlength=n0 * n1 * (n2 + 1)).reshape(n0, n1, n2 + 1)[:, :, :n2]
    return (np.cumsum(toggles, axis=2, dtype=np.int32) & 1).astype(bool)


def _signed_distance(surf: "_Surface", grid: Grid, box: tuple[slice, slice, slice], band_in: float, band_out: float) -> Array:
    """Signed distance (mm, < 0 inside) of ``surf`` on the voxel centres of ``box``.

    Sign: the parity inside test. Magnitude within ``band_in`` mm inside and
    ``band_out`` mm outside the surface (where the cortex, marrow boundary and
    partial volume are decided): from the nearest dense surface vertex ``v`` with
    normal ``n``, ``|(p - v) . n|`` when ``p`` lies within one vertex spacing of
    ``v``'s normal line (second-order accurate on the smooth surface), else
    ``|p - v|``. Elsewhere: the Euclidean distance transform of the inside mask
    (to about half a voxel).
    """
    inside = _inside(surf.verts, surf.faces, grid, box)
    sp = grid.spacing
    d = np.where(
        inside,
        -ndimage.distance_transform_edt(inside, sampling=sp),
        ndimage.distance_transform_edt(~inside, sampling=sp),
    ).astype(np.float32)
    d -= np.sign(d) * np.float32(0.5 * min(sp))
    near = (d > -band_in - max(sp)) & (d < band_out + max(sp))
    if near.any():
        idx = np.argwhere(near)
        starts = np.array([s_.start for s_ in box], dtype=np.float64)
        pts = grid.origin + (idx + starts) * np.asarray(sp)
        dist, nearest = surf.tree.query(pts, k=1, workers=1)
        off = pts - surf.verts[nearest]
        nd = np.abs(np.einsum("ij,ij->i", off, surf.normals[nearest]))
        tangential = np.sqrt(np.maximum(dist**2 - nd**2, 0.0))
        mag = np.where(tangential <= surf.h, nd, dist)
        d[near] = np.where(inside[near], -mag, mag).astype(np.float32)
    return d


@dataclass
class _Surface:
    """A closed bone surface in the anatomical frame, with a KD-tree of its vertices."""

    name: str
    verts: Array  # (V, 3) mm, anatomical frame
    faces: Array  # (F, 3)
    normals: Array = field(init=False)
    tree: cKDTree = field(init=False)
    h: float = field(init=False)  # mean edge length, mm

    def __post_init__(self) -> None:
        # Euler characteristic of a closed genus-0 triangle mesh: V - E + F = V - F/2 = 2
        # (unwelded element seams or lost triangles break it; the full edge check,
        # ``closed_manifold``, runs in the tests).
        if 2 * len(self.verts) - len(self.faces) != 4:
            raise RuntimeError(f"LLP26 {self.name} surface is not a closed sphere-like mesh: mesh decoding failed")
        self.normals = _vertex_normals(self.verts, self.faces)
        self.tree = cKDTree(self.verts)
        e = self.verts[self.faces[:, [1, 2, 0]]] - self.verts[self.faces]
        self.h = float(np.linalg.norm(e, axis=2).mean())

    def centroid(self) -> Array:
        """Centroid of the enclosed volume (mm)."""
        a, b, c = (self.verts[self.faces[:, k]] for k in range(3))
        vol = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
        return ((a + b + c) / 4.0 * vol[:, None]).sum(axis=0) / vol.sum()

    def volume(self) -> float:
        return mesh_volume(self.verts, self.faces)


def _resolution(mesh: _Mesh, nodes: Array, target: float, elements: range | None = None) -> int:
    """Intervals per element side so that most elements sample finer than ``target`` mm."""
    sizes = []
    for e, (_, idx) in enumerate(mesh.elements):
        if elements is None or e in elements:
            p = nodes[idx]
            sizes.append(float(np.linalg.norm(p.max(axis=0) - p.min(axis=0))))
    return int(np.clip(np.ceil(np.percentile(sizes, 75) / target), 6, 64))


def _axis_through_slices(verts: Array, axis: Array, s_from: float, s_to: float, step: float = 10.0) -> Array:
    """Unit direction (oriented like ``axis``) of the line through the centroids of
    the surface vertices in slabs ``s_from..s_to`` mm along ``axis``."""
    s = verts @ axis
    cents = []
    for a in np.arange(s_from, s_to, step):
        sel = (s >= a) & (s < a + step)
        if sel.sum() >= 20:
            cents.append(verts[sel].mean(axis=0))
    if len(cents) < 3:
        raise RuntimeError("too few cross-sections to fit a shaft axis")
    c = np.asarray(cents)
    _, _, vt = np.linalg.svd(c - c.mean(axis=0))
    d = vt[0]
    return d if d @ axis > 0 else -d


def _frame(femur: Array, tibia: Array, patella: Array) -> tuple[Array, Array]:
    """Anatomical frame from model-frame vertices: rows of R = axes 0, 1, 2, and the
    origin o (midpoint of the medial-lateral extremes of the epicondylar region, at
    the level of the most distal femur point);
    anatomical coordinates are ``(v - o) @ R.T``."""
    c = femur.mean(axis=0)
    _, _, vt = np.linalg.svd(femur - c, full_matrices=False)
    u = vt[0] if (tibia.mean(axis=0) - c) @ vt[0] < 0 else -vt[0]  # proximal
    s_min = float((femur @ u).min())
    z = _axis_through_slices(femur, u, s_min + 60.0, s_min + 200.0)
    s_min = float((femur @ z).min())
    distal = femur[femur @ z < s_min + 40.0]
    y0 = patella.mean(axis=0) - distal.mean(axis=0)
    y0 -= (y0 @ z) * z
    y0 /= np.linalg.norm(y0)
    x0 = np.cross(y0, z)
    # Axis 0: the posterior condylar axis (tangent to both posterior condyles),
    # found by turning x until the most posterior points of the two halves of the
    # distal femur lie on one line parallel to it.
    rel = femur @ z - s_min
    low = femur[rel <= 40.0]
    x = x0
    for _ in range(8):
        y = np.cross(z, x)
        px = low @ x
        mid = 0.5 * (px.max() + px.min())
        a, b = low[px >= mid + 6.0], low[px <= mid - 6.0]
        pa, pb = a[np.argmin(a @ y)], b[np.argmin(b @ y)]
        x_new = pa - pb
        x_new -= (x_new @ z) * z
        x_new /= np.linalg.norm(x_new)
        done = float(x_new @ x) > np.cos(np.radians(0.05))
        x = x_new
        if done:
            break
    y = np.cross(z, x)
    if y @ y0 < 0.5:
        raise RuntimeError("LLP26 frame: posterior condylar axis disagrees with the patella's side")
    epi = femur[(rel >= 8.0) & (rel <= 55.0)]
    mid = 0.5 * (epi[np.argmax(epi @ x)] + epi[np.argmin(epi @ x)])
    o = mid - (mid @ z - s_min) * z
    return np.stack([x, y, z]), o


def _shaft_direction(verts: Array, z_from: float, z_to: float) -> Array:
    """Unit direction pointing to -axis 2 of a bone's shaft between two heights (frame)."""
    return -_axis_through_slices(verts, np.array([0.0, 0.0, 1.0]), z_from, z_to)


def _femoral_landmarks(fem: _Surface, medial: float) -> dict[str, Array]:
    """The six femoral landmarks (anatomical frame), as ``make_knee`` defines them:
    extreme surface points of the condyle regions in the medial/lateral, posterior
    and distal directions. ``medial`` = +1 or -1, the sign of axis 0 toward the
    midline. Every landmark is a vertex of the dense surface."""
    v = fem.verts
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    epi = (z >= 8.0) & (z <= 55.0)
    low = z <= 40.0
    half = 6.0  # mm either side of the epicondyle midpoint: the notch
    med, lat = medial * x >= half, -medial * x >= half

    def extreme(mask: Array, score: Array) -> Array:
        if not mask.any():
            raise RuntimeError("LLP26 landmark region is empty")
        i = np.flatnonzero(mask)[np.argmax(score[mask])]
        return v[i].copy()

    return {
        "medial_epicondyle": extreme(epi, medial * x),
        "lateral_epicondyle": extreme(epi, -medial * x),
        "medial_posterior_condyle": extreme(med & low, -y),
        "lateral_posterior_condyle": extreme(lat & low, -y),
        "medial_distal_condyle": extreme(med & low, -z),
        "lateral_distal_condyle": extreme(lat & low, -z),
    }


def _other_landmarks(fem_lms: dict[str, Array], tib: _Surface, fib: _Surface, pat: _Surface) -> dict[str, Array]:
    """Tibial plateaus (tibia surface point nearest each distal condyle), tibial
    tuberosity (most anterior tibia point 15-50 mm below the joint line), fibular
    head (its highest point), patella centre (centroid of its volume)."""
    tv = tib.verts
    out = {}
    for side in ("medial", "lateral"):
        _, i = tib.tree.query(fem_lms[f"{side}_distal_condyle"], k=1)
        out[f"{side}_tibial_plateau"] = tv[int(i)].copy()
    tub = (tv[:, 2] > -50.0) & (tv[:, 2] < -15.0)
    out["tibial_tuberosity"] = tv[tub][np.argmax(tv[tub, 1])].copy()
    out["fibular_head"] = fib.verts[np.argmax(fib.verts[:, 2])].copy()
    out["patella_center"] = pat.centroid()
    return out


# ----------------------------------------------------------------------------- soft tissue


# Muscle margins (mm, before ``muscle_bulk``) around the bones' cross-section:
# (medial, lateral, anterior, posterior) at the joint, in the thigh and in the calf.
_MARGIN_KNEE = np.array([8.0, 8.0, 2.0, 18.0])
_MARGIN_THIGH = np.array([42.0, 38.0, 30.0, 45.0])
_MARGIN_CALF = np.array([12.0, 25.0, 3.0, 50.0])
_SKIN_MM = 2.0


def _limb_outline(surfs: list[_Surface], z: Array, medial: float, p: KneeParams) -> tuple[Array, Array, Array, Array]:
    """Per-height skin ellipse (cx, cy, a, b), each (len(z),): the bones' cross-section
    (every vertex inside the ellipse scaled to it) grown by muscle, fat and skin."""
    allv = np.concatenate([s.verts for s in surfs])
    step = 4.0
    edges = np.arange(z.min() - 12.0, z.max() + 12.0 + step, step)
    mid = 0.5 * (edges[:-1] + edges[1:])
    stats = np.full((mid.size, 5), np.nan)  # cx, cy, hx, hy, rho
    bins = np.digitize(allv[:, 2], edges) - 1
    for b in range(mid.size):
        pts = allv[bins == b]
        if len(pts) < 10:
            continue
        lo, hi = pts[:, :2].min(axis=0), pts[:, :2].max(axis=0)
        c, hxy = 0.5 * (lo + hi), np.maximum(0.5 * (hi - lo), 1.0)
        rho = np.sqrt((((pts[:, :2] - c) / hxy) ** 2).sum(axis=1)).max()
        stats[b] = (c[0], c[1], hxy[0], hxy[1], rho)
    good = ~np.isnan(stats[:, 0])
    stats = np.stack([np.interp(mid, mid[good], stats[good, k]) for k in range(5)], axis=1)
    stats[:, 2:4] *= stats[:, 4:5]
    stats = ndimage.gaussian_filter1d(stats, 12.0 / step, axis=0, mode="nearest")
    cx, cy, hx, hy = (np.interp(z, mid, stats[:, k]) for k in range(4))
    w_thigh = S.smoothstep(15.0, 100.0, z)[:, None]
    w_calf = S.smoothstep(-5.0, -100.0, z)[:, None]
    m = _MARGIN_KNEE + w_thigh * (_MARGIN_THIGH - _MARGIN_KNEE) + w_calf * (_MARGIN_CALF - _MARGIN_KNEE)
    m = m * p.muscle_bulk + p.fat_thickness + _SKIN_MM
    m_med, m_lat, m_ant, m_post = m.T
    m_pos, m_neg = (m_med, m_lat) if medial > 0 else (m_lat, m_med)  # toward +axis 0 / -axis 0
    return cx + 0.5 * (m_pos - m_neg), cy + 0.5 * (m_ant - m_post), hx + 0.5 * (m_pos + m_neg), hy + 0.5 * (m_ant + m_post)


# ----------------------------------------------------------------------------- the knee


@dataclass
class LLP26Knee(Knee):
    """A ``Knee`` rebuilt from one LLP26 subject.

    ``params`` holds the parameters drawn from ``seed`` (tissue HU, cortical
    thickness, fat, muscle, extents, flexion, joint gap, patellar height), the
    side, and the measured varus/valgus; its other procedural shape fields are
    unused. ``subject`` is the
    LLP26 subject id and ``info`` the provenance (package, license, split) and
    measurements (angles, bone volumes).
    """

    subject: int = -1
    info: dict[str, Any] = field(default_factory=dict)


def subject_split(subject: int) -> Literal["train", "held_out"]:
    """'held_out' for subjects in ``LLP26_HELD_OUT``, else 'train'."""
    return "held_out" if _check_subject(subject) in LLP26_HELD_OUT else "train"


@functools.lru_cache(maxsize=8)
def _raw_meshes(subject: Shape, target: float) -> dict[str, tuple[Array, Array]]:
    """Triangulated femur, patella, tibia, fibula of a subject (or shape) in the model frame,
    sampled at about ``target`` mm (cached: callers must not modify the arrays)."""
    m = _model()
    out: dict[str, tuple[Array, Array]] = {}
    for bone, mesh_name, elems in BONE_MESHES:
        nodes = shape_nodes(subject, mesh_name)
        mesh = m.meshes[mesh_name]
        out[bone] = triangulate(mesh, nodes, _resolution(mesh, nodes, target, elems), elems)
    return out


def _tibia_frame(tib: Array) -> tuple[Array, Array]:
    """Tibial frame in femur-frame coordinates: rows (ML, AP, long axis), oriented
    like the femur frame, and the plateau centre (top of the bone)."""
    c = tib.mean(axis=0)
    _, _, vt = np.linalg.svd(tib - c, full_matrices=False)
    u = vt[0] if vt[0][2] > 0 else -vt[0]
    s_top = float((tib @ u).max())
    z = _axis_through_slices(tib, u, s_top - 220.0, s_top - 70.0)
    s_top = float((tib @ z).max())
    prox = tib[tib @ z > s_top - 25.0]
    x0 = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x0 /= np.linalg.norm(x0)
    p_pos, p_neg = prox[np.argmax(prox @ x0)], prox[np.argmin(prox @ x0)]
    x = p_pos - p_neg
    x -= (x @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    py = prox @ y
    centre = 0.5 * (p_pos + p_neg)
    centre = centre + (0.5 * (py.max() + py.min()) - centre @ y) * y + (s_top - centre @ z) * z
    return np.stack([x, y, z]), centre


def _compartment_gaps(fem_tree: cKDTree, tib_top: Array, x_mid: float) -> tuple[float, float]:
    """Smallest femur-tibia distance (mm) in the +axis-0 and -axis-0 compartments,
    from the proximal tibia's vertices ``tib_top`` (the central band of
    +-``EMINENCE_HALF_MM``, the intercondylar eminence and its tubercles, left out;
    inf when nothing is within 30 mm)."""
    out = []
    for sel in (tib_top[:, 0] > x_mid + EMINENCE_HALF_MM, tib_top[:, 0] < x_mid - EMINENCE_HALF_MM):
        d, _ = fem_tree.query(tib_top[sel], k=1, distance_upper_bound=30.0, workers=1)
        out.append(float(d.min()))
    return out[0], out[1]


def _articulate(fem: Array, tib: Array, pat: Array, lms: dict[str, Array], tea: Array, p: KneeParams) -> tuple[Rigid, Rigid]:
    """Place the tibia(+fibula) and patella against the femur (femur-frame coordinates).

    The LLP26 bones were rigidly aligned one by one (every subject's bone centroid
    agrees to < 1 mm), so their stored relative positions are not the subjects'
    joints (the tibia overlaps the femur by ~4 cm). Here: (1) the tibial frame is
    aligned with the femoral frame, the plateau centre under the intercondylar
    notch and the distal condyles; (2) it is tilted in the coronal plane until
    the medial and lateral compartments have the same bone gap ``p.joint_gap``
    (cartilage + menisci) -- so the femoral-tibial shaft angle is the subject's
    own, from its distal femur and proximal tibia; (3) it is flexed by
    ``p.flexion`` about axis 0 through ``tea`` (the epicondyles' midpoint) and
    pushed back to the gap along its own axis.
    The patella is turned to a canonical orientation (its principal axes: long
    axis along axis 2, thinnest along axis 1), is set at an Insall-Salvati ratio of ``1 + p.patella_alta / 40`` above the tibial
    tuberosity in extension, turned by 70% of the flexion about the same axis and
    slid toward that axis until 3.5 mm (cartilage) from the femur; of medial-
    lateral offsets -12..12 mm the one seating it deepest (the trochlear groove)
    wins.
    """
    fem_low = fem[fem[:, 2] < 35.0]
    tree = cKDTree(fem_low)
    rt, ct = _tibia_frame(tib)
    x_mid = 0.5 * (lms["medial_distal_condyle"][0] + lms["lateral_distal_condyle"][0])
    y_contact = 0.5 * (lms["medial_distal_condyle"][1] + lms["lateral_distal_condyle"][1])
    local = (tib - ct) @ rt.T  # tibia in its own frame, plateau centre at 0
    top_local = local[local[:, 2] > -20.0]
    tib_top = tib[local[:, 2] > -20.0]
    gap = p.joint_gap
    theta, tz = 0.0, -gap
    for _ in range(12):
        rot = S.rotation_y(theta)
        placed = top_local @ rot.T + np.array([x_mid, y_contact, tz])
        g_pos, g_neg = _compartment_gaps(tree, placed, x_mid)
        if not np.isfinite(min(g_pos, g_neg)):
            raise RuntimeError("LLP26 articulation: tibial plateau out of reach of the femoral condyles")
        tz += min(g_pos, g_neg) - gap  # moving up closes the gap
        if abs(g_pos - g_neg) < 0.1 and abs(min(g_pos, g_neg) - gap) < 0.1:
            break
        theta -= math.degrees((g_pos - g_neg) / 45.0)  # raise the side with the larger gap
        theta = float(np.clip(theta, -12.0, 12.0))
    rot = S.rotation_y(theta)
    pose = Rigid(rot @ rt, np.array([x_mid, y_contact, tz]) - rot @ rt @ ct)
    flex = Rigid.about(S.rotation_x(-p.flexion), tea)
    pose = flex.compose(pose)
    axis = pose.rotation[:, 2]
    for _ in range(8):  # restore the gap along the tibial axis (proximal +) after flexion
        g_pos, g_neg = _compartment_gaps(tree, pose.apply(tib_top), x_mid)
        shift = min(g_pos, g_neg) - gap
        if not np.isfinite(shift):
            raise RuntimeError("LLP26 articulation: tibial plateau out of reach after flexion")
        if abs(shift) < 0.05:
            break
        pose = Rigid(pose.rotation, pose.translation + shift * axis)

    # Patella: canonical orientation from its principal axes (long axis -> +axis 2,
    # thin axis -> +axis 1 with the articular side facing the femur), since its
    # stored orientation relative to the femur is the alignment's, not the joint's.
    pc = pat.mean(axis=0)
    _, _, pv = np.linalg.svd(pat - pc, full_matrices=False)
    a_long = pv[0] if pv[0][2] > 0 else -pv[0]
    a_thin = pv[2] if pv[2][1] > 0 else -pv[2]
    a_thin = a_thin - (a_thin @ a_long) * a_long
    a_thin /= np.linalg.norm(a_thin)
    canon = np.stack([np.cross(a_thin, a_long), a_thin, a_long])
    pat = (pat - pc) @ canon.T + pc
    # First in extension (tibia before flexion), then flexed and seated.
    ext = flex.inverse_apply(pose.apply(tib))
    tub_sel = (ext[:, 2] > -50.0) & (ext[:, 2] < -15.0)
    tub = ext[tub_sel][np.argmax(ext[tub_sel, 1])]
    height = float(pat[:, 2].max() - pat[:, 2].min())
    ratio = 1.0 + p.patella_alta / 40.0
    lift = tub[2] + ratio * height - float(pat[:, 2].min())
    p_rot = S.rotation_x(-PATELLA_FLEXION_SHARE * p.flexion)
    fem_front = fem[(fem[:, 1] > tea[1]) & (fem[:, 2] > -5.0) & (fem[:, 2] < 120.0)]
    ftree = cKDTree(fem_front)
    turn = Rigid.about(p_rot, tea)
    back = pat[pat[:, 1] < pat[:, 1].mean()]  # the articular (posterior) half meets the femur

    def seat(dx: float) -> tuple[float, Rigid]:
        pose_ = turn.compose(Rigid(np.eye(3), np.array([dx, 25.0, lift])))  # start in front of the femur
        for _ in range(15):
            placed = pose_.apply(back)
            d = float(ftree.query(placed, k=1, distance_upper_bound=60.0, workers=1)[0].min())
            c = placed.mean(axis=0)
            radial = np.array([0.0, c[1] - tea[1], c[2] - tea[2]])
            radial /= np.linalg.norm(radial)
            step = d - 3.5 if d >= 0.3 else -5.0  # deep contact: back off first
            pose_ = Rigid(pose_.rotation, pose_.translation - step * radial)
            if abs(step) < 0.1:
                break
        c = pose_.apply(back).mean(axis=0)
        return float(np.hypot(c[1] - tea[1], c[2] - tea[2])), pose_

    # Medial-lateral offset: the deepest seat is the trochlear groove (coarse, then fine).
    seats = {dx: seat(dx) for dx in np.arange(-12.0, 12.01, 4.0)}
    best_dx = min(seats, key=lambda k: seats[k][0])
    for dx in (best_dx - 2.0, best_dx + 2.0):
        seats[dx] = seat(dx)
    p_pose = min(seats.values(), key=lambda t: t[0])[1]
    p_pose = p_pose.compose(Rigid.about(canon, pc))
    return pose, p_pose


def llp26_surfaces(subject: Shape, params: KneeParams, voxel: float = 1.0) -> tuple[dict[str, _Surface], dict[str, Any]]:
    """The subject's femur, tibia, fibula and patella as closed surfaces in the
    femoral anatomical frame (module docstring), articulated by ``params``
    (``_articulate``), sampled at about a voxel (at least 0.6 mm, at most 2 mm).
    The frame and the articulation are computed on a fixed 2 mm sampling, so the
    geometry does not depend on the voxel size.

    Returns the surfaces and ``{"medial_sign": +1 or -1 (axis 0 toward the
    midline), "tea": the epicondyles' midpoint (3,)}``.
    """
    coarse = _raw_meshes(subject, _COARSE_MM)
    rot, o = _frame(coarse["femur"][0], coarse["tibia"][0], coarse["patella"][0])
    cv = {k: (v - o) @ rot.T for k, (v, _) in coarse.items()}
    lateral = float(np.sign(cv["fibula"].mean(axis=0)[0] - cv["tibia"].mean(axis=0)[0]))
    lms = _femoral_landmarks(_Surface("femur", cv["femur"], coarse["femur"][1]), -lateral)
    tea = 0.5 * (lms["medial_epicondyle"] + lms["lateral_epicondyle"])
    t_pose, p_pose = _articulate(cv["femur"], cv["tibia"], cv["patella"], lms, tea, params)
    target = float(np.clip(voxel, 0.6, _COARSE_MM))
    dense = coarse if target >= _COARSE_MM else _raw_meshes(subject, target)
    poses = {"femur": Rigid.identity(), "tibia": t_pose, "fibula": t_pose, "patella": p_pose}
    surfs = {k: _Surface(k, poses[k].apply((v - o) @ rot.T), f) for k, (v, f) in dense.items()}
    return surfs, {"medial_sign": -lateral, "tea": tea}


def make_llp26_knee(
    subject: Shape,
    spacing: float | tuple[float, float, float] = 1.0,
    soft_tissue: bool = True,
    seed: int = 0,
    side: Literal["left", "right"] | None = None,
) -> LLP26Knee:
    """Build a CT-like knee from LLP26 subject ``subject`` (0..25).

    Args:
        subject: LLP26 subject id (``LLP26_TRAIN`` / ``LLP26_HELD_OUT`` give the split),
            or a :class:`ShapeNodes` (shape-model samples, warped subjects:
            :mod:`kneereg.phantom.llp26_ssm`), whose split is 'train'.
        spacing: voxel size in mm (one number or three), 0 < spacing <= 5.
        soft_tissue: skin, fat, muscle, fat pads and tendons around the bones;
            False leaves air around them. The grid is the same either way.
        seed: draws the tissue parameters (``KneeParams.sample(seed)``'s HU,
            cortical thickness, density, fat, muscle, femur/tibia extents) and the
            trabecular texture and noise; the shape is the subject's.
        side: None keeps the subject's own side (left); 'right' mirrors along axis 0.

    Returns:
        ``LLP26Knee`` (a ``Knee``): ``hu`` float32 HU, ``labels`` uint8 (1 femur,
        2 tibia, 3 fibula, 4 patella), spacing, ``origin`` centring the volume, the
        six femoral landmarks (plus tibial plateaus, tuberosity, fibular head,
        patella centre) on the bone surfaces, bone frame, mm.

    Example::

        knee = make_llp26_knee(LLP26_TRAIN[0], spacing=1.0)
        knee.hu.shape, knee.landmarks["medial_epicondyle"], knee.info["flexion_deg"]
    """
    s = subject.subject if isinstance(subject, ShapeNodes) else _check_subject(subject)
    split = "train" if isinstance(subject, ShapeNodes) else subject_split(s)
    sp = _as_spacing(spacing)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be an int >= 0, got {seed!r}")
    if side not in (None, "left", "right"):
        raise ValueError(f"side must be None, 'left' or 'right', got {side!r}")
    voxel = float(np.mean(sp))
    p = dataclasses.replace(KneeParams.sample(int(seed)), soft_tissue=bool(soft_tissue))
    surfs, meta = llp26_surfaces(subject, p, voxel)
    fem, tib, fib, pat = surfs["femur"], surfs["tibia"], surfs["fibula"], surfs["patella"]
    medial = float(meta["medial_sign"])
    native: Literal["left", "right"] = "left" if medial > 0 else "right"
    side_out = native if side is None else side
    t_dir = _shaft_direction(tib.verts, -150.0, -50.0)
    flexion = math.degrees(math.atan2(-t_dir[1], -t_dir[2]))
    varus = math.degrees(math.atan2(t_dir[0] * medial, -t_dir[2]))
    p = dataclasses.replace(p, side=side_out, varus_valgus=float(np.clip(varus, -15.0, 15.0)))
    rng = np.random.default_rng(p.texture_seed)
    lms = _femoral_landmarks(fem, medial)
    lms.update(_other_landmarks(lms, tib, fib, pat))

    # Grid: z from the joint line (z = 0) down tibia_extent, up femur_extent; x, y
    # cover the skin outline (computed with or without soft tissue, so both align).
    z_lo, z_hi = -p.tibia_extent, p.femur_extent
    zs = np.linspace(z_lo, z_hi, 64)
    ocx, ocy, oa, ob = _limb_outline([fem, tib, fib, pat], zs, medial, p)
    lo = np.array([(ocx - oa).min() - 6.0, (ocy - ob).min() - 6.0, z_lo])
    hi = np.array([(ocx + oa).max() + 6.0, (ocy + ob).max() + 6.0, z_hi])
    n0, n1, n2 = (int(np.ceil((hi[a] - lo[a]) / sp[a] - 1e-6)) + 1 for a in range(3))
    shape = (n0, n1, n2)
    centre = 0.5 * (lo + hi)
    origin_bone = -(np.asarray(shape) - 1) / 2.0 * np.asarray(sp)
    grid = Grid(shape, sp, origin_bone + centre)  # anatomical-frame grid
    full = (slice(0, shape[0]), slice(0, shape[1]), slice(0, shape[2]))
    labels = np.zeros(shape, dtype=np.uint8)

    if soft_tissue:
        gx, gy, gz = grid.axes(full)
        cx, cy, a, b = (np.asarray(t, dtype=np.float32).reshape(1, 1, -1) for t in _limb_outline([fem, tib, fib, pat], gz.ravel().astype(np.float64), medial, p))
        body = S.ellipse_section(gx, gy, cx, cy, a, b)
        septa = tissue.smooth_noise(rng, shape, sp, 10.0)
        extra_fat = np.zeros(shape, dtype=np.float32)
        y_post = min(lms["medial_posterior_condyle"][1], lms["lateral_posterior_condyle"][1])
        front = tib.verts[(tib.verts[:, 2] > -12.0) & (tib.verts[:, 2] < 0.0)]
        y_front = float(front[:, 1].max()) if len(front) else lms["tibial_tuberosity"][1]
        pc = lms["patella_center"]
        pads = (((0.0, y_post - 8.0, 18.0), (17.0, 11.0, 38.0)), ((float(pc[0]), y_front + 1.0, -1.0), (15.0, 8.0, 13.0)))
        for c, radii in pads:  # popliteal, infrapatellar (Hoffa)
            box = grid.box(np.subtract(c, radii) - 3.0, np.add(c, radii) + 3.0)
            if box is not None:
                bx, by, bz = grid.axes(box)
                extra_fat[box] = np.maximum(extra_fat[box], np.clip(0.5 - S.ellipsoid(bx, by, bz, c, radii) / 3.0, 0.0, 1.0))
        hu = tissue.soft_tissue_hu(-body, septa, extra_fat, p, voxel)
        del extra_fat, septa
        pv = pat.verts
        lower = pv[np.argmin(pv[:, 2])] + np.array([0.0, -2.0, 3.0])
        upper = pv[np.argmax(pv[:, 2])] + np.array([0.0, -2.0, -3.0])
        tub = lms["tibial_tuberosity"] + np.array([0.0, -3.0, 6.0])
        shaft = fem.verts[(fem.verts[:, 2] > upper[2] + 40.0) & (fem.verts[:, 2] < upper[2] + 80.0)]
        quad_top = np.array([upper[0], float(shaft[:, 1].max()) + 8.0 if len(shaft) else upper[1], upper[2] + 60.0])
        tissue.paint_tendons(hu, grid, body, ((lower, tub, 4.5), (upper, quad_top, 5.0)), voxel)
        del body
    else:
        hu = np.full(shape, tissue.AIR_HU, dtype=np.float32)

    band_in, band_out = p.cortical_thickness_shaft + 2.5, max(voxel, FIBULA_GAP_MM) + 1.0
    t_shaft, t_epi = p.cortical_thickness_shaft, p.cortical_thickness_epiphysis
    z_head = float(fib.verts[:, 2].max())

    def bone_box(surf: _Surface) -> tuple[slice, slice, slice]:
        box = grid.box(surf.verts.min(axis=0) - 2.0 * voxel, surf.verts.max(axis=0) + 2.0 * voxel)
        if box is None:
            raise RuntimeError(f"LLP26 subject {s}: {surf.name} lies outside the volume")
        return box

    def union(b1: tuple[slice, ...], b2: tuple[slice, ...]) -> tuple[slice, slice, slice]:
        u = [slice(min(p_.start, q_.start), max(p_.stop, q_.stop)) for p_, q_ in zip(b1, b2)]
        return (u[0], u[1], u[2])

    tf_box = union(bone_box(tib), bone_box(fib))
    d_tib_tf = _signed_distance(tib, grid, tf_box, band_in, band_out)
    volumes = {}
    for surf in (fem, tib, pat, fib):
        if surf is tib:
            box, d = tf_box, d_tib_tf
        else:
            box = bone_box(surf)
            d = _signed_distance(surf, grid, box, band_in, band_out)
        x, y, z = grid.axes(box)
        depth = -d
        if surf is fem:
            thick = t_epi + (t_shaft - t_epi) * S.smoothstep(45.0, 100.0, z)
            wz = S.smoothstep(55.0, 115.0, z)
        elif surf is tib:
            thick = t_epi + (t_shaft - t_epi) * S.smoothstep(35.0, 95.0, -z)
            wz = S.smoothstep(60.0, 120.0, -z)
        elif surf is fib:
            sub = tuple(slice(bb.start - tt.start, bb.stop - tt.start) for bb, tt in zip(box, tf_box))
            d = np.maximum(d, FIBULA_GAP_MM - d_tib_tf[sub])  # proximal tibiofibular joint space
            depth = -d
            thick = t_epi + (0.7 * t_shaft - t_epi) * S.smoothstep(18.0, 45.0, z_head - z)
            wz = 0.6 * S.smoothstep(25.0, 60.0, z_head - z)
        else:
            thick = np.float32(1.2 * t_epi) + 0.0 * z
            wz = 0.0 * z
        thick = np.broadcast_to(thick, d.shape).astype(np.float32)
        marrow = (wz * np.clip((depth - thick) / 2.0 + 0.5, 0.0, 1.0)).astype(np.float32)
        texture = tissue.band_noise(rng, d.shape, sp, 0.7, 2.5)
        bh = tissue.bone_hu(d, thick, marrow, texture, p, voxel)
        share = np.clip(0.5 - d / voxel, 0.0, 1.0)
        hu[box] = hu[box] + share * (bh - hu[box])
        lab = labels[box]
        lab[(d < 0.0) & (lab == 0)] = _LABEL[surf.name]
        volumes[surf.name] = round(surf.volume() / 1000.0, 2)
        del x, y, z, d, depth, thick, marrow, texture, bh, share

    body_mask = hu > -995.0
    hu += body_mask * (tissue.CT_NOISE_HU * rng.standard_normal(shape, dtype=np.float32))
    np.clip(hu, -1024.0, 3071.0, out=hu)

    landmarks = {k: np.asarray(v, dtype=np.float64) - centre for k, v in lms.items()}
    if side_out != native:
        hu = np.ascontiguousarray(hu[::-1])
        labels = np.ascontiguousarray(labels[::-1])
        for v in landmarks.values():
            v[0] = -v[0]
    info = {
        "source": "llp26",
        "subject": s,
        "shape": subject.key if isinstance(subject, ShapeNodes) else f"subject_{s}",
        "split": split,
        "package": LLP26_PACKAGE,
        "license": LLP26_LICENSE,
        "native_side": native,
        "mirrored": side_out != native,
        "flexion_deg": round(p.flexion, 2),
        "shaft_flexion_deg": round(flexion, 2),
        "varus_valgus_deg": round(varus, 2),
        "mesh_volume_ml": volumes,
    }
    return LLP26Knee(
        hu=hu, labels=labels, spacing=sp, origin=origin_bone.astype(np.float64), landmarks=landmarks, params=p, subject=s, info=info
    )
