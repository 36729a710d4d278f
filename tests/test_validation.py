"""Landmark validation tables (voxlung.validation): known errors on synthetic fields, the
region and layer splits, the writers' round trip, bad inputs, and the phantom's truth."""

from __future__ import annotations

import csv
import io

import h5py
import numpy as np
import pytest

from voxlung.errors import InputError, OutputPathError
from voxlung.grid import VoxelGrid
from voxlung.io.jsonio import to_json
from voxlung.validation import (
    NO_MOTION,
    TABLES,
    compare_tables,
    landmark_errors,
    lungs_from_masks,
    read_validation,
    write_validation,
)

# two box lungs on a small anisotropic grid: right lung at -x, left lung at +x (LPS)
GRID = VoxelGrid((12, 10, 16), spacing=(2.0, 2.0, 3.0), origin=(-15.0, -9.0, -16.5))
A_LIN = np.array([[0.02, 0.01, 0.0], [0.0, -0.03, 0.01], [0.05, 0.0, -0.08]])
B_LIN = np.array([0.3, -0.2, 1.5])


def _lungs():
    right = np.zeros(GRID.shape, dtype=bool)
    left = np.zeros(GRID.shape, dtype=bool)
    right[1:11, 1:9, 1:7] = True   # x index 1..6 → x = -13 … -3 mm
    left[1:11, 1:9, 9:15] = True   # x index 9..14 → x = 3 … 13 mm
    return {"left": left, "right": right}


def _linear(P):
    return P @ A_LIN.T + B_LIN


def _centres_of(mask):
    return GRID.world_from_index(np.argwhere(mask)[:, ::-1].astype(float))


def _points(rng, n=40):
    """Landmarks strictly inside each lung's hull of voxel centres (trilinear is exact for a
    linear field there)."""
    pts = []
    for m in _lungs().values():
        P = _centres_of(m)
        lo, hi = P.min(0), P.max(0)
        pts.append(lo + (hi - lo) * rng.uniform(0.05, 0.95, size=(n, 3)))
    return np.concatenate(pts)


@pytest.fixture()
def case(rng):
    X = _points(rng)
    Y = X + _linear(X)
    u = _linear(GRID.voxel_centres())
    return X, Y, u


def test_exact_field_zero_and_offset_exact(case):
    """u = the true (linear) motion → error 0 everywhere; u + c → error exactly c per axis
    (signed mean c, |mean| |c|, sd 0, magnitude |c|) in every group."""
    X, Y, u = case
    c = np.array([1.0, -2.0, 0.5])
    t = landmark_errors({"exact": u, "offset": u + c}, GRID, X, Y, lungs=_lungs())
    assert t.fields == (NO_MOTION, "exact", "offset")
    assert np.max(np.abs(t.errors["exact"])) < 1e-10
    assert np.max(np.abs(t.errors["offset"] - c)) < 1e-10
    for tab in TABLES:
        for f, _lung, _g, s in t.rows[tab]:
            if s.n == 0 or f == NO_MOTION:
                continue
            v = s.values
            want = np.zeros(3) if f == "exact" else c
            for a, d in enumerate(("LR", "AP", "SI")):
                assert abs(v[f"{d}_mean"] - want[a]) < 1e-9
                assert abs(v[f"{d}_mean_abs"] - abs(want[a])) < 1e-9
                assert v[f"{d}_sd"] < 1e-9 and v[f"{d}_sd_abs"] < 1e-9
            assert abs(v["magnitude_mean"] - np.linalg.norm(want)) < 1e-9
    lines = t.summary_lines()
    assert lines[1].startswith("exact: 0.00 ± 0.00 mm") and len(lines) == 3
    # the baseline is the landmarks' own motion
    base = t.stats(NO_MOTION, "all")
    assert abs(base.values["magnitude_mean"] - np.linalg.norm(Y - X, axis=1).mean()) < 1e-12
    assert base.n == len(X)


def test_lps_direction_columns(case):
    """An offset along x alone shows only in LR, along y only in AP, along z only in SI."""
    X, Y, u = case
    t = landmark_errors({d: u + 3.0 * np.eye(3)[a] for a, d in enumerate(("LR", "AP", "SI"))},
                        GRID, X, Y, lungs=_lungs())
    for a, d in enumerate(("LR", "AP", "SI")):
        v = t.stats(d, "all").values
        for b, other in enumerate(("LR", "AP", "SI")):
            assert abs(v[f"{other}_mean_abs"] - (3.0 if a == b else 0.0)) < 1e-9


