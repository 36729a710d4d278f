"""The chain's report: fields, figures, landmark tables and a markdown narrative.

Files (in the run folder, next to the cycle's)::

    chain.h5                     u_dir, τ, u_model (E₀), fused, E*, u(E*) — float32, gzip
    registration_displacement.nii.gz, fused_displacement.nii.gz
                                 ITK displacement fields (mm, LPS, X → X + u(X))
    E_star.nii.gz                the estimated Young's modulus, Pa
    chain_misfit.nii.gz          |u(E*) − u_dir|, the model check's misfit per voxel, mm
    E_std.nii.gz                 ([inverse] uncertainty) posterior sd of log E per voxel
    E_resolution.nii.gz          ([inverse] uncertainty) diagonal of the model resolution
                                 matrix per voxel, 0..1
    E_uncertainty.png            ([inverse] uncertainty) E*, sd of log E and resolution,
                                 the voxels where E is not identifiable hatched
                                 (0 outside the lungs)
    validation.h5, validation_{lungs,regions,layers}.csv, validation.md
                                 landmark tables (:mod:`voxlung.validation`)
    E_true_vs_estimated.png      truth E (phantom), E₀ and E* on coronal and axial slices
    displacement_maps.png        |u| of registration, model, fused, model E*
    error_maps.png               |u − truth| (phantom) or |u − u_dir| of each field
    alpha_curve.png              the fusion's trade-off (misfit to the registration against
                                 the correction's seminorm) and its score against the fusion
                                 weight α, the chosen α marked
    inverse_history.png          RMS misfit to the fused field over the L-BFGS iterations,
                                 stage by stage
    landmark_errors.png          mean ± sd landmark error of every field
    report.md                    the narrative: the five-line headline
                                 (:mod:`voxlung.report.headline`), the chain's steps, E*, the
                                 model check, the landmark tables and the figures, one ``##``
                                 per section

The model check (:func:`voxlung.pipeline.chain.model_check`) compares the misfit of the model
with E* to the registered field with the registration's expected error; above the threshold
report.md's "Model check" section says that the model's boundary assumptions cannot explain
the motion and that E* is not a material property here, with the misfit per lung and per
third of the lungs' height.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from voxlung.io.atomic import staging_dir, write_text_atomic
from voxlung.report.figures import centre_of
from voxlung.report.headline import FIELD_ORDER, headline_lines, percent, sig
from voxlung.report.inclusions import chain_inclusion_files, chain_inclusions_md
from voxlung.validation import overall_errors

__all__ = ["write_chain", "CHAIN_FILES", "UNCERTAINTY_FILES", "chain_markdown",
           "overall_errors"]

#: files :func:`write_chain` writes (those that apply)
CHAIN_FILES = ("chain.h5", "registration_displacement.nii.gz", "fused_displacement.nii.gz",
               "E_star.nii.gz", "chain_misfit.nii.gz", "validation.h5", "validation_lungs.csv",
               "validation_regions.csv", "validation_layers.csv", "validation.md",
               "E_true_vs_estimated.png", "displacement_maps.png", "error_maps.png",
               "alpha_curve.png", "inverse_history.png", "landmark_errors.png", "report.md")


#: the files of the posterior of E* (``[inverse] uncertainty = true`` only)
UNCERTAINTY_FILES = ("E_std.nii.gz", "E_resolution.nii.gz", "E_uncertainty.png")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> None:
    plt = _plt()
    try:
        with staging_dir(path) as tmp:
            fig.savefig(tmp / path.name, dpi=100)
    finally:
        plt.close(fig)


def _slices(grid, mask):
    """(name, index tuple, extent, origin, xlabel, ylabel) of a coronal and an axial cut."""
    k, j, _ = centre_of(mask, grid.shape)
    lo = grid.world_from_index([-0.5, -0.5, -0.5])
    hi = grid.world_from_index(np.array(grid.shape[::-1], dtype=float) - 0.5)
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    return [("coronal", (slice(None), j, slice(None)), (x0, x1, z0, z1), "lower",
             "x (mm, → L)", "z (mm, → S)"),
            ("axial", (k, slice(None), slice(None)), (x0, x1, y1, y0), "upper",
             "x (mm, → L)", "y (mm, → P)")]


def _panel_grid(path: Path, grid, mask, panels, *, cmap, vmin, vmax, label, title,
                log=False):
    plt = _plt()
    cuts = _slices(grid, mask)
    fig, axes = plt.subplots(len(cuts), len(panels), figsize=(3.6 * len(panels), 6.4),
                             constrained_layout=True, squeeze=False)
    im = None
    for r, (cname, sl, extent, origin, xl, yl) in enumerate(cuts):
        m = mask[sl]
        for c, (pname, vol) in enumerate(panels):
            ax = axes[r, c]
            img = np.where(m, vol[sl], np.nan)
            if log:
                img = np.log10(np.where(img > 0, img, np.nan))
            im = ax.imshow(img, cmap=cmap, vmin=vmin, vmax=vmax, extent=extent,
                           origin=origin, interpolation="nearest")
            ax.set_facecolor("0.15")
            ax.set_title(f"{pname} ({cname})", fontsize=9)
            ax.set_xlabel(xl, fontsize=8)
            ax.set_ylabel(yl, fontsize=8)
    fig.colorbar(im, ax=axes, shrink=0.8, label=label)
    fig.suptitle(title)
    _save(fig, path)


def _plain_log_ticks(axis) -> None:
    """Tick labels of a log axis as plain numbers (0.6, 2, 2.4), not 6 × 10⁻¹; minor ticks
    labelled where the axis spans less than two decades."""
    from matplotlib.ticker import FuncFormatter

    def minor(v, pos):
        lo, hi = sorted(axis.get_view_interval())
        span = hi / lo if lo > 0 else np.inf
        lead = int(round(v / 10 ** np.floor(np.log10(v)))) if v > 0 else 0
        return sig(v, 2) if span < 10 or (span < 100 and lead in (2, 3, 5)) else ""

    axis.set_major_formatter(FuncFormatter(lambda v, _: sig(v, 2)))
    axis.set_minor_formatter(FuncFormatter(minor))


def _write_figures(ch, d: Path) -> list[str]:
    """Draw the chain's figures into ``d``; returns the names of those drawn."""
    out = []
    for draw in (_modulus_figure, _uncertainty_figure, _displacement_figures, _alpha_figure,
                 _inverse_figure, _landmark_figure):
        out += draw(ch, d)
    return out


