"""Orientation invariance (issue 25, item 5): the same image stored with permuted and flipped
axes (a valid ITK direction matrix, the same voxels at the same world positions) gives every
command the same physical answer.

The permuted copies are made here by hand, independently of :meth:`VoxelGrid.reorder`:
stored array axes ``(x, z, y)`` of the standard ``[z, y, x]`` array, the first and last
run backwards, direction, spacing and origin changed to match (a right-handed direction).
Each command runs on the standard files and on the permuted files of the tiny (5 mm)
phantom, and the answers are compared at the same world points. Because every command works
on the canonical lattice (:meth:`VoxelGrid.canonical`), the two runs do the same arithmetic:
the tolerances are tight (1e-9 relative, or exact equality for labels and decisions).
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from voxlung.cli import main
from voxlung.grid import VoxelGrid

#: stored array axis a of the permuted copy = standard array axis _AXES[a], reversed where
#: _FLIPS[a]
_AXES = (2, 0, 1)
_FLIPS = (True, False, True)
RTOL = 1e-9


def _permuted(array: np.ndarray) -> np.ndarray:
    out = np.transpose(array, _AXES + tuple(range(3, array.ndim)))
    return np.ascontiguousarray(out[tuple(slice(None, None, -1) if f else slice(None)
                                          for f in _FLIPS)])


def _permuted_grid(grid: VoxelGrid) -> VoxelGrid:
    """The grid of :func:`_permuted` arrays: lattice axis l (ITK order) of the copy is array
    axis 2 - l, i.e. standard array axis _AXES[2 - l], i.e. standard lattice axis
    2 - _AXES[2 - l]."""
    cols, spacing, first = [], [], np.zeros(3)
    for lat in range(3):
        a = 2 - lat
        src = 2 - _AXES[a]
        sign = -1.0 if _FLIPS[a] else 1.0
        cols.append(sign * grid.direction[:, src])
        spacing.append(grid.spacing[src])
        if _FLIPS[a]:
            first[src] = grid.shape[2 - src] - 1
    shape = tuple(grid.shape[a] for a in _AXES)
    return VoxelGrid(shape, spacing, grid.world_from_index(first), np.stack(cols, axis=1))


def test_the_permuted_copy_is_the_same_image():
    """The test's own construction: every voxel keeps its world position."""
    g = VoxelGrid((4, 5, 6), (1.0, 2.0, 3.0), (10.0, -20.0, 5.0))
    p = _permuted_grid(g)
    assert not np.allclose(p.direction, np.eye(3)) and np.isclose(np.linalg.det(p.direction), 1)
    assert np.allclose(p.voxel_centres(), _permuted(g.voxel_centres()))


# ------------------------------------------------------------------ the grid helpers
@pytest.mark.parametrize("axes, flips", [(a, f) for a in itertools.permutations(range(3))
                                         for f in itertools.product((False, True), repeat=3)])
def test_canonical_undoes_every_axis_order(axes, flips):
    """All 48 signed permutations: the canonical lattice of a reordered grid is the standard
    grid (identity direction), the arrays come back exactly, vectors keep their components."""
    g = VoxelGrid((3, 4, 5), (1.0, 2.0, 3.0), (10.0, -20.0, 5.0))
    a = np.arange(g.size, dtype=np.float64).reshape(g.shape)
    v = np.random.default_rng(0).normal(size=g.shape + (3,))
    r = g.reorder(axes, flips)
    assert np.allclose(r.grid.voxel_centres(), r.apply(g.voxel_centres()))
    c = r.grid.canonical()
    assert c.grid == g and np.array_equal(c.grid.direction, np.eye(3))
    assert r.grid.axis_aligned
    assert np.array_equal(c.apply(r.apply(a)), a) and np.array_equal(c.apply(r.apply(v)), v)
    assert np.array_equal(c.undo(c.apply(r.apply(a))), r.apply(a))
    assert c.grid.node_grid() == r.grid.node_grid().canonical().grid


def test_canonical_of_an_oblique_grid_keeps_the_voxels_and_the_residual_tilt():
    t = 0.2
    R = np.array([[np.cos(t), -np.sin(t), 0.0], [np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 1.0]])
    g = VoxelGrid((3, 4, 5), (1.0, 2.0, 3.0), (1.0, 2.0, 3.0), R)
    r = g.reorder((1, 2, 0), (False, True, True))
    c = r.grid.canonical()
    assert not r.grid.axis_aligned
    assert c.grid == g  # the nearest axis order is the one it was stored from
    assert np.allclose(c.grid.voxel_centres(), c.apply(r.grid.voxel_centres()))


