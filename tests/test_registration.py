"""Properties of :func:`voxlung.register` on problems with known answers.

Pairs come from :mod:`voxlung.cases.registration` (``fixed(X) = moving(X + u(X))``, so the
truth ``u`` is exact) and from the quick phantom. Volumes are 24–40³ to keep the suite fast.
"""

from __future__ import annotations

import numpy as np
import pytest

from voxlung.cases.registration import (
    sliding_blocks_pair,
    smooth_field_pair,
    textured_volume,
    translation_pair,
)
from voxlung.errors import InputError
from voxlung.grid import VoxelGrid
from voxlung.registration import PRESETS, register
from voxlung.registration import diagnostics as D


def _epe_vox(u, truth, spacing, sl=(slice(None),) * 3):
    """Endpoint error in voxels (each component divided by its spacing)."""
    return np.linalg.norm((u - truth) / np.asarray(spacing), axis=-1)[sl]


INNER = (slice(3, -3),) * 3


def test_zero_motion_gives_exactly_zero_flow():
    """Identical images: the linearised data term is b = 0 everywhere, so SOR started from
    u = 0 never moves: the flow is exactly zero (not merely small)."""
    img = textured_volume((24, 24, 24), seed=3)
    r = register(img, img.copy())
    assert np.array_equal(r.displacement, np.zeros_like(r.displacement))
    assert r.diagnostics["jacobian"]["folding_fraction"] == 0.0
    assert r.confidence.mean() > 0.8  # textured and perfectly matched


def test_constant_subvoxel_translation_is_recovered():
    """A constant (0.4, −0.3, 0.25) voxel shift is found to < 0.06 voxel (mean, interior)."""
    p = translation_pair((32, 32, 32), shift_mm=(0.4, -0.3, 0.25))
    r = register(p.fixed, p.moving, grid=p.grid)
    e = _epe_vox(r.displacement, p.truth, p.grid.spacing, INNER)
    assert e.mean() < 0.06, e.mean()
    mean_u = r.displacement[INNER].reshape(-1, 3).mean(0)
    assert np.max(np.abs(mean_u - [0.4, -0.3, 0.25])) < 0.03


def test_smooth_field_on_texture_mean_error_below_0p2_voxel():
    """The issue's acceptance bound: smooth field of 2 voxels peak, mean EPE < 0.2 voxel."""
    p = smooth_field_pair((40, 40, 40), amplitude_vox=2.0, seed=0)
    r = register(p.fixed, p.moving, grid=p.grid)
    e = _epe_vox(r.displacement, p.truth, p.grid.spacing)
    before = _epe_vox(np.zeros_like(p.truth), p.truth, p.grid.spacing)
    assert e.mean() < 0.2, e.mean()
    assert e.mean() < 0.15 * before.mean()


def test_anisotropic_spacing():
    """1 × 1 × 2.5 mm: the pyramid halves x, y first (spacing 2 × 2 × 2.5), then all axes, and
    the field (in mm) is still recovered to < 0.25 voxel mean in the interior."""
    p = smooth_field_pair((16, 40, 40), spacing=(1.0, 1.0, 2.5), amplitude_vox=2.0, seed=1)
    r = register(p.fixed, p.moving, grid=p.grid)
    shapes = [tuple(lv["shape_zyx"]) for lv in r.diagnostics["levels"]]
    assert (16, 20, 20) in shapes  # x, y halved, z kept
    e = _epe_vox(r.displacement, p.truth, p.grid.spacing, (slice(2, -2), slice(3, -3),
                                                            slice(3, -3)))
    assert e.mean() < 0.25, e.mean()


def test_float32_and_float64_agree():
    """The docstring's promise (~1e-4 mm), with margin: measured 2.2e-7 mm max (seed 2) and
    2.4e-7 mm (seed 3) on this pair, so bound at 1e-5 mm."""
    p = smooth_field_pair((24, 24, 24), seed=2)
    r32 = register(p.fixed, p.moving, grid=p.grid, dtype=np.float32)
    r64 = register(p.fixed.astype(np.float64), p.moving.astype(np.float64), grid=p.grid,
                   dtype=np.float64)
    assert r32.displacement.dtype == np.float32 and r64.displacement.dtype == np.float64
    assert np.max(np.abs(r32.displacement - r64.displacement)) < 1e-5  # mm