def _modulus_figure(ch, d: Path) -> list[str]:
    """``E_true_vs_estimated.png``: truth E (phantom), E₀ and E* on coronal and axial cuts."""
    if ch.E_star is None:
        return []
    model, lungs = ch.model, ch.model.lungs
    panels = []
    if model.truth_E is not None:
        panels.append(("truth E", np.where(lungs, model.truth_E, 0.0)))
    panels.append(("E0 (homogeneous)", np.where(lungs, ch.E0_Pa, 0.0)))
    panels.append(("E* (estimated)", ch.E_star))
    vals = np.concatenate([p[1][lungs] for p in panels])
    vmin, vmax = np.log10(np.percentile(vals, 1)), np.log10(np.percentile(vals, 99))
    _panel_grid(d / "E_true_vs_estimated.png", model.grid, lungs, panels, cmap="magma",
                vmin=vmin, vmax=vmax, label="Young's modulus, log10(E / 1 Pa)", log=True,
                title=f"Young's modulus (E* assumes pleural Δp = {ch.pressure_Pa:+.0f} Pa)")
    return ["E_true_vs_estimated.png"]


def _uncertainty_figure(ch, d: Path) -> list[str]:
    """``E_uncertainty.png``: E*, the posterior sd of log E and the model resolution on
    coronal and axial cuts; the voxels where E is not identifiable hatched (red)."""
    unc = getattr(ch, "uncertainty", None)
    if unc is None or ch.E_star is None:
        return []
    plt = _plt()
    grid, lungs = ch.model.grid, ch.model.lungs
    bad = unc["not_identifiable"]
    E = ch.E_star[lungs]
    panels = [("E* (Pa, log10)", np.log10(np.where(ch.E_star > 0, ch.E_star, np.nan)), "magma",
               float(np.log10(E.min())), float(np.log10(E.max()))),
              ("sd of ln E", unc["E_std"], "viridis", 0.0,
               float(np.max(unc["E_std"][lungs]))),
              ("resolution (diag R)", unc["E_resolution"], "cividis", 0.0, 1.0)]
    cuts = _slices(grid, lungs)
    fig, axes = plt.subplots(len(cuts), len(panels), figsize=(3.9 * len(panels), 6.6),
                             constrained_layout=True, squeeze=False)
    for c, (pname, vol, cmap, vmin, vmax) in enumerate(panels):
        im = None
        for r, (cname, sl, extent, origin, xl, yl) in enumerate(cuts):
            ax = axes[r, c]
            m = lungs[sl]
            im = ax.imshow(np.where(m, vol[sl], np.nan), cmap=cmap, vmin=vmin,
                           vmax=vmax if vmax > vmin else vmin + 1.0, extent=extent,
                           origin=origin, interpolation="nearest")
            b = bad[sl] & m
            if b.any():
                ax.contourf(b.astype(float), levels=[0.5, 1.5], colors="none",
                            hatches=["////"], extent=extent, origin=origin)
                ax.contour(b.astype(float), levels=[0.5], colors="red", linewidths=0.8,
                           extent=extent, origin=origin)
            ax.set_facecolor("0.15")
            ax.set_title(f"{pname} ({cname})", fontsize=9)
            ax.set_xlabel(xl, fontsize=8)
            ax.set_ylabel(yl, fontsize=8)
        fig.colorbar(im, ax=axes[:, c], shrink=0.8)
    frac = unc["summary"]["identifiability"]["fraction"]
    fig.suptitle(f"Uncertainty of E*: red hatched = E not identifiable ({percent(frac)} of "
                 "the lungs)")
    _save(fig, d / "E_uncertainty.png")
    return ["E_uncertainty.png"]