def test_scene_numbers_measure_the_height_along_si_in_any_axis_order():
    """The lung height of the effect decisions was read off array axis 0 × the z spacing."""
    import dataclasses

    from voxlung.pipeline.problems import ellipsoid_lungs, scene_numbers
    from voxlung.scene import parse_scene

    m = ellipsoid_lungs((12, 10, 14), (4.0, 5.0, 6.0))
    scene = parse_scene({"material": {"E": 1000.0, "density": 250.0},
                         "loading": {"calibrate": "volume", "target_volume_ml": 50}})
    order = _permuted_grid(m.grid)
    pm = dataclasses.replace(
        m, grid=order, masks={k: _permuted(v) for k, v in m.masks.items()},
        E=_permuted(m.E), density=_permuted(m.density), ct=_permuted(m.ct),
        truth_E=_permuted(m.truth_E), truth_density=_permuted(m.truth_density))
    a, b = scene_numbers(scene, m), scene_numbers(scene, pm)
    assert a == b, (a, b)


# ------------------------------------------------------------------ the commands
@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    """The tiny phantom's reference and inhale CT, labels, regions and a displacement field,
    written in standard order (``std/``) and permuted (``perm/``), with a scene per copy."""
    from voxlung.grid import LabelMap
    from voxlung.io import write_image, write_labels
    from voxlung.phantom import make_phantom

    ph = make_phantom("tiny", seed=0)
    ref, inh = ph.reference_phase, 0
    u = ph.displacement(inh) - ph.displacement(ref)
    lung = ph.masks["lungs"]
    root = tmp_path_factory.mktemp("orientation")
    for tag, f, g in (("std", lambda a: np.asarray(a), ph.grid),
                      ("perm", _permuted, _permuted_grid(ph.grid))):
        d = root / tag
        d.mkdir()
        for name, p in (("ref", ref), ("inh", inh)):
            write_image(d / f"{name}.nii.gz", f(np.rint(ph.ct[p]).astype(np.int16)), g)
        write_labels(d / "labels.nii.gz", LabelMap(f(ph.labels.array), g, ph.labels.names))
        write_labels(d / "regions.nii.gz", LabelMap(f(ph.regions.array), g, ph.regions.names))
        write_image(d / "lungs.nii.gz", f(lung.astype(np.uint8)), g)
        write_image(d / "anchors.nii.gz", f((ph.masks["apex"] | ph.masks["hilum"])
                                            & lung).astype(np.uint8), g)
        write_image(d / "u.nii.gz", f(np.where(lung[..., None], u, 0.0)), g)
        lv = [ph.labels.names["lung_left"], ph.labels.names["lung_right"]]
        (d / "auto.toml").write_text(_SCENE_AUTO, encoding="utf-8")
        (d / "run.toml").write_text(_SCENE_RUN.format(lv=lv), encoding="utf-8")
    return root, ph


_SCENE_AUTO = """\
[volume]
source = "ct"
ct = "ref.nii.gz"
[material]
E = "hu-rule"
density = "hu"
[loading]
calibrate = "volume"
target_volume_ml = 300
"""

_SCENE_RUN = """\
[volume]
source = "ct"
ct = "ref.nii.gz"
[labels]
source = "file"
file = "labels.nii.gz"
lung_values = {lv}
regions_file = "regions.nii.gz"
[material]
E = "hu-rule"
density = 250.0
[loading]
calibrate = "volume"
target_volume_ml = 300
[effects]
gravity = false
nonlinear_geometry = false
[output]
fields = false
movie = false
"""


def _on_std(path, std_grid: VoxelGrid, *, vector: bool = False) -> np.ndarray:
    """An image file resampled, exactly, onto the standard lattice by world position."""
    from voxlung.io import read_image

    arr, g = read_image(path)
    idx = np.rint(g.index_from_world(std_grid.voxel_centres())).astype(int)  # (z,y,x,3) i,j,k
    assert np.allclose(g.world_from_index(idx), std_grid.voxel_centres())
    out = arr[idx[..., 2], idx[..., 1], idx[..., 0]]
    assert out.shape == std_grid.shape + ((3,) if vector else ())
    return out