def test_region_and_layer_counts():
    """Landmarks placed in known quadrants and layers are counted there; the right lung
    (at -x) has its medial side at +x, the left lung at -x; an empty group keeps its row."""
    lungs = _lungs()
    quad, layer_pts = [], []
    want_regions, want_layers = {}, {}
    for name, m in lungs.items():
        P = _centres_of(m)
        lo, hi = P.min(0), P.max(0)
        mid = 0.5 * (lo + hi)
        for (ud, plus), k in {("upper", True): 1, ("upper", False): 2, ("lower", True): 3,
                              ("lower", False): 4}.items():
            x = mid[0] + (1 if plus else -1) * 0.25 * (hi[0] - lo[0])
            z = mid[2] + (1 if ud == "upper" else -1) * 0.25 * (hi[2] - lo[2])
            quad += [[x, mid[1], z]] * k
            side = "medial" if plus == (name == "right") else "lateral"
            want_regions[f"{name} {ud}-{side}"] = k
        dz = (hi[2] - lo[2]) / 4
        for layer, k in ((1, 1), (2, 2), (3, 0), (4, 3)):
            layer_pts += [[mid[0], mid[1], lo[2] + (layer - 0.5) * dz]] * k
            want_layers[f"{name} layer {layer}"] = k
    zero = {"zero": np.zeros(GRID.shape + (3,))}
    Q = np.array(quad)
    t = landmark_errors(zero, GRID, Q, Q, lungs=lungs)
    assert {g: s.n for f, _l, g, s in t.rows["regions"] if f == "zero"} == want_regions
    assert t.stats("zero", "left").n + t.stats("zero", "right").n == len(Q)
    assert t.splits["right"]["medial"] == "+x" and t.splits["left"]["medial"] == "-x"
    L = np.array(layer_pts)
    t = landmark_errors(zero, GRID, L, L, lungs=lungs, n_layers=4)
    assert {g: s.n for f, _l, g, s in t.rows["layers"] if f == "zero"} == want_layers
    empty = t.stats("zero", "left layer 3", table="layers")
    assert empty.n == 0 and empty.values is None
    to_json(t.as_dict())  # strict JSON despite the empty groups


def test_single_lung_names_and_outside_group(case):
    """A single lung named 'left' takes its medial side from the name; a landmark in no lung
    is counted under 'outside lungs' and in 'all' only."""
    X, Y, u = case
    lungs = _lungs()
    t = landmark_errors({"u": u}, GRID, X, Y, lungs={"left lung": lungs["left"]})
    assert t.splits["left lung"]["medial"] == "-x"
    n_left = t.stats("u", "left lung").n
    assert t.stats("u", "outside lungs").n == len(X) - n_left
    assert t.stats("u", "all").n == len(X)
    assert {g for _f, _l, g, _s in t.rows["regions"]} == {
        "left lung upper-medial", "left lung upper-lateral", "left lung lower-medial",
        "left lung lower-lateral"}
    t2 = landmark_errors({"u": u}, GRID, X, Y, lungs={"a": lungs["left"]})
    assert "a upper-patient-left" in {g for _f, _l, g, _s in t2.rows["regions"]}


def test_lungs_from_masks():
    lungs = _lungs()
    both = lungs_from_masks({"lung_left": lungs["left"], "lung_right": lungs["right"],
                             "lungs": lungs["left"] | lungs["right"]})
    assert sorted(both) == ["left", "right"]
    one = lungs_from_masks({"lung_left": lungs["left"], "lung_right": np.zeros(GRID.shape, bool),
                            "lungs": lungs["left"]})
    assert list(one) == ["lungs"]
    with pytest.raises(InputError, match="neither"):
        lungs_from_masks({"apex": lungs["left"]})


def test_field_forms_registration_like_object(case):
    """A (array, grid) pair or an object with .displacement/.grid is accepted; another grid
    is refused."""
    X, Y, u = case

    class Reg:
        displacement = u
        grid = GRID

    t = landmark_errors({"pair": (u, GRID), "reg": Reg()}, GRID, X, Y, lungs=_lungs())
    assert np.array_equal(t.errors["pair"], t.errors["reg"])
    other = VoxelGrid(GRID.shape, GRID.spacing, GRID.origin + 5.0)
    with pytest.raises(InputError, match="origin"):
        landmark_errors({"pair": (u, other)}, GRID, X, Y, lungs=_lungs())


