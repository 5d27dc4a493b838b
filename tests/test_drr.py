"""DRR renderer against closed forms (uniform box, sphere) and its own invariances."""

import threading

import numpy as np
import pytest

import kneereg
from conftest import box_chord, pixel_rays


def test_siddon_uniform_box_equals_mu_times_chord(projector, oblique_pose):
    mu = 0.021
    vol = kneereg.Volume(np.full((20, 15, 30), mu, np.float32), spacing=(2.0, 3.0, 1.5), origin=(-19.0, -20.0, -22.0))
    img = kneereg.render_drr(vol, oblique_pose, projector)
    lo = vol.origin - vol.spacing / 2
    hi = lo + vol.extent
    src, det = pixel_rays(oblique_pose, projector)
    want = mu * box_chord(src, det, lo, hi).reshape(projector.shape)
    assert (want > 0).sum() > 500
    np.testing.assert_allclose(img, want, rtol=1e-5, atol=1e-5)
    tri = kneereg.render_drr(vol, oblique_pose, projector, method="trilinear", step=0.5)
    np.testing.assert_allclose(tri, want, rtol=1e-5, atol=1e-5)


def test_sphere_within_discretization(projector):
    # 1 mm voxels, radius 25 mm: chord = 2 sqrt(r^2 - d^2), d = distance ray-centre
    n, r, mu = 64, 25.0, 0.02
    c = (np.arange(n) - (n - 1) / 2)
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    vol = kneereg.Volume((x**2 + y**2 + z**2 <= r**2).astype(np.float32) * mu, spacing=1.0)
    pose = kneereg.Pose.from_axis_angle([0.2, 0.4, -0.1], [3.0, 2.0, 700.0])
    src, det = pixel_rays(pose, projector)
    d = det - src
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # distance from the sphere centre (bone origin) to each ray
    along = -(src @ d.T)
    closest = src + along[:, None] * d
    dist = np.linalg.norm(closest, axis=1)
    want = (mu * 2 * np.sqrt(np.clip(r**2 - dist**2, 0, None))).reshape(projector.shape)
    for method in ("siddon", "trilinear", "slices", "slabs"):
        img = kneereg.render_drr(vol, pose, projector, method=method)
        inner = dist.reshape(projector.shape) < r - 2  # away from the staircase rim
        err = np.abs(img - want)[inner]
        # a voxelised surface sits within half a voxel diagonal (0.87 mm) of the true
        # one, so each chord is off by at most ~2 x 0.87 mm / cos(incidence)
        assert np.median(err / want[inner]) < 0.015, (method, np.median(err / want[inner]))
        assert err.max() < mu * 3.5, (method, err.max() / mu)
        # total "mass" in the image matches to discretization: sum of chords ~ volume
        assert abs(img.sum() / want.sum() - 1) < 0.02


def test_translation_and_rotation_consistency(projector, oblique_pose):
    rng = np.random.default_rng(0)
    data = rng.random((16, 20, 24), dtype=np.float32) * 0.03
    vol = kneereg.Volume(data, spacing=(1.5, 1.2, 1.0))
    # shifting the volume by delta in the bone frame == shifting the pose by R delta
    delta = np.array([3.0, -2.0, 5.0])
    moved = kneereg.Volume(data, vol.spacing, vol.origin + delta)
    shifted_pose = kneereg.Pose(oblique_pose.R, oblique_pose.t - oblique_pose.R @ delta)
    np.testing.assert_allclose(kneereg.render_drr(moved, shifted_pose, projector), kneereg.render_drr(vol, oblique_pose, projector), rtol=1e-4, atol=1e-5)
    # rotating the array 90 deg about axis 2 with the inverse rotation in the pose
    rot = np.ascontiguousarray(np.rot90(data, k=1, axes=(0, 1)))  # new[i, j] = old[j, n0-1-i]
    rvol = kneereg.Volume(rot, (vol.spacing[1], vol.spacing[0], vol.spacing[2]))
    # bone point of new voxel (i, j) equals Rz(90) applied to the old voxel's point
    Rz = np.array([[0.0, -1.0, 0], [1.0, 0, 0], [0, 0, 1.0]])
    pose2 = kneereg.Pose(oblique_pose.R @ Rz.T, oblique_pose.t)
    np.testing.assert_allclose(kneereg.render_drr(rvol, pose2, projector), kneereg.render_drr(vol, oblique_pose, projector), rtol=1e-4, atol=1e-5)