def _displacement_figures(ch, d: Path) -> list[str]:
    """``displacement_maps.png`` (|u| of every field) and ``error_maps.png`` (|Δu| against
    the phantom's truth, or against the registration)."""
    model, grid, lungs = ch.model, ch.model.grid, ch.model.lungs
    names = [n for n in FIELD_ORDER if n in ch.fields]
    mags = [(n, np.linalg.norm(ch.fields[n], axis=-1)) for n in names]
    vmax = float(max(np.percentile(m[lungs], 99.5) for _, m in mags))
    _panel_grid(d / "displacement_maps.png", grid, lungs, mags, cmap="viridis", vmin=0.0,
                vmax=vmax, label="displacement magnitude |u| (mm)",
                title="reference (end-exhale) → end-inhale displacement")
    ref = model.truth_displacement
    ref_name = "truth" if ref is not None else "registration"
    if ref is None:
        ref = ch.fields["registration"]
    errs = [(f"{n} − {ref_name}", np.linalg.norm(ch.fields[n] - ref, axis=-1)) for n in names
            if not (ref_name == "registration" and n == "registration")]
    vmax = float(max(np.percentile(e[lungs], 99) for _, e in errs))
    _panel_grid(d / "error_maps.png", grid, lungs, errs, cmap="inferno", vmin=0.0, vmax=vmax,
                label=f"displacement difference |u − u_{ref_name}| (mm)",
                title=f"displacement error against the {ref_name}")
    return ["displacement_maps.png", "error_maps.png"]


def _alpha_figure(ch, d: Path) -> list[str]:
    """``alpha_curve.png``: the fusion's trade-off curve and its score against α."""
    c = ch.fusion.curve
    if not c:
        return []
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    a = np.asarray(c["alpha"])
    alpha = ch.fusion.alpha
    axes[0].loglog(c["residual_norm"], c["seminorm"], "o-", ms=3)
    i = int(np.argmin(np.abs(np.log(a) - np.log(alpha))))
    axes[0].loglog([c["residual_norm"][i]], [c["seminorm"][i]], "r*", ms=12,
                   label=f"chosen α = {alpha:.3g}")
    axes[0].set_xlabel("misfit to the registration ‖τ(u_reg − u_fused)‖ (mm)")
    axes[0].set_ylabel("size and roughness of the model's\ncorrection, seminorm (mm)")
    axes[0].legend()
    axes[0].set_title(f"fusion trade-off, one point per α (rule: "
                      f"{ch.fusion.alpha_rule or 'α given'})", fontsize=10)
    if c.get("gcv"):
        axes[1].loglog(a, c["gcv"], "o-", ms=3)
        axes[1].set_ylabel("generalised cross-validation score (mm²)")
        _plain_log_ticks(axes[1].yaxis)
    else:
        axes[1].loglog(a, c["residual_norm"], "o-", ms=3, label="misfit to the registration")
        axes[1].loglog(a, c["seminorm"], "s-", ms=3, label="correction seminorm")
        axes[1].set_ylabel("norm (mm)")
        axes[1].legend()
    axes[1].axvline(alpha, color="r", lw=0.8)
    axes[1].set_xlabel("fusion weight α of the registration (dimensionless)")
    _save(fig, d / "alpha_curve.png")
    return ["alpha_curve.png"]