def test_segment_gives_the_same_lungs_for_permuted_axes(stored, tmp_path, capsys):
    """Issue 25: left 1393 / right 1630 mL on permuted axes vs 2407 / 2973 in standard order
    (POPI); on the tiny phantom 1056 / 1300 vs 1047 / 1313 mL before the fix."""
    root, ph = stored
    lines = {}
    for tag in ("std", "perm"):
        assert main(["segment", str(root / tag / "ref.nii.gz"),
                     "--out", str(tmp_path / f"{tag}.nii.gz")]) == 0
        lines[tag] = capsys.readouterr().out.split(";")[0]
    assert lines["std"] == lines["perm"]
    for suffix in ("", "_regions"):
        a = _on_std(tmp_path / f"std{suffix}.nii.gz", ph.grid)
        b = _on_std(tmp_path / f"perm{suffix}.nii.gz", ph.grid)
        assert np.array_equal(a, b), suffix
    # written on the CT's own (permuted) lattice, voxel for voxel
    from voxlung.io import read_image

    _, g_ct = read_image(root / "perm" / "ref.nii.gz")
    _, g_lab = read_image(tmp_path / "perm.nii.gz")
    assert g_lab == g_ct


def _effects(path, capsys) -> str:
    assert main(["effects", str(path)]) == 0
    out = capsys.readouterr().out
    return out.split(":", 1)[1]  # without the scene's name line prefix


@pytest.mark.parametrize("scene", ["auto.toml", "run.toml"])
def test_effects_decide_alike_for_permuted_axes(stored, capsys, scene):
    """Issue 25: a different inertia decision for the same CT stored with permuted axes (the
    lung height was array axis 0 × the z spacing: 210 instead of 180 mm here). Every number
    and every decision line must be the same (auto: segmented lungs; run: label files)."""
    root, _ = stored
    assert _effects(root / "std" / scene, capsys) == _effects(root / "perm" / scene, capsys)