def test_empty_volume_and_missing_rays_are_zero(projector, oblique_pose):
    vol = kneereg.Volume(np.zeros((8, 8, 8), np.float32))
    assert not kneereg.render_drr(vol, oblique_pose, projector).any()
    ones = kneereg.Volume(np.ones((8, 8, 8), np.float32))
    far = kneereg.Pose(np.eye(3), [1000.0, 0.0, 700.0])
    assert not kneereg.render_drr(ones, far, projector).any()
    behind = kneereg.Pose(np.eye(3), [0.0, 0.0, -700.0])  # volume behind the source
    assert not kneereg.render_drr(ones, behind, projector).any()


def test_siddon_and_trilinear_agree_on_smooth_volume(projector, oblique_pose):
    c = np.linspace(-1, 1, 48)
    x, y, z = np.meshgrid(c, c, c, indexing="ij")
    data = (0.03 * np.exp(-((x - 0.1) ** 2 / 0.2 + y**2 / 0.3 + (z + 0.2) ** 2 / 0.15))).astype(np.float32)
    vol = kneereg.Volume(data, spacing=1.5)
    s = kneereg.render_drr(vol, oblique_pose, projector, method="siddon")
    t = kneereg.render_drr(vol, oblique_pose, projector, method="trilinear", step=0.25)
    # stated tolerance: 1.5% of the peak (piecewise-constant vs trilinear interpolant)
    assert np.abs(s - t).max() < 0.015 * s.max()


def test_batch_equals_singles_and_label_channels(projector):
    rng = np.random.default_rng(1)
    data = rng.random((12, 12, 12), dtype=np.float32)
    labels = rng.integers(0, 3, (12, 12, 12)).astype(np.uint8)
    vol = kneereg.Volume(data, 2.0)
    poses = [kneereg.Pose.canonical_view(a, 650.0) for a in (0.0, 45.0, 90.0)]
    batch = kneereg.render_drr(vol, poses, projector)
    assert batch.shape == (3, 64, 64) and batch.dtype == np.float32
    for p, img in zip(poses, batch):
        np.testing.assert_array_equal(img, kneereg.render_drr(vol, p, projector))
    per = kneereg.render_drr_labels(vol, labels, [1, 2], poses, projector)
    assert per.shape == (3, 2, 64, 64)
    masked = kneereg.Volume(np.where(labels == 2, data, 0).astype(np.float32), 2.0)
    np.testing.assert_allclose(per[:, 1], kneereg.render_drr(masked, poses, projector), rtol=1e-5, atol=1e-6)


def test_volume_is_not_copied():
    data = np.ones((4, 4, 4), np.float32)
    assert kneereg.Volume(data).data is data