def _inverse_figure(ch, d: Path) -> list[str]:
    """``inverse_history.png``: the RMS misfit over the L-BFGS iterations of every stage."""
    est = ch.estimate
    if est is None or not est.history:
        return []
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    stages = [h.get("stage", "") for h in est.history]
    x = np.arange(1, len(est.history) + 1)
    ax.semilogy(x, [h.get("misfit_rms_mm", np.nan) for h in est.history], "o-", ms=3,
                label="RMS misfit of the model with E to the fused field")
    for k in range(1, len(stages)):
        if stages[k] != stages[k - 1]:
            ax.axvline(k + 0.5, color="0.6", lw=0.8)
    ax.set_xlabel("L-BFGS iteration (grey lines: the next parameter stage starts)")
    ax.set_ylabel("RMS misfit (mm)")
    _plain_log_ticks(ax.yaxis)
    ax.set_title("inverse E, stages: " + " → ".join(dict.fromkeys(str(s) for s in stages)),
                 fontsize=10)
    ax.legend()
    _save(fig, d / "inverse_history.png")
    return ["inverse_history.png"]


def _landmark_figure(ch, d: Path) -> list[str]:
    """``landmark_errors.png``: mean ± sd landmark error of every validated field."""
    if ch.validation is None:
        return []
    rows = _overall_rows(ch.validation)
    if not rows:
        return []
    plt = _plt()
    fig, ax = plt.subplots(figsize=(9, 4), constrained_layout=True)
    y = np.arange(len(rows))
    ax.barh(y, [r[1] for r in rows], xerr=[r[2] for r in rows], color="C0")
    ax.set_yticks(y, [r[0] for r in rows], fontsize=8)
    ax.invert_yaxis()
    ax.set_xlabel("landmark error |X + u(X) − target|, mean ± sd over "
                  f"{ch.validation.n} landmarks (mm)")
    _save(fig, d / "landmark_errors.png")
    return ["landmark_errors.png"]


def _overall_rows(tab) -> list[tuple[str, float, float]]:
    """(field, mean, sd) of the magnitude error over all landmarks, from the table."""
    return [(n, v["mean"], v["sd"]) for n, v in overall_errors(tab).items()]


def write_chain(ch, d: Path, say=None, *, headline: list[str] | None = None,
                warnings: list[str] | None = None) -> list[str]:
    """Write the chain's files (see the module docstring) into folder ``d``.

    ``headline``: the five lines ``report.md`` opens with (default: the chain's own,
    :func:`voxlung.report.headline.headline_lines`); the run folder passes the ones its
    ``summary.md`` opens with. ``warnings``: every warning the command printed, listed in
    ``report.md``'s Warnings section.
    """
    from voxlung.io.hdf5 import save_results
    from voxlung.io.images import write_image

    say = say or (lambda s: None)
    d = Path(d)
    grid, lungs = ch.model.grid, ch.model.lungs
    say("writing the chain's fields")
    arrays = {"displacement": {k.replace("/", "-"): v.astype(np.float32)
                               for k, v in ch.fields.items()},
              "confidence": np.asarray(ch.registration.confidence, np.float32),
              "lungs": lungs.astype(np.uint8)}
    units = {f"displacement/{k.replace('/', '-')}": "mm" for k in ch.fields}
    units.update(confidence="1", lungs="1")
    if ch.E_star is not None:
        arrays["E_star"] = ch.E_star.astype(np.float32)
        units["E_star"] = "Pa"
    save_results(d / "chain.h5", arrays, grid=grid, units=units,
                 attrs={"pleural_pressure_Pa": ch.pressure_Pa, "E0_Pa": ch.E0_Pa,
                        "summary": ch.summary()})
    files = ["chain.h5"]
    write_image(d / "registration_displacement.nii.gz",
                ch.fields["registration"].astype(np.float32), grid)
    write_image(d / "fused_displacement.nii.gz", ch.fields["fused"].astype(np.float32), grid)
    files += ["registration_displacement.nii.gz", "fused_displacement.nii.gz"]
    if ch.E_star is not None:
        write_image(d / "E_star.nii.gz", ch.E_star.astype(np.float32), grid)
        files.append("E_star.nii.gz")
    unc = getattr(ch, "uncertainty", None)
    if unc is not None:
        for key in ("E_std", "E_resolution"):
            write_image(d / f"{key}.nii.gz", unc[key].astype(np.float32), grid)
            files.append(f"{key}.nii.gz")
    if "model E*" in ch.fields:
        mis = np.linalg.norm(ch.fields["model E*"] - ch.fields["registration"], axis=-1)
        write_image(d / "chain_misfit.nii.gz", np.where(lungs, mis, 0.0).astype(np.float32),
                    grid)
        files.append("chain_misfit.nii.gz")
    if ch.validation is not None:
        from voxlung.validation import write_validation

        written = write_validation(ch.validation, d, stem="validation")
        files += [Path(p).name for p in written.values()]
    say("drawing the chain's figures")
    figs = _write_figures(ch, d)
    files += figs + chain_inclusion_files(ch, d)
    write_text_atomic(d / "report.md", chain_markdown(ch, figs, headline=headline,
                                                      warnings=warnings))
    files.append("report.md")
    return files