def test_sliding_interface_needs_mask_aware_regularisation():
    """Two blocks slide 1.5 voxel in opposite x directions. With the block as mask
    (separate smoothing) the error in the 6 slices at the interface stays < 0.2 voxel mean;
    one smoothness across the interface blurs the jump: > 3× worse there."""
    p = sliding_blocks_pair((32, 32, 32), shift_vox=1.5)
    band = np.zeros(p.grid.shape, bool)
    band[13:19] = True
    e_mask = _epe_vox(register(p.fixed, p.moving, grid=p.grid, mask=p.mask).displacement,
                      p.truth, p.grid.spacing)[band].mean()
    e_plain = _epe_vox(register(p.fixed, p.moving, grid=p.grid).displacement,
                       p.truth, p.grid.spacing)[band].mean()
    assert e_mask < 0.2, e_mask
    assert e_plain > 3 * e_mask, (e_plain, e_mask)


def test_robust_tv_model_recovers_field():
    p = smooth_field_pair((24, 24, 24), seed=4, amplitude_vox=1.5)
    r = register(p.fixed, p.moving, grid=p.grid, model="tv", warps=3, iterations=20)
    assert _epe_vox(r.displacement, p.truth, p.grid.spacing).mean() < 0.25


def test_textureless_image_is_finite_with_zero_confidence():
    """A constant image carries no information: refused. Nearly textureless (flat but for
    one small blob): finite, and zero confidence away from the blob."""
    flat = np.full((24, 24, 24), -700.0, np.float32)
    with pytest.raises(InputError, match="constant"):
        register(flat, flat + 0.0)
    flat[10:13, 10:13, 10:13] = -600.0
    r = register(flat, flat + 0.0)
    assert np.all(np.isfinite(r.displacement)) and np.all(np.isfinite(r.confidence))
    assert np.max(np.abs(r.displacement)) == 0.0
    assert r.confidence[:5].max() < 1e-3


def test_very_noisy_image_is_finite_with_low_confidence(rng):
    """Noise 5× the texture's full range: no NaN, bounded flow, and mean τ far below the
    clean pair's (measured 0.003 vs 0.52: τ's structure-tensor factor asks for texture in
    every direction, so even the clean smooth texture stays well below 1)."""
    p = smooth_field_pair((24, 24, 24), seed=5, amplitude_vox=1.0)
    clean = register(p.fixed, p.moving, grid=p.grid)
    noisy = register(p.fixed + rng.normal(0, 5, p.fixed.shape).astype(np.float32),
                     p.moving + rng.normal(0, 5, p.fixed.shape).astype(np.float32), grid=p.grid)
    assert np.all(np.isfinite(noisy.displacement)) and np.all(np.isfinite(noisy.confidence))
    assert np.max(np.abs(noisy.displacement)) < 24  # inside the box
    assert noisy.confidence.mean() < 0.35
    assert clean.confidence.mean() > 0.4
    assert noisy.confidence.mean() < 0.1 * clean.confidence.mean()


def test_oblique_direction_rotates_the_field_into_lps():
    """Same arrays on a lattice whose axes are permuted in LPS: the displacement must be the
    identity-grid one with its components rotated (the lattice→LPS rule of VoxelGrid), up to
    the flow's dependence on the order it sweeps the lattice in (at most 0.04 mm here, on
    the border). The flow is solved on the canonical lattice (issue 25: the same image in any
    axis order gets the same field), so it is exactly that of the reordered arrays on the
    identity grid, put back on the stored lattice."""
    p = translation_pair((24, 24, 24), shift_mm=(0.5, 0.0, 0.0))
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # i -> +y, j -> -x
    g_rot = VoxelGrid(p.grid.shape, p.grid.spacing, direction=R)
    u_id = register(p.fixed, p.moving, grid=p.grid).displacement
    u_rot = register(p.fixed, p.moving, grid=g_rot).displacement
    assert np.max(np.abs(u_rot - u_id @ R.T)) < 0.05
    o = g_rot.canonical()
    u_c = register(o.apply(p.fixed), o.apply(p.moving), grid=o.grid).displacement
    assert np.array_equal(o.undo(u_c), u_rot)
    assert abs(float(u_rot[INNER][..., 1].mean()) - 0.5) < 0.05