def test_gil_is_released(projector):
    vol = kneereg.Volume(np.ones((160, 160, 160), np.float32) * 0.01)
    poses = [kneereg.Pose.canonical_view(a, 700.0) for a in range(12)]
    big = kneereg.Projector(shape=(256, 256))
    done = threading.Event()
    ticks = 0

    def work():
        kneereg.render_drr(vol, poses, big)
        done.set()

    t = threading.Thread(target=work)
    t.start()
    while not done.is_set():
        ticks += 1
    t.join()
    # with the GIL held for the whole render this loop could not run in between
    assert ticks > 1000


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: kneereg.Volume(np.ones((4, 4)), 1.0), "3-D"),
        (lambda: kneereg.Volume(np.ones((0, 4, 4)), 1.0), "non-empty"),
        (lambda: kneereg.Volume(np.full((2, 2, 2), np.nan), 1.0), "NaN"),
        (lambda: kneereg.Volume(np.ones((2, 2, 2)), (1.0, 0.0, 1.0)), "spacing"),
        (lambda: kneereg.Volume(np.ones((2, 2, 2), complex), 1.0), "dtype"),
        (lambda: kneereg.Projector(sdd=0), "sdd"),
        (lambda: kneereg.Projector(sdd=float("nan")), "sdd"),
        (lambda: kneereg.Projector(shape=(0, 4)), "shape"),
        (lambda: kneereg.Projector(pixel_spacing=(-1, 1)), "pixel_spacing"),
        (lambda: kneereg.Pose(np.diag([1.0, 1.0, 1.1]), [0, 0, 0]), "rotation"),
        (lambda: kneereg.Pose(np.diag([1.0, 1.0, -1.0]), [0, 0, 0]), "rotation"),
        (lambda: kneereg.Pose(np.eye(3), [0, np.inf, 0]), "finite"),
    ],
)
def test_bad_inputs_raise_value_error(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_bad_render_arguments(projector):
    vol = kneereg.Volume(np.ones((4, 4, 4), np.float32))
    pose = kneereg.Pose.canonical_view(0.0)
    with pytest.raises(ValueError, match="method"):
        kneereg.render_drr(vol, pose, projector, method="cubic")
    with pytest.raises(ValueError, match="step"):
        kneereg.render_drr(vol, pose, projector, method="trilinear", step=0.0)
    with pytest.raises(ValueError, match="pose"):
        kneereg.render_drr(vol, np.eye(3), projector)
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(ValueError, match="rotation"):
        kneereg.render_drr(vol, bad, projector)
    nan = np.eye(4)
    nan[0, 3] = np.nan
    with pytest.raises(ValueError, match="non-finite|NaN"):
        kneereg.render_drr(vol, nan, projector)
    with pytest.raises(ValueError, match="Volume"):
        kneereg.render_drr(np.ones((4, 4, 4), np.float32), pose, projector)
    # the compiled core itself rejects non-contiguous and NaN volumes
    from kneereg import _core

    with pytest.raises(ValueError, match="contiguous"):
        _core.render_drr(np.ones((4, 4, 8), np.float32)[:, :, ::2], (1.0,) * 3, (0.0,) * 3, pose.matrix[None], *projector.core_args())
    with pytest.raises(ValueError, match="non-finite"):
        _core.render_drr(np.full((4, 4, 4), np.nan, np.float32), (1.0,) * 3, (0.0,) * 3, pose.matrix[None], *projector.core_args())
    with pytest.raises(TypeError):
        _core.render_drr(np.ones((4, 4, 4), np.float64), (1.0,) * 3, (0.0,) * 3, pose.matrix[None], *projector.core_args())
    # the slab march needs its stack, of the volume's shape, and a step; no stack elsewhere
    args = (*vol.core_args(), pose.matrix[None], *projector.core_args())
    stack = vol.slab_stack(2.0)
    with pytest.raises(ValueError, match="slabs"):
        _core.render_drr(*args, method="slabs", step=2.0)
    with pytest.raises(ValueError, match="slabs"):
        _core.render_drr(*args, method="slabs", step=2.0, slabs=stack[:-1])  # not this volume's
    with pytest.raises(ValueError, match="slabs"):
        _core.render_drr(*args, method="slabs", step=3.0, slabs=stack)  # built for another step
    with pytest.raises(ValueError, match="slabs"):
        _core.render_drr(*args, method="slabs", step=2.0, slabs=stack.reshape(1, -1))
    with pytest.raises(ValueError, match="step"):
        _core.render_drr(*args, method="slabs", slabs=stack)
    with pytest.raises(ValueError, match="slabs"):
        _core.render_drr(*args, method="siddon", slabs=stack)
    for bad in (0.0, -1.0, float("nan"), True, "2"):
        with pytest.raises(ValueError, match="step"):
            kneereg.render_drr(vol, pose, projector, method="slabs", step=bad)


def test_the_slab_stack_is_built_once_and_is_the_exact_slab_mean():
    rng = np.random.default_rng(2)
    vol = kneereg.Volume(rng.random((6, 7, 9), dtype=np.float32), spacing=(1.0, 2.0, 0.5))
    stack = vol.slab_stack(2.0)  # planes per sample: 2, 1, 4
    assert stack.ndim == 1 and not stack.flags.writeable
    assert vol.slab_stack(2.1) is stack  # the same planes per sample: the cached stack
    assert vol.slab_stack() is stack  # default: 4 of the finest spacing, 2 mm here
    assert vol.slab_stack(4.0) is not stack  # 4, 2, 8 planes
    # independent check of the layout (per axis a copy of the planes 0, k, 2k, ... up to
    # the first at or past the last plane) and of each value: the mean over
    # [c - k/2, c + k/2], cut to the box [-0.5, n - 0.5], of the edge-clamped linear
    # interpolant along the axis, by a fine midpoint sum in numpy
    at = 0
    for axis, k in enumerate((2, 1, 4)):
        d = np.moveaxis(vol.data.astype(np.float64), axis, 0)
        n = d.shape[0]
        centres = np.arange(0, -(-(n - 1) // k) * k + 1, k)
        size = len(centres) * d[0].size
        shape = list(vol.shape)
        shape[axis] = len(centres)
        got = np.moveaxis(stack[at : at + size].reshape(shape), axis, 0)
        at += size
        for q, c in enumerate(centres):
            lo, hi = max(c - k / 2, -0.5), min(c + k / 2, n - 0.5)
            if hi <= lo:
                continue  # a plane no ray samples
            x = np.clip(lo + (np.arange(4000) + 0.5) / 4000 * (hi - lo), 0, n - 1)
            i0 = np.minimum(np.floor(x).astype(int), n - 2)
            f = (x - i0)[:, None, None]
            want = ((1 - f) * d[i0] + f * d[i0 + 1]).mean(0)
            np.testing.assert_allclose(got[q], want, rtol=1e-4, atol=1e-6, err_msg=f"axis {axis}, plane {c}")
    assert at == stack.size

def test_slab_shear_follows_the_rays_of_each_copy_in_index_units():
    vol = kneereg.Volume(np.zeros((4, 5, 6), np.float32), spacing=(1.0, 2.0, 0.5))
    # (0.3, 1, -0.2) mm is (0.3, 0.5, -0.4) index units: dominant along axis 1, whose
    # copy gets the slopes (0.6, -0.8) rounded to 1/64; no ray samples the other copies
    got = vol.slab_shear([0.3, 1.0, -0.2])
    assert got == ((0.0, 0.0), (round(0.6 * 64) / 64, round(-0.8 * 64) / 64), (0.0, 0.0))
    # a view between axes 0 and 1 (isotropic here): each copy the mean of its own rays,
    # whichever way along the axis they run
    iso = kneereg.Volume(np.zeros((4, 5, 6), np.float32))
    rays = [[1.0, 0.5, 0.25], [-1.0, -0.75, 0.25], [0.5, 1.0, 0.0]]
    assert iso.slab_shear(rays) == ((0.625, 0.0), (0.5, 0.0), (0.0, 0.0))
    assert vol.slab_shear([0.0, -3.0, 0.0]) == ((0.0, 0.0),) * 3
    assert vol.slab_shear(None) == ((0.0, 0.0),) * 3
    for bad in ([0, 0, 0], [1.0, np.nan, 0.0], [1.0, 2.0]):
        with pytest.raises(ValueError, match="rays"):
            vol.slab_shear(bad)
    # a view's rays: the principal ray first, then the detector's edge midpoints and corners
    proj = kneereg.Projector(shape=(32, 48))
    pose = kneereg.Pose.canonical_view(30.0, 700.0)
    d = kneereg.drr.view_directions(pose, proj)
    np.testing.assert_allclose(d[0] / np.linalg.norm(d[0]), pose.R.T @ [0.0, 0.0, 1.0], atol=1e-12)
    corner = proj.K @ (pose.R @ d[1])
    np.testing.assert_allclose(corner[:2] / corner[2], [-0.5, -0.5], atol=1e-9)
    # the stacks of the last SLAB_STACKS_KEPT shears are kept, the oldest dropped
    from kneereg.volume import SLAB_STACKS_KEPT

    views = [[0.1 * i, 1.0, 0.0] for i in range(SLAB_STACKS_KEPT + 1)]
    stacks = [vol.slab_stack(2.0, r) for r in views]
    assert all(vol.slab_stack(2.0, r) is st for r, st in zip(views[1:], stacks[1:]))
    assert vol.slab_stack(2.0, views[0]) is not stacks[0]
    np.testing.assert_array_equal(vol.slab_stack(2.0, views[0]), stacks[0])


def test_a_sheared_slab_stack_is_the_mean_along_its_tilted_line():
    # each value of copy a: the mean over its slab [c - k/2, c + k/2] (cut to the box) of
    # the piecewise-linear interpolation, between the slab's planes c + j, of the
    # trilinear interpolant at (plane c + j, in-plane position p + j * slopes), the
    # interpolant clamped at the grid's faces: by a fine midpoint sum in numpy
    from scipy.ndimage import map_coordinates

    rng = np.random.default_rng(4)
    vol = kneereg.Volume(rng.random((6, 7, 9), dtype=np.float32), spacing=(1.0, 2.0, 0.5))
    rays = [[0.9, 0.3, 0.2], [0.3, 1.0, -0.2], [0.1, 0.15, 0.4]]  # one dominant along each axis
    shear = vol.slab_shear(rays)
    assert all(t != (0.0, 0.0) for t in shear)
    stack = vol.slab_stack(2.0, rays)  # planes per sample: 2, 1, 4
    assert vol.slab_stack(2.0, np.array(rays) * 1.0001) is stack  # the same rounded shear: cached
    assert vol.slab_stack(2.0) is not stack
    d64 = vol.data.astype(np.float64)
    at = 0
    for axis, k in enumerate((2, 1, 4)):
        n = vol.shape[axis]
        others = [a for a in range(3) if a != axis]
        centres = np.arange(0, -(-(n - 1) // k) * k + 1, k)
        shape = list(vol.shape)
        shape[axis] = len(centres)
        size = int(np.prod(shape))
        got = np.moveaxis(stack[at : at + size].reshape(shape), axis, 0)
        at += size
        grid = np.meshgrid(*[np.arange(vol.shape[a], dtype=float) for a in others], indexing="ij")

        def on_line(c: float, j: int) -> np.ndarray:
            """The interpolant on plane c + j (clamped) at the in-plane grid moved by j * slopes."""
            coords = [None] * 3
            coords[axis] = np.full(grid[0].shape, float(np.clip(c + j, 0, n - 1)))
            for q, a in enumerate(others):
                coords[a] = np.clip(grid[q] + j * shear[axis][q], 0, vol.shape[a] - 1)
            return map_coordinates(d64, coords, order=1)

        for q, c in enumerate(centres):
            lo, hi = max(c - k / 2, -0.5), min(c + k / 2, n - 0.5)
            if hi <= lo:
                continue
            s = lo + (np.arange(2000) + 0.5) / 2000 * (hi - lo) - c
            j0 = np.floor(s).astype(int)
            planes = {j: on_line(c, j) for j in range(j0.min(), j0.max() + 2)}
            want = np.mean([(1 - (x - j)) * planes[j] + (x - j) * planes[j + 1] for x, j in zip(s, j0)], axis=0)
            np.testing.assert_allclose(got[q], want, rtol=1e-4, atol=1e-5, err_msg=f"axis {axis}, plane {c}")
    assert at == stack.size


def test_slabs_sheared_along_an_oblique_view_keep_their_accuracy():
    # a smooth block seen 30 deg off AP at 8 planes a sample: the stack sheared along the
    # view is several times closer to a fine trilinear march than the axis-aligned one
    # (measured ~5x), which render_drr picks by itself
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(8)
    vol = kneereg.Volume(gaussian_filter(rng.random((48, 48, 48)), 1.5).astype(np.float32) * 0.05, spacing=1.0)
    proj = kneereg.Projector(shape=(48, 48))
    pose = kneereg.Pose.canonical_view(30.0, 700.0)
    fine = kneereg.render_drr(vol, pose, proj, method="trilinear", step=0.1)
    err = lambda img: np.abs(img - fine).sum() / np.abs(fine).sum()
    sheared = kneereg.render_drr(vol, pose, proj, method="slabs", step=8.0)
    aligned = _core_slabs(vol, pose, proj, 8.0)
    assert err(sheared) * 3 < err(aligned), (err(sheared), err(aligned))
    # at AP the view's shear is none: the same stack and image as the axis-aligned one
    ap = kneereg.Pose.canonical_view(0.0, 700.0)
    np.testing.assert_array_equal(kneereg.render_drr(vol, ap, proj, method="slabs", step=8.0), _core_slabs(vol, ap, proj, 8.0))
    # a batch of both views renders each on its own stack
    both = kneereg.render_drr(vol, [pose, ap], proj, method="slabs", step=8.0)
    np.testing.assert_array_equal(both[0], sheared)
    # slab_rays: every pose on the stack of the given rays (a refinement's one per view)
    rays = kneereg.drr.view_directions(pose, proj)
    np.testing.assert_array_equal(kneereg.render_drr(vol, [pose, ap], proj, method="slabs", step=8.0, slab_rays=rays)[1],
                                  kneereg._core.render_drr(*vol.core_args(), ap.matrix[None], *proj.core_args(), method="slabs", step=8.0,
                                                           slabs=vol.slab_stack(8.0, rays))[0])
    with pytest.raises(ValueError, match="slab_rays"):
        kneereg.render_drr(vol, pose, proj, slab_rays=rays)


def _core_slabs(vol: kneereg.Volume, pose: kneereg.Pose, proj: kneereg.Projector, step: float) -> np.ndarray:
    """The slab march on the axis-aligned stack, through the core."""
    return kneereg._core.render_drr(*vol.core_args(), pose.matrix[None], *proj.core_args(), method="slabs", step=step, slabs=vol.slab_stack(step))[0]


def test_zero_padding_changes_nothing(projector, oblique_pose):
    # rays are clipped to the non-zero voxels' box: padding with air must not matter
    # (a zero rim first, so both volumes have the same trilinear interpolant -- without
    # it the outer half-voxel is edge-clamped in one and ramps in the other -- two voxels
    # wide, as a slab sheared along the view reaches a voxel sideways at one plane a sample)
    data = np.pad(np.random.default_rng(5).random((10, 12, 14), dtype=np.float32) * 0.03, 2)
    vol = kneereg.Volume(data, spacing=(1.5, 1.0, 2.0))
    padded = kneereg.Volume(np.pad(data, ((7, 3), (0, 9), (4, 4))), vol.spacing, vol.origin - np.array([7, 0, 4]) * vol.spacing)
    for method in ("siddon", "trilinear", "slices", "slabs"):
        # slices and slabs: every plane, the same lattice padded or not
        step = {"trilinear": 0.3, "slabs": 1.0}.get(method)
        a = kneereg.render_drr(vol, oblique_pose, projector, method=method, step=step)
        b = kneereg.render_drr(padded, oblique_pose, projector, method=method, step=step)
        tol = 2e-3 * a.max() if method == "trilinear" else 1e-5  # trilinear: sample positions shift
        np.testing.assert_allclose(b, a, atol=tol, rtol=0 if method == "trilinear" else 1e-4)


def test_a_pixel_mask_renders_only_its_pixels_bit_for_bit(projector, oblique_pose):
    # the masked pixels are the full render's exactly (also those left alone in their
    # ray packet), the others 0; the Jacobian likewise; a bad mask is named
    rng = np.random.default_rng(11)
    data = np.pad(rng.random((14, 12, 16), dtype=np.float32) * 0.03, 1)
    vol = kneereg.Volume(data, spacing=(1.5, 1.0, 2.0))
    mask = rng.random(projector.shape) < 0.3
    for method, step in (("siddon", None), ("trilinear", 0.5), ("slices", None), ("slabs", 2.0)):
        full = kneereg.render_drr(vol, oblique_pose, projector, method=method, step=step)
        part = kneereg.render_drr(vol, oblique_pose, projector, method=method, step=step, mask=mask)
        assert (full[mask] > 0).any()
        np.testing.assert_array_equal(part, np.where(mask, full, 0.0), err_msg=method)
    from kneereg.drr import render_drr_jacobian

    c = vol.origin + 0.5 * np.array(vol.shape) * vol.spacing
    jf = render_drr_jacobian(vol, oblique_pose, projector, c)
    jp = render_drr_jacobian(vol, oblique_pose, projector, c, mask=mask)
    np.testing.assert_array_equal(jp, np.where(mask, jf, 0.0))
    for bad, match in ((mask[:-1], "shape"), (mask.astype(np.uint8), "bool"), (mask.T[:, :-2], "shape")):
        with pytest.raises(ValueError, match=f"mask: expected .*{match}"):
            kneereg.render_drr(vol, oblique_pose, projector, mask=bad)
    from kneereg import _core

    with pytest.raises(ValueError, match="mask"):
        _core.render_drr(*vol.core_args(), oblique_pose.matrix[None], *projector.core_args(), mask=mask[:, :3])
