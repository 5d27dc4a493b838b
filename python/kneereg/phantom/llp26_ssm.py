"""Real-shape training knees beyond the 20 LLP26 training subjects.

Three sources of shape variation, all built from the training subjects only
(``LLP26_TRAIN``), so no held-out subject's shape can leak into a training cohort:

* :class:`TrainShapeModel` -- a PCA refit, per bone mesh (femur, patella,
  tibia+fibula), on the training subjects' node vectors. The shipped LLP26 PCA was
  built with the held-out subjects too; sampling it would leak them.
  :meth:`TrainShapeModel.sample` draws mode weights from a normal truncated at
  +-``max_sd`` standard deviations, independently per bone (the joint is
  re-articulated by :func:`kneereg.phantom.llp26.make_llp26_knee`).
* :func:`bspline_warp` -- a smooth random non-rigid deformation: a cubic B-spline
  free-form deformation on a coarse control lattice (``spacing_mm``) whose
  coefficients are drawn with a few mm of spread and clipped below 0.4 x the
  lattice spacing, which keeps the map a diffeomorphism (no folding).
* :func:`scale_shape` -- overall size and aspect (per-axis) variation about each
  bone's centroid, across the adult range.

:func:`check_shape` rejects samples that are not closed, self-consistent bones:
every mesh must triangulate to a closed oriented 2-manifold, its enclosed volume
must lie in the training subjects' range (widened by ``volume_slack``), and the
parity-voxelised volume must agree with the signed mesh volume (a self-intersecting
or inside-out surface breaks that agreement).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from . import llp26
from .grid import Grid

MESHES = ("femur", "patella", "tibiafibula")
_CHECK_MM = 2.0  # triangulation used by the checks
_CHECK_VOXEL = 1.0  # mm, voxels of the self-intersection check


@dataclass(frozen=True)
class ShapeVariation:
    """How far a training shape may move from the training subjects (defaults: a few mm
    of smooth warp, +-12% size, +-6% aspect)."""

    max_sd: float = 3.0  # shape-model mode weights truncated at +-max_sd SD
    warp_mm: float = 2.5  # SD of the B-spline coefficients (0: no warp)
    warp_spacing_mm: float = 50.0  # control-lattice spacing
    scale_range: tuple[float, float] = (0.88, 1.12)  # overall size factor
    aspect_sd: float = 0.03  # log-SD of the per-axis factors (clipped at 2 SD)

    def __post_init__(self) -> None:
        if not self.max_sd > 0:
            raise ValueError(f"max_sd must be > 0, got {self.max_sd!r}")
        if self.warp_mm < 0 or not self.warp_spacing_mm > 0:
            raise ValueError(f"need warp_mm >= 0 and warp_spacing_mm > 0, got {self.warp_mm!r}, {self.warp_spacing_mm!r}")
        lo, hi = self.scale_range
        if not 0 < lo <= hi:
            raise ValueError(f"scale_range must be 0 < lo <= hi, got {self.scale_range!r}")
        if self.aspect_sd < 0:
            raise ValueError(f"aspect_sd must be >= 0, got {self.aspect_sd!r}")


@dataclass(frozen=True)
class _BonePCA:
    mean: np.ndarray  # (3n,) blocked x, y, z like the LLP26 vector
    modes: np.ndarray  # (3n, k) orthonormal columns
    sd: np.ndarray  # (k,) standard deviation of each mode (mm)


def _to_vec(nodes: np.ndarray) -> np.ndarray:
    return nodes.T.reshape(-1)


def _to_nodes(vec: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(vec.reshape(3, -1).T)


class TrainShapeModel:
    """Per-bone PCA of the LLP26 training subjects (``llp26.LLP26_TRAIN``) only."""

    def __init__(self, subjects: tuple[int, ...] = llp26.LLP26_TRAIN) -> None:
        bad = [s for s in subjects if llp26.subject_split(s) != "train"]
        if bad:
            raise ValueError(f"the training shape model may only use training subjects; {bad} are held out")
        if len(subjects) < 2:
            raise ValueError(f"need >= 2 subjects for a shape model, got {len(subjects)}")
        self.subjects = tuple(int(s) for s in subjects)
        self.pca: dict[str, _BonePCA] = {}
        for bone in MESHES:
            x = np.stack([_to_vec(llp26.subject_nodes(s, bone)) for s in self.subjects])  # (S, 3n)
            mean = x.mean(axis=0)
            _, sv, vt = np.linalg.svd(x - mean, full_matrices=False)
            k = int(np.sum(sv > 1e-6 * sv[0]))
            self.pca[bone] = _BonePCA(mean, vt[:k].T, sv[:k] / math.sqrt(len(self.subjects) - 1))

    def n_modes(self, bone: str) -> int:
        return int(self.pca[bone].sd.size)

    def nodes(self, bone: str, weights_sd: np.ndarray) -> np.ndarray:
        """(n, 3) nodes at mode weights given in SD units."""
        b = self.pca[bone]
        w = np.asarray(weights_sd, dtype=np.float64)
        if w.shape != b.sd.shape:
            raise ValueError(f"{bone}: need {b.sd.size} mode weights, got shape {w.shape}")
        return _to_nodes(b.mean + b.modes @ (w * b.sd))

    def project(self, bone: str, nodes: np.ndarray) -> np.ndarray:
        """Mode weights (SD units) of ``nodes`` (a subject's reconstruction is exact)."""
        b = self.pca[bone]
        return (b.modes.T @ (_to_vec(nodes) - b.mean)) / b.sd

    def sample(self, rng: np.random.Generator, max_sd: float = 3.0) -> dict[str, np.ndarray]:
        """Nodes per mesh with each bone's mode weights ~ N(0, 1) truncated at +-max_sd."""
        out = {}
        for bone in MESHES:
            k = self.n_modes(bone)
            w = rng.standard_normal(k)
            while np.any(np.abs(w) > max_sd):  # rejection: an exact truncated normal
                redo = np.abs(w) > max_sd
                w[redo] = rng.standard_normal(int(redo.sum()))
            out[bone] = self.nodes(bone, w)
        return out


@functools.lru_cache(maxsize=1)
def train_shape_model() -> TrainShapeModel:
    """The shape model of all 20 training subjects (cached)."""
    return TrainShapeModel()


def _bspline_basis(t: np.ndarray) -> np.ndarray:
    """(4, n) uniform cubic B-spline weights of the local parameter t in [0, 1)."""
    return np.stack(
        [(1 - t) ** 3 / 6.0, (3 * t**3 - 6 * t**2 + 4) / 6.0, (-3 * t**3 + 3 * t**2 + 3 * t + 1) / 6.0, t**3 / 6.0]
    )


def bspline_warp(
    points: dict[str, np.ndarray], rng: np.random.Generator, sd_mm: float, spacing_mm: float = 50.0
) -> dict[str, np.ndarray]:
    """Displace every point set by one smooth random cubic B-spline field.

    The lattice covers all the points (so neighbouring bones move together); its
    coefficients are N(0, sd_mm) per axis, clipped at 0.4 x ``spacing_mm`` (a bound
    under which a cubic B-spline map stays one-to-one). Returns new arrays.
    """
    if sd_mm <= 0:
        return {k: v.copy() for k, v in points.items()}
    allp = np.concatenate(list(points.values()))
    lo = allp.min(axis=0) - 1e-6
    n = np.floor((allp.max(axis=0) - lo) / spacing_mm).astype(int) + 4  # cells + 3 support
    coef = np.clip(rng.normal(0.0, sd_mm, size=(*n, 3)), -0.4 * spacing_mm, 0.4 * spacing_mm)
    out = {}
    for k, p in points.items():
        u = (p - lo) / spacing_mm
        cell = np.floor(u).astype(int)
        b = [_bspline_basis(u[:, a] - cell[:, a]) for a in range(3)]  # 3 x (4, m)
        disp = np.zeros_like(p)
        for i in range(4):
            for j in range(4):
                for l_ in range(4):
                    w = b[0][i] * b[1][j] * b[2][l_]
                    disp += w[:, None] * coef[cell[:, 0] + i, cell[:, 1] + j, cell[:, 2] + l_]
        out[k] = p + disp
    return out


def scale_shape(points: dict[str, np.ndarray], factors: np.ndarray) -> dict[str, np.ndarray]:
    """Scale each point set about its own centroid by per-axis ``factors`` (3,)."""
    f = np.asarray(factors, dtype=np.float64).reshape(3)
    return {k: (p - p.mean(axis=0)) * f + p.mean(axis=0) for k, p in points.items()}


@functools.lru_cache(maxsize=2)
def _volume_range(subjects: tuple[int, ...]) -> dict[str, tuple[float, float]]:
    vols: dict[str, list[float]] = {}
    for s in subjects:
        for bone, (v, f) in llp26._raw_meshes(s, _CHECK_MM).items():
            vols.setdefault(bone, []).append(llp26.mesh_volume(v, f))
    return {k: (min(v), max(v)) for k, v in vols.items()}


@dataclass(frozen=True)
class ShapeCheck:
    """The verdict on one shape: ``ok`` and, when not, why."""

    ok: bool
    reason: str
    volumes_ml: dict[str, float]


def check_shape(shape: llp26.ShapeNodes, volume_slack: float = 0.35, parity_tol: float = 0.03) -> ShapeCheck:
    """Is ``shape`` a set of closed, self-consistent bones (module docstring)?

    ``volume_slack``: the enclosed volume may lie this share outside the training
    subjects' range; ``parity_tol``: the largest relative disagreement between the
    parity-voxelised and the signed mesh volume.
    """
    rng_ = _volume_range(llp26.LLP26_TRAIN)
    m = llp26._model()
    vols: dict[str, float] = {}
    for bone, mesh_name, elems in llp26.BONE_MESHES:
        nodes = llp26.shape_nodes(shape, mesh_name)
        if not np.all(np.isfinite(nodes)):
            return ShapeCheck(False, f"{bone}: non-finite nodes", vols)
        mesh = m.meshes[mesh_name]
        v, f = llp26.triangulate(mesh, nodes, llp26._resolution(mesh, nodes, _CHECK_MM, elems), elems)
        if not llp26.closed_manifold(f):
            return ShapeCheck(False, f"{bone}: not a closed oriented surface", vols)
        vol = llp26.mesh_volume(v, f)
        vols[bone] = round(vol / 1000.0, 2)
        lo, hi = rng_[bone]
        if not (1 - volume_slack) * lo <= vol <= (1 + volume_slack) * hi:
            return ShapeCheck(False, f"{bone}: volume {vol / 1000:.1f} ml outside {lo / 1000:.1f}-{hi / 1000:.1f} ml (+-{volume_slack:.0%})", vols)
        g_lo = v.min(axis=0) - 2.0
        shape_ = tuple(int(x) for x in np.ceil((v.max(axis=0) + 2.0 - g_lo) / _CHECK_VOXEL) + 1)
        grid = Grid(shape_, (_CHECK_VOXEL,) * 3, g_lo)
        box = (slice(0, shape_[0]), slice(0, shape_[1]), slice(0, shape_[2]))
        vox = float(llp26._inside(v, f, grid, box).sum()) * _CHECK_VOXEL**3
        if abs(vox - vol) > parity_tol * vol:
            return ShapeCheck(False, f"{bone}: self-intersecting (voxel volume {vox / 1000:.1f} vs mesh {vol / 1000:.1f} ml)", vols)
    return ShapeCheck(True, "ok", vols)


def sample_training_shape(
    seed: int, kind: str = "ssm", variation: ShapeVariation = ShapeVariation(), max_tries: int = 20
) -> tuple[llp26.ShapeNodes, dict[str, object]]:
    """One checked training shape drawn from ``seed``.

    ``kind``: 'ssm' (a shape-model sample) or 'subject:<id>' (a training subject),
    then warped and scaled by ``variation``. Draws again (up to ``max_tries``) when
    :func:`check_shape` rejects a draw. Returns the shape and its provenance.
    """
    subject = -1
    if kind != "ssm":
        if not kind.startswith("subject:"):
            raise ValueError(f"kind must be 'ssm' or 'subject:<id>', got {kind!r}")
        subject = int(kind.split(":", 1)[1])
        if llp26.subject_split(subject) != "train":
            raise ValueError(f"subject {subject} is held out; training shapes come from {llp26.LLP26_TRAIN}")
    rejected: list[str] = []
    for attempt in range(max_tries):
        rng = np.random.default_rng([int(seed), attempt, 17])
        if subject < 0:
            nodes = train_shape_model().sample(rng, variation.max_sd)
        else:
            nodes = {b: llp26.subject_nodes(subject, b) for b in MESHES}
        nodes = bspline_warp(nodes, rng, variation.warp_mm, variation.warp_spacing_mm)
        aspect = np.exp(np.clip(rng.normal(0.0, variation.aspect_sd, 3), -2 * variation.aspect_sd, 2 * variation.aspect_sd))
        size = rng.uniform(*variation.scale_range)
        factors = size * aspect
        nodes = scale_shape(nodes, factors)
        shape = llp26.ShapeNodes(f"{kind}-seed{int(seed)}-try{attempt}", nodes, subject)
        verdict = check_shape(shape)
        if verdict.ok:
            info = {
                "kind": kind,
                "seed": int(seed),
                "attempt": attempt,
                "rejected": rejected,
                "scale": [round(float(x), 4) for x in factors],
                "warp_mm": variation.warp_mm,
                "volumes_ml": verdict.volumes_ml,
            }
            return shape, info
        rejected.append(verdict.reason)
    raise RuntimeError(f"no valid training shape for seed {seed} ({kind}) in {max_tries} draws: {rejected[-3:]}")