@pytest.mark.parametrize("what", ["shape", "spacing", "origin", "direction", "mask"])
def test_mismatched_inputs_raise_value_error(what):
    img = textured_volume((12, 12, 12))
    g = VoxelGrid(img.shape, 1.0)
    other = {"shape": (np.zeros((12, 12, 13), np.float32), VoxelGrid((12, 12, 13), 1.0)),
             "spacing": (img, VoxelGrid(img.shape, (1.0, 1.0, 2.0))),
             "origin": (img, VoxelGrid(img.shape, 1.0, origin=(0.0, 5.0, 0.0))),
             "direction": (img, VoxelGrid(img.shape, 1.0, direction=np.diag([1.0, -1.0, -1.0]))),
             "mask": (img, g)}[what]
    with pytest.raises(ValueError):
        if what == "mask":
            register((img, g), other, mask=np.ones((12, 12, 11), bool))
        else:
            register((img, g), other)


@pytest.mark.parametrize("kw", [{"preset": "slow"}, {"alpha": -1.0}, {"model": "l7"},
                                {"omega": 2.5}, {"sliding": True}, {"dtype": np.int16},
                                {"edge_data": 1.5}, {"edge_data": float("nan")},
                                {"ct_alpha": 0.0}, {"ct_alpha_finest": 0.0},
                                {"mask_ring": -1}, {"ring_data": 1.5},
                                {"ring_eps": float("nan")}, {"density_sigma_mm": 0.0}])
def test_bad_options_raise_value_error(kw):
    img = textured_volume((12, 12, 12))
    with pytest.raises(ValueError):
        register(img, img, **kw)


def _sweep_work(r) -> int:
    """Voxel updates the run did: Σ over the levels it solved of voxels × warps × sweeps
    (a machine-independent cost, instead of wall-clock time)."""
    o = r.options
    return int(sum(np.prod(lv["shape_zyx"]) for lv in r.diagnostics["levels"])
               * o["warps"] * o["iterations"])


def test_presets_trade_time_for_accuracy_in_the_stated_direction():
    """On one smooth synthetic pair, fast → default → accurate do strictly more work; fast is
    clearly less accurate and accurate is no worse than default (measured mean EPE 0.37,
    0.207, 0.207 mm). Accurate's extra warps pay off where motion is large and unusual: its
    ordering on realistic motion is checked on the evaluation set
    (tests/test_registration_eval.py)."""
    p = smooth_field_pair((32, 32, 32), amplitude_vox=2.0, seed=0)
    work, err = {}, {}
    for name in ("fast", "default", "accurate"):
        r = register(p.fixed, p.moving, grid=p.grid, preset=name)
        work[name] = _sweep_work(r)
        err[name] = float(np.linalg.norm(r.displacement - p.truth, axis=-1).mean())
    assert work["fast"] < work["default"] < work["accurate"], work
    assert err["fast"] > 1.3 * err["default"], err
    assert err["accurate"] <= 1.02 * err["default"], err
    assert PRESETS["fast"].finest_level > PRESETS["default"].finest_level


def test_compartment_edge_is_one_face_layer_on_each_side_of_the_boundary():
    """A cube of side n inside the grid: its inner boundary layer holds n³ − (n − 2)³ voxels
    and the face-neighbour layer outside it 6 n² (no edges or corners: 6-connectivity)."""
    from voxlung.registration._optical_flow import compartment_edge

    n = 6
    labels = np.zeros((12, 13, 14), np.uint8)
    labels[3:3 + n, 4:4 + n, 2:2 + n] = 1
    edge = compartment_edge(labels)
    inside = labels.astype(bool)
    assert int((edge & inside).sum()) == n**3 - (n - 2) ** 3
    assert int((edge & ~inside).sum()) == 6 * n * n
    assert not compartment_edge(np.ones((4, 4, 4), np.uint8)).any()