def _close(a, b, path=""):
    """Nested JSON values equal: numbers within RTOL, the rest exactly."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert np.isclose(a, b, rtol=RTOL, atol=1e-12), (path, a, b)
    else:
        assert a == b, (path, a, b)


_NOT_PHYSICAL = ("seconds", "wall", "path", "file", "created", "version", "grid", "scene",
                 "out", "host", "timing")


def _physical(d):
    """A report without its timings (keys ``*_s``), paths and lattice description."""
    if isinstance(d, dict):
        return {k: _physical(v) for k, v in d.items()
                if not (k.endswith("_s") or any(w in k.lower() for w in _NOT_PHYSICAL))}
    if isinstance(d, list):
        return [_physical(v) for v in d]
    return d


def test_run_reports_the_same_breath_for_permuted_axes(stored, tmp_path, capsys):
    """The run's headline numbers (tidal volume, compliance, peak and base motion, strains,
    effects) and the peak displacement field at the same world points agree for the CT and
    labels stored with permuted axes."""
    root, ph = stored
    docs = {}
    for tag in ("std", "perm"):
        out = tmp_path / tag
        assert main(["run", str(root / tag / "run.toml"), "--out", str(out)]) == 0
        docs[tag] = json.loads((out / "report.json").read_text(encoding="utf-8"))
    capsys.readouterr()
    a, b = _physical(docs["std"]), _physical(docs["perm"])
    assert a["calibration"]["tidal_volume_ml"] > 0 and a["results"]["peak_displacement_mm"] > 0
    _close(a, b)
    ua = _on_std(tmp_path / "std" / "displacement_peak.nii.gz", ph.grid, vector=True)
    ub = _on_std(tmp_path / "perm" / "displacement_peak.nii.gz", ph.grid, vector=True)
    assert np.allclose(ua, ub, rtol=RTOL, atol=1e-9 * np.abs(ua).max())


def test_register_gives_the_same_field_for_permuted_axes(stored, tmp_path, capsys):
    """The displacement field at the same world points, the confidence and the reported
    numbers (Jacobian, residuals, τ) agree; the field is written on the fixed image's own
    (permuted) lattice."""
    root, ph = stored
    reports = {}
    for tag in ("std", "perm"):
        d = root / tag
        assert main(["register", str(d / "ref.nii.gz"), str(d / "inh.nii.gz"),
                     "-o", str(tmp_path / f"{tag}_u.nii.gz"), "--mask", str(d / "lungs.nii.gz"),
                     "--confidence", str(tmp_path / f"{tag}_tau.nii.gz"),
                     "--preset", "fast", "--levels", "2", "--warps", "1", "--iterations", "10",
                     "--json", str(tmp_path / f"{tag}.json")]) == 0
        reports[tag] = json.loads((tmp_path / f"{tag}.json").read_text(encoding="utf-8"))
    capsys.readouterr()
    ua = _on_std(tmp_path / "std_u.nii.gz", ph.grid, vector=True)
    ub = _on_std(tmp_path / "perm_u.nii.gz", ph.grid, vector=True)
    assert np.abs(ua).max() > 0.5  # it registered something
    assert np.allclose(ua, ub, rtol=RTOL, atol=1e-9 * np.abs(ua).max())
    ta = _on_std(tmp_path / "std_tau.nii.gz", ph.grid)
    tb = _on_std(tmp_path / "perm_tau.nii.gz", ph.grid)
    assert np.allclose(ta, tb, rtol=RTOL, atol=1e-7)
    _close(_physical(reports["std"]["diagnostics"]), _physical(reports["perm"]["diagnostics"]))
    from voxlung.io import read_image

    _, g_fixed = read_image(root / "perm" / "ref.nii.gz")
    _, g_u = read_image(tmp_path / "perm_u.nii.gz")
    assert g_u == g_fixed


@pytest.fixture(scope="module")
def small_lungs(tmp_path_factory):
    """Two ellipsoid lungs on a 10 mm lattice (a few hundred voxels) with an inflating
    displacement field, standard and permuted: the inverse in seconds."""
    from voxlung.io import write_image
    from voxlung.pipeline.problems import ellipsoid_lungs

    m = ellipsoid_lungs((12, 10, 14), (10.0, 10.0, 10.0))
    X = m.grid.voxel_centres()
    lungs = m.lungs
    u = np.where(lungs[..., None], 0.02 * X * np.array([1.0, 0.5, 1.5]), 0.0)
    labels = np.where(m.masks["lung_left"], 1, np.where(m.masks["lung_right"], 2, 0))
    root = tmp_path_factory.mktemp("orientation_small")
    for tag, f, g in (("std", lambda a: np.asarray(a), m.grid),
                      ("perm", _permuted, _permuted_grid(m.grid))):
        d = root / tag
        d.mkdir()
        write_image(d / "lungs.nii.gz", f(lungs.astype(np.uint8)), g)
        write_image(d / "labels.nii.gz", f(labels.astype(np.uint8)), g)
        write_image(d / "anchors.nii.gz", f(m.anchors(["apex", "hilum"]).astype(np.uint8)), g)
        write_image(d / "u.nii.gz", f(u), g)
    return root, m


def test_estimate_modulus_gives_the_same_E_for_permuted_axes(small_lungs, tmp_path, capsys):
    """E at the same world points and the report's summary agree; the map is written on the
    mask's own (permuted) lattice."""
    root, m = small_lungs
    reports = {}
    for tag in ("std", "perm"):
        d = root / tag
        assert main(["estimate-modulus", "--mask", str(d / "lungs.nii.gz"),
                     "--displacement", str(d / "u.nii.gz"),
                     "--anchors", str(d / "anchors.nii.gz"), "--pleural-pressure", "-100",
                     "--stages", "regions,blocks", "--block", "3",
                     "--regions", str(d / "labels.nii.gz"), "--maxiter", "8",
                     "--allow-unconverged", "--no-progress",
                     "-o", str(tmp_path / f"{tag}_E.nii.gz"),
                     "--json", str(tmp_path / f"{tag}.json")]) == 0
        reports[tag] = json.loads((tmp_path / f"{tag}.json").read_text(encoding="utf-8"))
    capsys.readouterr()
    Ea = _on_std(tmp_path / "std_E.nii.gz", m.grid)
    Eb = _on_std(tmp_path / "perm_E.nii.gz", m.grid)
    assert Ea.max() > 0
    assert np.allclose(Ea, Eb, rtol=1e-6)  # float32 map
    _close(_physical(reports["std"]["estimate"]), _physical(reports["perm"]["estimate"]))
    from voxlung.io import read_image

    _, g_mask = read_image(root / "perm" / "lungs.nii.gz")
    _, g_E = read_image(tmp_path / "perm_E.nii.gz")
    assert g_E == g_mask


def test_breath_source_is_the_same_for_permuted_axes(stored):
    """The synthetic breath's source (``[volume.synthetic_motion]``): segmented, cropped with
    margins in x, y, z mm and coarsened on the canonical lattice, the same for either copy."""
    from voxlung.io import read_image
    from voxlung.phantom.breath import breath_source

    root, _ = stored
    a = breath_source(*read_image(root / "std" / "ref.nii.gz"), factor=2)
    b = breath_source(*read_image(root / "perm" / "ref.nii.gz"), factor=2)
    assert a.src_grid == b.src_grid and a.grid == b.grid
    for name in ("hu_src", "lungs_src", "airway_src", "hilum_src"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
