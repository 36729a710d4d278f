"""The end-to-end chain's parts: scene sections, the coarse inverse lattice, the registered
volume change, and its refusals. The whole chain on the phantom is checked by test_demo."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from voxlung.grid import VoxelGrid
from voxlung.pipeline.chain import coarsen_lungs, phase_volume_change_ml, run_chain
from voxlung.pipeline.cycle import ellipsoid_lungs
from voxlung.scene import SceneError, loads_scene


def test_chain_sections_parse_with_defaults_and_named_errors():
    s = loads_scene("[registration]\npreset = 'fast'\n[inverse]\ncoarsen = 3\nstages = ['blocks']")
    assert s.chain.registration_preset == "fast" and s.chain.inverse_coarsen == 3
    assert s.chain.inverse_stages == ("blocks",) and s.chain.fusion_alpha == "auto"
    assert loads_scene("[scene]\nname = 'x'").chain is None  # no section: no chain
    with pytest.raises(SceneError, match="inverse.coarsen"):
        loads_scene("[inverse]\ncoarsen = 0")
    with pytest.raises(SceneError, match="fusion.alpha"):
        loads_scene("[fusion]\nalpha = -1.0")
    with pytest.raises(SceneError, match="unknown key 'fusion.alpah'"):
        loads_scene("[fusion]\nalpah = 1.0")
    with pytest.raises(SceneError, match="fusion.alpha_rule"):
        loads_scene("[fusion]\nalpha_rule = 'best'")
    with pytest.raises(SceneError, match="two phases"):
        loads_scene("[volume]\nsource = 'ct'\nct = 'a.nii.gz'\n[material]\nE = 1000.0\n"
                    "density = 200.0\n[registration]\npreset = 'fast'")


def test_uniform_dilation_changes_the_volume_by_the_cube_of_the_stretch():
    g = VoxelGrid((20, 18, 16), (2.0, 2.0, 2.0))
    X = g.voxel_centres()
    eps = 0.04
    u = eps * (X - X.reshape(-1, 3).mean(0))
    lungs = np.zeros(g.shape, bool)
    lungs[4:16, 4:14, 3:13] = True
    V = lungs.sum() * g.voxel_volume / 1000.0
    assert phase_volume_change_ml(u, g, lungs) == pytest.approx(((1 + eps) ** 3 - 1) * V,
                                                                rel=1e-9)


def test_coarse_lattice_keeps_constants_and_averages_by_lung_fraction():
    m = ellipsoid_lungs((24, 20, 28), (4.0, 4.0, 4.0))
    anchors = m.masks["apex"] | m.masks["hilum"]
    c = coarsen_lungs(m, anchors, 2, costal_support=True)
    assert c.grid.shape == (12, 10, 14)
    assert np.allclose(c.grid.spacing, 8.0)
    # the coarse voxel centre is the mean of its fine voxel centres
    Xf, Xc = m.grid.voxel_centres(), c.grid.voxel_centres()
    assert np.allclose(Xc[0, 0, 0], Xf[:2, :2, :2].reshape(-1, 3).mean(0))
    assert c.anchors.any() and not (c.anchors & ~c.lungs).any()
    assert not (c.left & c.right).any() and ((c.left | c.right) == c.lungs).all()
    # a constant field restricts to the constant; a linear one to its value at the centre
    one = c.restrict(np.full(m.grid.shape + (3,), 2.5), m.lungs)
    assert np.allclose(one[c.fraction > 0], 2.5)
    lin = c.restrict(Xf[..., 2], np.ones(m.grid.shape))
    assert np.allclose(lin, Xc[..., 2])
    # prolongation is piecewise constant and fills every fine lung voxel
    E = np.where(c.lungs, np.arange(c.lungs.size).reshape(c.lungs.shape) + 1.0, 0.0)
    Ef = c.prolong(E, m.grid.shape, m.lungs)
    assert (Ef[m.lungs] > 0).all() and (Ef[~m.lungs] == 0).all()
    inner = m.lungs & np.repeat(np.repeat(np.repeat(c.lungs, 2, 0), 2, 1), 2, 2)
    up = np.repeat(np.repeat(np.repeat(E, 2, 0), 2, 1), 2, 2)
    assert np.array_equal(Ef[inner], up[inner])


def test_chain_refuses_a_scene_without_chain_or_a_volume_with_one_phase():
    m = ellipsoid_lungs()
    plain = loads_scene("[material]\nE = 1000.0\ndensity = 250.0")
    with pytest.raises(SceneError, match="no chain"):
        run_chain(plain, m)
    chained = dataclasses.replace(plain, chain=loads_scene("[registration]").chain)
    with pytest.raises(SceneError, match="two phases"):
        run_chain(chained, m)  # the toy model has no inhale phase


@pytest.mark.parametrize("effect", ["poroelastic", "inertia"])
def test_chain_refuses_effects_its_models_do_not_have(effect, monkeypatch):
    """A scene asking for poroelasticity or inertia is refused before the registration runs,
    not fused and inverted with a drained quasi-static model instead."""
    import voxlung.registration
    from voxlung.scene.effects import EffectNotAvailableError

    def no_registration(*a, **k):
        raise AssertionError("the chain started work before refusing the effect")
    monkeypatch.setattr(voxlung.registration, "register", no_registration)
    m = ellipsoid_lungs()
    m = dataclasses.replace(m, ct_inhale=m.ct.copy())
    others = "".join(f"{n} = false\n" for n in ("nonlinear_geometry", "poroelastic", "inertia")
                     if n != effect)
    scene = loads_scene(f"[material]\nE = 1000.0\ndensity = 250.0\n[effects]\n"
                        f"{effect} = true\n{others}[registration]")
    with pytest.raises(EffectNotAvailableError, match=f"turns on {effect}"):
        run_chain(scene, m)


def test_coarse_lattice_drops_pieces_no_anchor_holds():
    m = ellipsoid_lungs((24, 20, 28), (4.0, 4.0, 4.0))
    lungs = m.lungs.copy()
    lungs[0:2, 0:2, 0:2] = True  # a stray 2³ block far from both lungs: one coarse voxel
    lungs[2:4, 2:4, 2:4] = True  # and one touching it along an edge only
    m2 = dataclasses.replace(m, masks={**m.masks, "lungs": lungs})
    c = coarsen_lungs(m2, m.masks["apex"] | m.masks["hilum"], 2, costal_support=False)
    assert not c.lungs[0, 0, 0] and not c.lungs[1, 1, 1] and c.lungs.sum() > 100


def _stretched_toy(monkeypatch, strain):
    """Toy lungs (6 mm) with two phases and the registration replaced by a known field: each
    lung stretched by ``strain`` about its centre (defined over each half of the box)."""
    from types import SimpleNamespace

    import voxlung.registration

    m = ellipsoid_lungs((16, 14, 18), (6.0, 6.0, 6.0))
    X = m.grid.voxel_centres()
    u = np.zeros(m.grid.shape + (3,))
    for name in ("lung_left", "lung_right"):
        c = X[m.masks[name]].mean(axis=0)
        side = X[..., 0] > 0 if c[0] > 0 else X[..., 0] <= 0
        u[side] = strain * (X[side] - c)
    monkeypatch.setattr(voxlung.registration, "register", lambda *a, **k: SimpleNamespace(
        displacement=u, confidence=np.ones(m.grid.shape), diagnostics={}))
    return dataclasses.replace(m, ct_inhale=m.ct.copy()), u


def _nonlinear_scene(coarsen, maxiter):
    return loads_scene("[material]\nE = 1000.0\nnu = 0.35\ndensity = 250.0\n[effects]\n"
                       "gravity = false\nnonlinear_geometry = true\nporoelastic = false\n"
                       f"inertia = false\n[registration]\n[inverse]\ncoarsen = {coarsen}\n"
                       f"stages = ['regions']\nmaxiter = {maxiter}\n")


def test_nonlinear_scene_runs_the_chain_with_large_deformation_models(monkeypatch):
    """A scene with ``nonlinear_geometry = true`` runs every model of the chain (calibration,
    E₀, the inverse, E*) with St Venant–Kirchhoff kinematics. The registration is replaced by
    a known field: each lung stretched by 4 % about its centre (a volume change of 12.5 %,
    strains far from small), so the target volume is exact. The calibrated model's enclosed
    volume change is within 1 % of it, at a Δp more than 1 % away from the linear
    calibration's, and the inverse reports its kinematics."""
    m, u = _stretched_toy(monkeypatch, 0.04)
    scene = _nonlinear_scene(1, 4)
    ch = run_chain(scene, m)
    cal = ch.calibration
    assert cal["kinematics"] == "nonlinear"
    target = phase_volume_change_ml(u, m.grid, m.lungs)
    assert cal["volume_change_ml"] == pytest.approx(target)
    assert cal["volume_change_model_ml"] == pytest.approx(target, rel=0.01)
    assert abs(cal["pleural_pressure_Pa"] / cal["pleural_pressure_linear_Pa"] - 1) > 0.01
    assert ch.estimate.loads["kinematics"] == "nonlinear"
    assert ch.estimate.solver["newton_iterations"] > 0
    for name in ("model E0 (homogeneous)", "fused", "model E*", "model mean E* (homogeneous)"):
        assert np.all(np.isfinite(ch.fields[name]))
    assert np.all(ch.E_star[m.lungs] > 0)
    from voxlung.report.chain import chain_markdown

    md = chain_markdown(ch)
    assert "large-deformation (SVK, 2 solves" in md or "large-deformation (SVK, 3 solves" in md
    assert "Every model of this chain and the inverse are large-deformation" in md