@pytest.mark.parametrize("what, match", [
    ("shape", "shape"),
    ("nan", "NaN"),
    ("lengths", "differ in number"),
    ("nonfinite", "not finite"),
    ("outside", "outside the grid"),
    ("empty_lung", "empty"),
    ("overlap", "overlaps"),
    ("no_lungs", "non-empty mapping"),
    ("baseline_name", "baseline"),
    ("layers", "n_layers"),
    ("slash", "without '/'"),
    ("lung_named_all", "group name"),
])
def test_bad_inputs_named(case, what, match):
    X, Y, u = case
    fields, lungs, kw = {"u": u}, _lungs(), {}
    if what == "shape":
        fields = {"u": u[:, :, :-1]}
    elif what == "nan":
        bad = u.copy()
        bad[3, 4, 5, 1] = np.nan
        fields = {"u": bad}
    elif what == "lengths":
        Y = Y[:-1]
    elif what == "nonfinite":
        X = X.copy()
        X[2, 0] = np.inf
    elif what == "outside":
        X = X.copy()
        X[0] = [500.0, 0.0, 0.0]
    elif what == "empty_lung":
        lungs["left"] = np.zeros(GRID.shape, dtype=bool)
    elif what == "overlap":
        lungs["left"] = lungs["left"] | lungs["right"]
    elif what == "no_lungs":
        lungs = {}
    elif what == "baseline_name":
        fields = {NO_MOTION: u}
    elif what == "layers":
        kw = {"n_layers": 0}
    elif what == "slash":
        fields = {"a/b": u}
    elif what == "lung_named_all":
        lungs = {"all": lungs["left"]}
    with pytest.raises(InputError, match=match):
        landmark_errors(fields, GRID, X, Y, lungs=lungs, **kw)


def test_writers_round_trip(case, tmp_path):
    """HDF5 reads back into the same table; CSV holds the same numbers; markdown lists every
    group; units are attributes."""
    X, Y, u = case
    t = landmark_errors({"exact": u, "offset": u + 1.0}, GRID, X, Y, lungs=_lungs(),
                        notes={"load": "pleural 100 Pa"})
    cmp = compare_tables(t, t, [("offset", "exact")])
    paths = write_validation(t, tmp_path, comparisons=[cmp])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["validation.h5", "validation.md", "validation_lungs.csv", "validation_regions.csv",
         "validation_layers.csv", "validation_contrasts.csv"])
    back = read_validation(paths["h5"])
    assert to_json(back.as_dict()) == to_json(t.as_dict())
    for f in t.fields:
        assert np.array_equal(back.errors[f], t.errors[f])
    with h5py.File(paths["h5"], "r") as h:
        assert set(h["tables"]) == set(TABLES)
        assert '"magnitude_mean": "mm"' in h["tables/lungs"].attrs["units"]
    rows = list(csv.DictReader(io.StringIO(paths["csv_lungs"].read_text(encoding="utf-8"))))
    r = next(r for r in rows if r["field"] == "offset" and r["group"] == "all"
             and r["direction"] == "SI")
    assert abs(float(r["mean_mm"]) - 1.0) < 1e-9 and int(r["n"]) == len(X)
    md = paths["md"].read_text(encoding="utf-8")
    for _f, _l, g, _s in t.rows["regions"]:
        assert f"| {g} |" in md
    assert "pleural 100 Pa" in md and "exact − offset" in md
    text = paths["csv_contrasts"].read_text(encoding="utf-8")
    contrasts = list(csv.DictReader(io.StringIO(text)))
    allrow = next(r for r in contrasts if r["group"] == "all")
    assert abs(float(allrow["d_magnitude_mean_mm"]) + np.sqrt(3.0)) < 1e-9
    assert int(allrow["b_better"]) == len(X)


def test_reader_refuses_other_files(tmp_path):
    """read_validation names a missing file, a file that is not HDF5 and an HDF5 file of
    another format (the same checks as the results reader's, voxlung.io.hdf5.open_h5)."""
    with pytest.raises(InputError, match="no such validation file"):
        read_validation(tmp_path / "missing.h5")
    (tmp_path / "x.h5").write_text("not hdf5", encoding="utf-8")
    with pytest.raises(InputError, match="not an HDF5 file"):
        read_validation(tmp_path / "x.h5")
    with h5py.File(tmp_path / "other.h5", "w") as h:
        h.attrs["format"] = "voxlung-results"
    with pytest.raises(InputError, match="not a voxlung validation file"):
        read_validation(tmp_path / "other.h5")