def test_edge_data_acts_only_on_the_compartment_boundary_of_ct_images():
    """``edge_data`` reweights the data term only where the mask's boundary is: on a synthetic
    [0, 1] texture (not CT) it is not applied (the lung-CT terms' rule), and on CT-scaled
    images without sliding there is no boundary, so the field is bit-identical either way;
    with sliding on CT it changes the flow."""
    p = smooth_field_pair((24, 24, 24), amplitude_vox=1.5, seed=3)
    mask = np.zeros(p.grid.shape, bool)
    mask[4:20, 4:20, 4:20] = True
    a = register(p.fixed, p.moving, grid=p.grid, mask=mask, preset="fast", edge_data=1.0)
    b = register(p.fixed, p.moving, grid=p.grid, mask=mask, preset="fast", edge_data=0.0)
    assert np.array_equal(a.displacement, b.displacement)
    assert b.diagnostics["hu_terms"]["edge_data"] == 1.0
    F, M = p.fixed * 1100.0 - 1000.0, p.moving * 1100.0 - 1000.0  # air to tissue, HU
    F[..., :3] = M[..., :3] = -1000.0  # a slab of air outside the body
    kw = dict(grid=p.grid, preset="fast", normalize="hu")
    a = register(F, M, mask=mask, sliding=False, edge_data=1.0, **kw)
    b = register(F, M, mask=mask, sliding=False, edge_data=0.0, **kw)
    assert np.array_equal(a.displacement, b.displacement)
    a = register(F, M, mask=mask, edge_data=1.0, **kw)
    b = register(F, M, mask=mask, edge_data=0.0, **kw)
    assert b.diagnostics["hu_terms"]["edge_data"] == 0.0
    assert not np.array_equal(a.displacement, b.displacement)


def test_dilate_labels_grows_the_lung_by_one_face_layer():
    """One step of growth adds the 6 n² face neighbours of an n-cube (6-connectivity) and
    reports exactly them as the ring; no growth, an empty or a full volume change nothing."""
    from voxlung.registration._optical_flow import dilate_labels

    n = 5
    labels = np.zeros((11, 12, 13), np.uint8)
    labels[3:3 + n, 4:4 + n, 2:2 + n] = 1
    grown, ring = dilate_labels(labels, 1)
    assert int(ring.sum()) == 6 * n * n
    assert np.array_equal(grown.astype(bool), labels.astype(bool) | ring)
    assert not (ring & labels.astype(bool)).any()
    for lab, k in ((labels, 0), (np.zeros_like(labels), 1), (np.ones_like(labels), 1)):
        same, r = dilate_labels(lab, k)
        assert np.array_equal(same, lab) and not r.any()


def test_wide_density_window_on_the_half_lattice_matches_the_direct_filter():
    """The 24 mm density window is smoothed on the 2×-coarsened lattice
    (:func:`~voxlung.registration._optical_flow._gaussian_half`): against the direct
    Gaussian of a smooth random texture (σ = 6 voxels, odd shape) the difference is 2.4 % of
    the filtered field's range inside (12 % at a corner, where the border block is
    clamped); numerator and denominator of the ratio share it, so the ratio follows a
    smooth density change to 1 %."""
    from scipy import ndimage

    from voxlung.registration._optical_flow import _gaussian_half, local_density_ratio

    rng = np.random.default_rng(4)
    a = ndimage.gaussian_filter(rng.random((41, 36, 47)), 2.0).astype(np.float32)
    sig = np.array([6.0, 6.2, 6.1])
    (half,) = _gaussian_half((a,), sig)
    full = ndimage.gaussian_filter(a, sig, mode="nearest")
    assert half.shape == a.shape and half.dtype == a.dtype
    span = full.max() - full.min()
    diff = np.abs(half - full)
    assert diff[3:-3, 3:-3, 3:-3].max() < 0.04 * span
    assert diff.max() < 0.2 * span
    g = VoxelGrid(a.shape, (4.0, 4.0, 4.0))
    F = (0.2 + 0.2 * a).astype(np.float32)
    z = np.arange(a.shape[0])[:, None, None] / a.shape[0]
    J = (1.0 + 0.2 * z).astype(np.float32)  # the moving lung less dense towards the top
    Mw = F / J
    valid = np.ones(a.shape, np.uint8)
    region = np.ones(a.shape, bool)
    c = local_density_ratio(F, Mw, valid, region, g, sigma_mm=24.0)
    inner = (slice(8, -8),) * 3
    assert np.abs(c[inner] / np.broadcast_to(J, a.shape)[inner] - 1.0).max() < 0.01