def _fmt(v, nd=3):
    if v is None:
        return "—"
    if isinstance(v, float):
        return sig(v, nd)
    return str(v)


def _error_value(key: str, v) -> str:
    """A cell of the E-against-truth table, with its unit."""
    if v is None:
        return "—"
    if "relative_error" in key:
        return percent(v)
    if "log10" in key:
        return f"{sig(v)} decades"
    if "correlation" in key:
        return f"{sig(v)} (−1 to 1)"
    return _fmt(v)


def chain_markdown(ch, figures=(), *, headline: list[str] | None = None,
                   warnings: list[str] | None = None) -> str:
    """The chain's ``report.md`` (figures referenced by file name).

    Parameters
    ----------
    ch : voxlung.pipeline.chain.ChainResult
    figures : sequence of str
        The figure files to show.
    headline : list of str, optional
        The five headline lines (:func:`voxlung.report.headline.headline_lines`) the run
        folder's ``summary.md`` opens with too; default: the chain's own.
    warnings : list of str, optional
        Every warning the command printed: a Warnings section lists them all.
    """
    if headline is None:
        headline = headline_lines(None, ch)
    L = [f"# voxlung report: {ch.scene.name}", ""]
    if ch.scene.description:
        L += [ch.scene.description, ""]
    L += headline + ["", "The breathing cycle of the same scene (effects, loads, results, "
                     "solver) is explained in summary.md, which opens with the same headline.",
                     ""]
    L += (_steps_md(ch) + _modulus_md(ch) + _uncertainty_md(ch) + chain_inclusions_md(ch)
          + _model_check_md(ch) + _landmarks_md(ch))
    if figures:
        L += ["## Figures", ""]
        L += [f"![{Path(p).stem}]({p})" for p in figures]
        L.append("")
    if warnings:
        L += ["## Warnings", ""] + [f"- {w}" for w in warnings] + [""]
    return "\n".join(L)


