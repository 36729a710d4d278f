"""The five-line headline that opens ``summary.md`` and ``report.md``, and number formats.

The headline says, in this order: what ran; the calibrated breath (tidal volume in mL at a
pleural pressure change Δp in Pa); the landmark error of the final field (mm); the Young's
modulus E* (Pa), and when the chain's model check fails
(:func:`voxlung.pipeline.chain.model_check`) that E* is not a material property there; how
many warnings the run printed. Both reports open with the same lines,
so a reader of either learns the same first.

Numbers are rounded to three significant figures (:func:`sig`), fractions are given in
per cent (:func:`percent`), and every number carries its unit.
"""

from __future__ import annotations

import math

import numpy as np

from voxlung.scene.breathing import CM_H2O_PA

__all__ = ["sig", "percent", "headline_lines", "chain_headline", "final_field", "FIELD_ORDER"]

#: the chain's fields, the last one present is the chain's answer (its "final field")
FIELD_ORDER = ("registration", "model E0 (homogeneous)", "fused", "model E*")


def sig(v, n: int = 3, *, sign: bool = False) -> str:
    """``v`` rounded to ``n`` significant figures, without exponent between 1e-4 and 1e6.

    Trailing zeros are dropped. Examples: 0.43712891 → ``0.437``, 2926.4 → ``2930``, 400.0
    → ``400``, 9.80665 → ``9.81``, 2.1e-06 → ``2.1e-06``; ``sign`` adds ``+`` to positive
    numbers. None → ``—``.
    """
    if v is None:
        return "—"
    v = float(v)
    if not math.isfinite(v):
        return str(v)
    plus = "+" if sign else ""
    if v == 0.0:
        return "0"
    e = math.floor(math.log10(abs(v)))
    if e < -4 or e >= 6:
        return f"{v:{plus}.{n}g}"
    r = round(v, n - 1 - e)
    if r != 0 and math.floor(math.log10(abs(r))) > e:  # 999.6 → 1000
        e += 1
    out = f"{r:{plus}.{max(0, n - 1 - e)}f}"
    return out.rstrip("0").rstrip(".") if "." in out else out


def percent(fraction, n: int = 3) -> str:
    """A fraction as per cent with ``n`` significant figures: 0.000281 → ``0.0281 %``."""
    if fraction is None:
        return "—"
    return f"{sig(100.0 * float(fraction), n)} %"


def final_field(names) -> str | None:
    """The chain's answer among the validated ``names``: the model with E* when the chain
    estimated one, else the fused field, else the registration."""
    present = [n for n in FIELD_ORDER if n in names]
    return present[-1] if present else None


def chain_headline(chain) -> dict:
    """The chain's headline numbers (landmark error per field, E* error, times).

    Parameters
    ----------
    chain : voxlung.pipeline.chain.ChainResult

    Returns
    -------
    dict
        ``pleural_pressure_Pa``, ``E0_Pa``, ``fusion_alpha``, ``timings_s`` and, where they
        exist, ``landmark_error_mm`` (field → mean error, mm),
        ``E_star_median_relative_error_vs_truth``, ``inverse_misfit_rms_mm`` and
        ``model_check`` (:func:`voxlung.pipeline.chain.model_check`: the discrepancy ratio,
        whether the model explains the motion, the misfit per region).
    """
    h = {"pleural_pressure_Pa": chain.pressure_Pa, "E0_Pa": chain.E0_Pa,
         "fusion_alpha": chain.fusion.alpha, "timings_s": chain.timings_s}
    if chain.validation is not None:
        from voxlung.validation import overall_errors

        h["landmark_error_mm"] = {n: v["mean"] for n, v in
                                  overall_errors(chain.validation).items()}
    err = chain.E_error()
    if err is not None:
        h["E_star_median_relative_error_vs_truth"] = err["median_relative_error"]
    if chain.estimate is not None:
        h["inverse_misfit_rms_mm"] = chain.estimate.misfit_rms_mm
    check = getattr(chain, "model_check", None)
    if check is not None:
        h["model_check"] = check
    unc = getattr(chain, "uncertainty", None)
    if unc is not None:
        u = unc["summary"]
        h["uncertainty"] = {k: u[k] for k in ("rank", "n_hessian_products", "time_s",
                                              "effective_parameters", "n_parameters")}
        h["uncertainty"]["not_identifiable_fraction"] = u["identifiability"]["fraction"]
        h["uncertainty"]["not_identifiable_by_region"] = {
            n: r["fraction"] for n, r in u["identifiability"]["by_region"].items()}
    return h


def _what_ran(command, report, chain) -> str:
    scene = chain.scene if chain is not None else None
    name = report["scene"]["name"] if report is not None else scene.name
    model = (report["model"]["description"] if report is not None
             else chain.model.description)
    lung_ml = (report["model"]["lung_volume_ml"] if report is not None
               else chain.model.lung_volume_ml)
    parts = []
    if report is not None:
        t = report["times_s"]
        parts.append(f"the breathing cycle ({t['outputs']} output times, {sig(t['start'])}–"
                     f"{sig(t['end'])} s)")
    if chain is not None:
        steps = "registration → model → fusion" + (" → E*" if chain.estimate is not None
                                                    else "")
        if chain.validation is not None:
            steps += " → landmark validation"
        parts.append(f"the chain {steps}")
    who = f"`{command}`, scene" if command else "scene"
    return (f"- **What ran**: {who} “{name}” on {model}, lungs {sig(lung_ml)} mL: "
            + " and ".join(parts) + ".")