def test_nonlinear_chain_keeps_the_inverse_lattice_answer_when_the_ct_lattice_has_none(
        monkeypatch):
    """When the large-deformation model with E* finds no equilibrium on the CT lattice (E*
    was fitted on the 2× coarser inverse lattice; finer soft spots can reach the limit
    point), the chain keeps the inverse lattice's solve with E*, carried to the CT lattice,
    and records why — instead of failing at its last step."""
    import voxlung.pipeline.chain as chain_mod
    from voxlung.errors import NonlinearConvergenceError

    m, u = _stretched_toy(monkeypatch, 0.03)
    real = chain_mod._solve_model

    def no_fine_equilibrium(problem, kinematics, *a, **k):
        E = problem.E[problem.mask]
        if problem.grid.shape == m.grid.shape and np.ptp(E) > 0:  # the CT lattice with E*
            raise NonlinearConvergenceError("nonlinear solve stopped: a limit point. More")
        return real(problem, kinematics, *a, **k)
    monkeypatch.setattr(chain_mod, "_solve_model", no_fine_equilibrium)
    scene = _nonlinear_scene(2, 3)
    lines = []
    ch = run_chain(scene, m, say=lines.append)
    fwd = ch.solver["forward_E_star"]
    assert fwd["lattice"].startswith("inverse") and "limit point" in fwd["why"]
    assert any("no equilibrium on the CT lattice" in ln for ln in lines)
    uf = ch.fields["model E*"]
    assert uf.shape == u.shape and np.all(np.isfinite(uf))
    assert np.all(uf[~m.lungs] == 0) and np.abs(uf[m.lungs]).max() > 0.1