def test_writer_nothing_partial(case, tmp_path):
    """An existing file without overwrite, or non-finite notes, stop before anything is
    written."""
    X, Y, u = case
    t = landmark_errors({"u": u}, GRID, X, Y, lungs=_lungs())
    (tmp_path / "validation.md").write_text("keep")
    with pytest.raises(OutputPathError, match="exists"):
        write_validation(t, tmp_path, overwrite=False)
    assert [p.name for p in tmp_path.iterdir()] == ["validation.md"]
    bad = landmark_errors({"u": u}, GRID, X, Y, lungs=_lungs(), notes={"x": float("nan")})
    out = tmp_path / "new"
    with pytest.raises(InputError, match="non-finite"):
        write_validation(bad, out)
    assert not out.exists() or not any(out.iterdir())
    (tmp_path / "file").write_text("")
    with pytest.raises(OutputPathError):
        write_validation(t, tmp_path / "file")


def test_compare_tables_contrasts(case):
    """compare_tables: b − a per group; named fields must exist; two runs compare like-named
    fields; a table with itself needs names."""
    X, Y, u = case
    t = landmark_errors({"homogeneous": u + 2.0, "heterogeneous": u}, GRID, X, Y,
                        lungs=_lungs())
    c = compare_tables(t, t, {"E": ("homogeneous", "heterogeneous")})
    assert c.paired
    r = next(r for r in c.rows if r["group"] == "all")
    assert abs(r["d_magnitude_mean"] + 2.0 * np.sqrt(3.0)) < 1e-9
    assert abs(r["d_SI_mean_abs"] + 2.0) < 1e-9
    with pytest.raises(InputError, match="no field"):
        compare_tables(t, t, [("homogeneous", "gravity")])
    with pytest.raises(InputError, match="needs names"):
        compare_tables(t, t)
    t2 = landmark_errors({"homogeneous": u}, GRID, X[:-1], Y[:-1], lungs=_lungs())
    c2 = compare_tables(t, t2)
    assert not c2.paired and [p[1] for p in c2.pairs] == ["homogeneous"]
    to_json(c2.as_dict())


@pytest.fixture(scope="module")
def phantom():
    from voxlung.phantom import make_phantom

    return make_phantom("quick", seed=0)


def test_phantom_truth_has_no_error(phantom):
    """The quick phantom's truth displacement maps its reference landmarks onto their
    end-inhale positions (≪ 0.01 mm); the baseline is their true motion."""
    ph = phantom
    r, p = ph.reference_phase, 0
    t = landmark_errors({"truth": ph.displacement(p)}, ph.grid, ph.landmarks[r],
                        ph.landmarks[p],
                        lungs=lungs_from_masks(ph.masks))
    truth = t.stats("truth", "all")
    assert truth.n == ph.landmarks.shape[1]
    assert truth.values["magnitude_max"] < 0.01
    motion = t.stats(NO_MOTION, "all").values["magnitude_mean"]
    assert motion > 1.0
    assert t.stats("truth", "left").n + t.stats("truth", "right").n == truth.n
    # the base moves more than the apex in the seed's sense: layer 1 baseline > layer 4
    assert (t.stats(NO_MOTION, "right layer 1").values["SI_mean_abs"]
            > t.stats(NO_MOTION, "right layer 4").values["SI_mean_abs"])


def test_oblique_grid_exact_field(rng):
    """On a rotated lattice the landmarks, the field's LPS components and the splits are all
    world quantities: the true linear motion still gives zero error, the offset its value."""
    c, s = np.cos(0.4), np.sin(0.4)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    grid = VoxelGrid(GRID.shape, GRID.spacing, GRID.origin, R)
    lungs = _lungs()
    P = grid.world_from_index(np.argwhere(lungs["left"])[:, ::-1].astype(float))
    # points on segments between random pairs of voxel centres of the (convex, box) lung
    i, j = rng.integers(0, len(P), size=(2, 30))
    X = P[i] + rng.uniform(0, 1, (30, 1)) * (P[j] - P[i])
    Y = X + _linear(X)
    u = _linear(grid.voxel_centres())
    t = landmark_errors({"exact": u, "offset": u + [0.0, 0.0, -1.5]}, grid, X, Y, lungs=lungs)
    assert np.max(np.abs(t.errors["exact"])) < 1e-9
    assert abs(t.stats("offset", "left").values["SI_mean"] + 1.5) < 1e-9
    assert t.stats("offset", "left").n == 30