def _steps_md(ch) -> list[str]:
    """The chain's table: one row per step with its result and time."""
    c, t, f = ch.calibration, ch.timings_s, ch.fusion
    jac = ch.registration.diagnostics.get("jacobian") or {}
    L = ["## Chain", "",
         "phases → registration → forward model (homogeneous E₀, calibrated Δp) → fusion → "
         "inverse E* → forward model with E* → landmark validation.", "",
         "| step | result | time (s) |", "|---|---|---|"]
    folding = jac.get("folding_fraction")
    L.append(f"| registration ({ch.spec.registration_preset}) | volume change "
             f"{sig(c['volume_change_ml'])} mL, det J min {_fmt(jac.get('min'))}, folding "
             f"{percent(folding) if folding is not None else '—'} of the lung voxels | "
             f"{_fmt(t.get('registration'))} |")
    kin = c.get("kinematics", "linear")
    model = ("linear" if kin == "linear" else
             f"large-deformation (SVK, {c.get('nonlinear_solves')} solves to calibrate; linear "
             f"guess {c.get('pleural_pressure_linear_Pa', float('nan')):+.1f} Pa)")
    L.append(f"| forward model E₀ = {sig(ch.E0_Pa)} Pa, {model} | calibrated pleural Δp = "
             f"{ch.pressure_Pa:+.1f} Pa ({sig(c['volume_per_Pa_ml'])} mL/Pa linear) | "
             f"{_fmt(t.get('forward_E0'))} |")
    L.append(f"| fusion | α = {sig(f.alpha)} ({f.alpha_rule or 'given'}), β = {f.beta:g} mm², "
             f"{f.method}, {f.iterations} CG iterations | {_fmt(t.get('fusion'))} |")
    if ch.estimate is not None:
        e = ch.estimate
        stages = " → ".join(str(p.get("kind", p)) if isinstance(p, dict) else str(p)
                            for p in e.parameterisation)
        L.append(f"| inverse E* ({stages}) | RMS misfit {sig(e.misfit_rms_mm)} mm, "
                 f"{e.n_forward} forward + {e.n_adjoint} adjoint solves, regularisation "
                 f"{e.regularisation.get('kind')} weight {_fmt(e.regularisation.get('weight'))}"
                 f" ({e.regularisation.get('rule', '')}) | {_fmt(t.get('inverse'))} |")
        L.append(f"| forward model E* | | {_fmt(t.get('forward_E_star'))} |")
    L += ["", f"E* assumes the pleural pressure change Δp = {ch.pressure_Pa:+.1f} Pa (calibrated "
          "so that the homogeneous model reaches the registered volume change); displacements "
          "fix E only up to the scale of the load. In the linear drained model the weight "
          "acts alike in both phases and cancels from the phase-to-phase motion."
          + ("" if kin == "linear" else " Every model of this chain and the inverse are "
             "large-deformation (St Venant–Kirchhoff, the pleural pressure on the deformed "
             "pleura)."), ""]
    return L


def _modulus_md(ch) -> list[str]:
    inv = ch.summary().get("inverse")
    if not inv:
        return []
    es = inv["E_star_Pa"]
    L = ["## Young's modulus E*", "",
         f"E* median {sig(es['median'])} Pa (5–95 %: {sig(es['p5'])}–{sig(es['p95'])} Pa).",
         ""]
    err = inv.get("E_error_vs_truth")
    if err:
        L += ["| against the phantom's truth E | value |", "|---|---|"]
        L += [f"| {k.replace('_', ' ')} | {_error_value(k, v)} |" for k, v in err.items()]
        L += ["", "The phantom's breathing motion is its analytic model (not made by this "
              "mechanical model), so E* is the modulus that makes the pressure-loaded model "
              "reproduce that motion, not a recovery of the phantom's E; the inverse's "
              "accuracy on data a mechanical truth made is measured by `voxlung bench "
              "inverse`.", ""] if ch.scene.volume.motion != "mechanical" else [
              "", "The phantom's motion was made by voxlung's forward model with its true E "
              "on a 2× finer lattice: the scale of E* follows the calibrated Δp, and E* "
              "against the truth measures the recovery of E.", ""]
    return L