def test_finest_level_ring_acts_only_with_sliding_on_ct_images():
    """The grown mask and its ring (``mask_ring``, ``ring_data``, ``ring_eps``) act only on
    the finest level of CT images with sliding: without sliding the field is bit-identical
    with and without them; with sliding each of them changes the flow, and the diagnostics
    say what ran."""
    p = smooth_field_pair((24, 24, 24), amplitude_vox=1.5, seed=3)
    mask = np.zeros(p.grid.shape, bool)
    mask[4:20, 4:20, 4:20] = True
    F, M = p.fixed * 1100.0 - 1000.0, p.moving * 1100.0 - 1000.0
    F[..., :3] = M[..., :3] = -1000.0
    kw = dict(grid=p.grid, preset="default", normalize="hu", levels=2, warps=2,
              diagnostics=False)
    off = dict(mask_ring=0)
    a = register(F, M, mask=mask, sliding=False, **kw)
    b = register(F, M, mask=mask, sliding=False, **off, **kw)
    assert np.array_equal(a.displacement, b.displacement)
    assert a.diagnostics["hu_terms"]["mask_ring"] == 0
    on = register(F, M, mask=mask, **kw)
    assert on.diagnostics["hu_terms"]["mask_ring"] == 1
    for change in (off, {"ring_data": 0.0}, {"ring_eps": 0.0}):
        other = register(F, M, mask=mask, **change, **kw)
        assert not np.array_equal(on.displacement, other.displacement), change
    # an explicit ct_alpha holds on every level unless ct_alpha_finest is given too
    one = register(F, M, mask=mask, ct_alpha=0.004, **kw).diagnostics["hu_terms"]
    two = register(F, M, mask=mask, ct_alpha=0.004, ct_alpha_finest=0.002,
                   **kw).diagnostics["hu_terms"]
    assert (one["alpha"], one["alpha_finest"]) == (0.004, 0.004)
    assert (two["alpha"], two["alpha_finest"]) == (0.004, 0.002)


# ------------------------------------------------------------------ diagnostics
def test_landmark_error_of_the_truth_field_is_zero():
    p = smooth_field_pair((20, 20, 20), seed=6)
    rng = np.random.default_rng(0)
    idx = rng.uniform(2, 17, size=(30, 3))
    X = p.grid.world_from_index(idx)
    Y = X + D.sample_field(p.truth, p.grid, X)
    le = D.landmark_error(p.truth, p.grid, X, Y)
    assert le["magnitude"]["max"] < 1e-9 and le["n"] == 30 and not le["snapped"]
    assert le["before"]["magnitude"]["mean"] > 0.3
    snapped = D.landmark_error(p.truth, p.grid, X, Y, snap=True)
    assert snapped["snapped"] and snapped["magnitude"]["max"] <= np.sqrt(3) * 1.5
    assert set(le["per_direction"]) == {"LR", "AP", "SI"}


def test_inverse_consistency_of_opposite_translations_is_zero():
    g = VoxelGrid((10, 10, 10), 1.0)
    u = np.broadcast_to([0.3, -0.2, 0.1], g.shape + (3,)).astype(np.float32)
    ic = D.inverse_consistency(u, -u, g)
    assert ic["max"] < 1e-6
    assert D.inverse_consistency(u, u, g)["mean"] > 0.5