def _breath(report, chain) -> str:
    bits = []
    if report is not None:
        c = report["calibration"]
        dp = c["peak_pressure_Pa"]
        how = f", calibrated to {sig(c['target_volume_ml'])} mL" if c["mode"] != "none" else ""
        if c.get("breath") == "deflation":
            bits.append(f"**deflation**: the lungs lose {sig(-c['volume_change_ml'])} mL "
                        "below the reference volume (the pleural pressure rises)")
        bits.append(f"tidal volume {sig(c['tidal_volume_ml'])} mL at a pleural pressure change "
                    f"Δp = {dp:+.1f} Pa ({sig(dp / CM_H2O_PA, sign=True)} cmH₂O){how}; "
                    f"compliance {sig(c['compliance_ml_per_cmh2o'])} mL/cmH₂O")
    if chain is not None:
        vol = chain.calibration.get("volume_change_ml")
        bits.append(f"the chain's model (E₀ = {sig(chain.E0_Pa)} Pa): Δp = "
                    f"{chain.pressure_Pa:+.1f} Pa"
                    + (f" for the registered volume change {sig(vol)} mL" if vol is not None
                       else ""))
    return "- **Calibrated breath**: " + "; ".join(bits) + "."


def _landmarks(chain) -> str:
    lm = {} if chain is None or chain.validation is None else (
        chain_headline(chain)["landmark_error_mm"])
    fin = final_field(lm)
    if fin is None:
        return ("- **Landmark error of the final field**: not measured (the scene has no "
                "chain with landmark targets).")
    others = [f"{n} {lm[n]:.2f} mm" for n in ("registration", "fused", "no motion")
              if n in lm and n != fin]
    return (f"- **Landmark error of the final field** ({fin}): {lm[fin]:.2f} mm mean over "
            f"{chain.validation.n} landmarks" + (f" ({', '.join(others)})" if others else "")
            + ".")


def _modulus(report, chain) -> str:
    if chain is not None and chain.estimate is not None:
        e = chain.E_star[chain.model.lungs]
        line = (f"- **Young's modulus**: E* median {sig(np.median(e))} Pa (5–95 %: "
                f"{sig(np.percentile(e, 5))}–{sig(np.percentile(e, 95))} Pa), for the "
                f"assumed Δp = {chain.pressure_Pa:+.1f} Pa")
        err = chain.E_error()
        if err is not None:
            line += (f"; median relative error against the phantom's E "
                     f"{percent(err['median_relative_error'])}")
        check = getattr(chain, "model_check", None)
        if check is not None and not check["explains_motion"]:
            line += (f"; **the model does not explain the motion** (misfit "
                     f"{sig(check['ratio'], 2)}× the registration's expected error, threshold "
                     f"{check['threshold']:g}×): E* is not a material property here")
        return line + "."
    if report is not None:
        n = report["numbers"]
        return (f"- **Young's modulus**: not estimated (no inverse); the model's E has mean "
                f"{sig(n['E_mean_Pa'])} Pa, coefficient of variation {percent(n['E_cv'])}.")
    return "- **Young's modulus**: E* not estimated (the chain has no inverse)."


def _warnings(caught) -> str:
    if caught is None:
        return "- **Warnings**: not collected (the report was written without a command)."
    if not caught:
        return "- **Warnings**: none."
    first = caught[0] if len(caught[0]) <= 160 else caught[0][:157] + "..."
    more = (f" (and {len(caught) - 1} more; the Warnings section and report.json list them "
            "all)" if len(caught) > 1 else "")
    return f"- **Warnings**: {len(caught)}: {first}{more}"


def headline_lines(report: dict | None = None, chain=None, *, command: str | None = None,
                   caught_warnings: list[str] | None = None) -> list[str]:
    """The five headline lines (markdown bullets) of a run.

    Parameters
    ----------
    report : dict, optional
        The breathing cycle's report (:func:`voxlung.report.runfolder.run_report`); None for
        a chain alone.
    chain : voxlung.pipeline.chain.ChainResult, optional
    command : str, optional
        The command that ran (``"voxlung demo"``).
    caught_warnings : list of str, optional
        The warnings the command printed (None: not collected).

    Returns
    -------
    list of str
        Exactly five lines: what ran, the calibrated breath, the landmark error of the final
        field, the Young's modulus, the warnings.
    """
    if report is None and chain is None:
        raise ValueError("headline_lines needs a cycle report or a chain")
    return [_what_ran(command, report, chain), _breath(report, chain), _landmarks(chain),
            _modulus(report, chain), _warnings(caught_warnings)]