def _uncertainty_md(ch) -> list[str]:
    """The posterior of log E: its cost, the effective parameters and where E is not
    identifiable (per lung and third)."""
    unc = getattr(ch, "uncertainty", None)
    if unc is None:
        return []
    u = unc["summary"]
    ident = u["identifiability"]
    lam = u["eigenvalues"]
    L = ["## Uncertainty of E*", "",
         f"Laplace posterior of log E around E* on the {u.get('lattice', 'inverse lattice')} "
         f"(rank {u['rank']} + oversampling {u['oversampling']}: {u['n_hessian_products']} "
         f"Gauss–Newton Hessian products, each a tangent and an adjoint solve, "
         f"{sig(u['time_s'])} s). The data determine {sig(u['effective_parameters'])} of "
         f"{u['n_parameters']} parameters (trace of the model resolution matrix); the "
         f"eigenvalues fall from {sig(lam[0]) if lam else '—'} to "
         f"{sig(lam[-1]) if lam else '—'} (the rank captures the data's information when the "
         "last is well below 1). Median posterior sd of ln E: "
         f"{sig(u['std_logE_quantiles']['median'])} (a factor "
         f"{sig(float(np.exp(u['std_logE_quantiles']['median'])))} on E).", "",
         f"**E is not identifiable on {percent(ident['fraction'])} of the lungs** (rule: "
         f"{ident['rule']}; hatched in E_uncertainty.png; maps E_std.nii.gz and "
         "E_resolution.nii.gz). Of the lungs, "
         f"{percent(ident['unconstrained_fraction'])} are not constrained by the data (the "
         f"sd stays near the prior's) and {percent(ident['unresolved_fraction'])} not resolved "
         f"at a scale of ~{ident.get('resolution_scale_mm', 20):g} mm (a change of E over a "
         "box that wide is recovered there at less than half: E* is a smoother average).",
         ""]
    if lam and lam[-1] >= 1.0:
        L += [f"**The rank is too low for these data**: the last eigenvalue kept, "
              f"{sig(lam[-1])}, is above 1, so directions the data still inform were cut. "
              "The sd above is an upper bound, the resolution a lower bound, and the "
              "not-identifiable fraction an upper bound; raise [inverse] uncertainty_rank "
              "for a sharper answer.", ""]
    if ident["by_region"]:
        L += ["| region | voxels | not identifiable | not constrained | not resolved | "
              "median sd of ln E | median resolution |",
              "|---|---:|---:|---:|---:|---:|---:|"]
        L += [f"| {n} | {r['voxels']} | {percent(r['fraction'])} | "
              f"{percent(r['unconstrained_fraction'])} | {percent(r['unresolved_fraction'])} | "
              f"{sig(r['std_logE_median'])} | {sig(r['resolution_median'])} |"
              for n, r in ident["by_region"].items()]
        L.append("")
    loose = [n for n, r in ident["by_region"].items() if r["unconstrained_fraction"] >= 0.5]
    blurred = [n for n, r in ident["by_region"].items()
               if r["unresolved_fraction"] >= 0.5 and n not in loose]
    if loose:
        L += [f"The data do not constrain E on most of the {', '.join(loose)}: E* there "
              "reflects the prior (smoothness and the starting modulus), not the data.", ""]
    if blurred:
        L += [f"On most of the {', '.join(blurred)} the data fix only smoothed averages of E, "
              "not its value voxel by voxel.", ""]
    return L


def _model_check_md(ch) -> list[str]:
    """The model check: the verdict, the discrepancy ratio's parts and the misfit per
    region."""
    from voxlung.pipeline.chain import model_check_message

    c = getattr(ch, "model_check", None)
    if c is None:
        return []
    verdict = ("The model explains the motion." if c["explains_motion"] else
               "**The model does not explain the motion: E* is not a material property "
               "here.**")
    L = ["## Model check", "", verdict, "",
         model_check_message(c)[0].upper() + model_check_message(c)[1:] + ".", "",
         f"Misfit: the RMS over the lungs of |u(E*) − u_dir| (the forward model with E* "
         f"against the registered field), {sig(c['misfit_rms_mm'])} mm. Registration's expected "
         f"error: √3 σ = {sig(c['noise_mm'])} mm for σ = {sig(c['noise_per_component_mm'])} mm "
         "per component, the noise level the fusion's discrepancy rule uses (the scene's "
         "fusion.noise_mm, or a tenth of the voxel size). Discrepancy ratio "
         f"{sig(c['ratio'])}; the model is said to explain the motion up to a ratio of "
         f"{c['threshold']:g} (a model that explains it leaves about the registration's "
         "error, ratio ≈ 1). The misfit per voxel is in chain_misfit.nii.gz.", ""]
    if c["by_region"]:
        L += ["| region | voxels | RMS misfit (mm) | ratio to the expected error | share of "
              "the squared misfit |", "|---|---:|---:|---:|---:|"]
        L += [f"| {n} | {r['voxels']} | {sig(r['misfit_rms_mm'])} | {sig(r['ratio'])} | "
              f"{percent(r['share'])} |" for n, r in c["by_region"].items()]
        L.append("")
    return L


def _landmarks_md(ch) -> list[str]:
    """The validation's tables as sections of this report: its own title and notes (the
    chain's Δp and E₀, stated above) dropped, each table one ``##`` section."""
    tab = ch.validation
    if tab is None or not hasattr(tab, "to_markdown"):
        return []
    out, in_tables = ["## Landmark errors", ""], False
    for line in tab.to_markdown().splitlines():
        if line.startswith("# "):
            continue
        if line.startswith("## "):
            in_tables = True
            head = line[3:]
            if head.startswith("Per "):
                head = "Landmark errors " + head[0].lower() + head[1:]
            out.append("## " + head)
        elif not in_tables and line.startswith("- "):
            continue
        else:
            out.append(line)
    return re.sub(r"\n{3,}", "\n\n", "\n".join(out)).strip("\n").split("\n") + [""]