def test_register_reports_inverse_consistency_and_landmarks():
    p = smooth_field_pair((24, 24, 24), seed=7, amplitude_vox=1.0)
    X = p.grid.world_from_index(np.array([[8.0, 9.0, 10.0], [12.0, 14.0, 11.0]]))
    Y = X + D.sample_field(p.truth, p.grid, X)
    r = register(p.fixed, p.moving, grid=p.grid, inverse_consistency=True,
                 fixed_landmarks=X, moving_landmarks=Y)
    d = r.diagnostics
    assert d["inverse_consistency"]["mean"] < 0.3
    assert d["landmarks"]["unsnapped"]["magnitude"]["mean"] < 0.3
    assert d["landmarks"]["snapped"]["snapped"] is True
    assert d["residual_after"]["rms"] < d["residual_before"]["rms"]
    import json

    json.dumps(r.report())  # JSON-ready


def test_noise_sigma_estimates_white_noise(rng):
    a = rng.normal(0, 2.0, (30, 30, 30))
    assert abs(D.noise_sigma(a) - 2.0) < 0.1


# ------------------------------------------------------------------ phantom
@pytest.fixture(scope="module")
def quick_phantom():
    from voxlung.phantom import make_phantom

    return make_phantom("quick", seed=0)


def test_quick_phantom_pair_inside_the_lungs(quick_phantom):
    """End-exhale → end-inhale of the quick phantom (up to ~16 mm SI, sliding at the pleura):
    inside the lungs the mean endpoint error is < 1 mm (2.5 mm voxels), 4× below no
    registration, and mask-aware sliding helps; landmarks likewise; folding < 0.1 %."""
    ph = quick_phantom
    ref, tgt = ph.reference_phase, 0
    lungs = ph.masks["lungs"]
    U = ph.displacement(tgt)
    F, M = (ph.ct[ref], ph.grid), (ph.ct[tgt], ph.grid)
    r = register(F, M, mask=lungs, fixed_landmarks=ph.landmarks[ref],
                 moving_landmarks=ph.landmarks[tgt])
    e = D.endpoint_error(r.displacement, U, lungs)
    e0 = D.endpoint_error(np.zeros_like(U), U, lungs)
    assert e["mean"] < 1.0 and e["mean"] < 0.25 * e0["mean"], (e, e0)
    lm = r.diagnostics["landmarks"]["unsnapped"]["magnitude"]
    assert lm["mean"] < 1.0, lm
    assert r.diagnostics["jacobian"]["folding_fraction"] < 1e-3
    plain = register(F, M)
    assert D.endpoint_error(plain.displacement, U, lungs)["mean"] > 1.3 * e["mean"]


def test_ct_alpha_is_the_presets_alpha_on_ct_and_an_explicit_alpha_wins():
    """The presets smooth CT (density scale) with ``ct_alpha`` and other images with
    ``alpha``; an explicit ``alpha`` holds on both."""
    p = smooth_field_pair((16, 16, 16), amplitude_vox=1.0, seed=1)
    F, M = p.fixed * 1100.0 - 1000.0, p.moving * 1100.0 - 1000.0
    F[..., :3] = M[..., :3] = -1000.0
    kw = dict(grid=p.grid, preset="fast")
    used = {
        "other": register(p.fixed, p.moving, **kw).diagnostics["hu_terms"]["alpha"],
        "ct": register(F, M, normalize="hu", **kw).diagnostics["hu_terms"]["alpha"],
        "ct explicit": register(F, M, normalize="hu", alpha=0.03,
                                **kw).diagnostics["hu_terms"]["alpha"],
        "ct both": register(F, M, normalize="hu", alpha=0.03, ct_alpha=0.001,
                            **kw).diagnostics["hu_terms"]["alpha"]}
    assert used == {"other": PRESETS["fast"].alpha, "ct": PRESETS["fast"].ct_alpha,
                    "ct explicit": 0.03, "ct both": 0.001}, used
    assert PRESETS["fast"].ct_alpha < PRESETS["fast"].alpha
