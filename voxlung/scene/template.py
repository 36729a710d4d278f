"""The commented scene template (``voxlung scene init``).

Every key at its default, every alternative one the parser (:mod:`voxlung.scene.parse`) and the
scene commands (``voxlung run``, ``voxlung effects``, ``voxlung compare``) accept. The files it
names are those the repository makes or holds: a phantom written by ``voxlung phantom --out
phantom``, a run folder's ``volume.csv``, the example scenes under ``scenes/``.
"""

from __future__ import annotations

__all__ = ["scene_template"]


def scene_template() -> str:
    """A commented scene file with every key at its default (``voxlung scene init``)."""
    return _TEMPLATE


_TEMPLATE = '''\
# voxlung scene: what to simulate. Every key is optional; shown are the defaults.
# Units are in the key names (Pa, mm, mL, s, kg_m3, m2, Pa_s, Pa_per_mm, m_s2).
# Each effect is true, false or "auto"; `voxlung effects THIS.toml` shows the decisions.
# Files named below: `voxlung phantom --out phantom` writes the phantom's CT phases, labels,
# regions and E map into ./phantom; scenes/ in the repository holds worked examples.

[scene]
name = "my scene"
description = ""

[volume]
source = "phantom"          # "phantom" (embedded synthetic 4DCT) | "ct" | "4dct"
size = "quick"              # phantom: "tiny" (5 mm) | "quick" (2.5 mm) | "full" (1 x 1 x 2.5 mm)
seed = 0                    # phantom seed
# motion = "analytic"       # phantom: "analytic" (independent of the model) | "mechanical"
#                           # (voxlung's forward solve on a 2x finer lattice)
# E_truth = "default"       # phantom: "default" | "inclusions" (a gradient, stiff and soft
#                           # balls the CT does not show; scenes/mechanical_inclusions.toml)
# ct = "phantom/ct_phase05.nii.gz"   # source = "ct": one CT (file or DICOM folder), HU;
#                           # "data:NAME" names a sample-data file (scenes/popi_ct.toml)
# phases = ["phantom/ct_phase00.nii.gz", "phantom/ct_phase05.nii.gz"]  # source = "4dct"
# reference_phase = 5       # end-exhale: the model lives on this phase's grid; default 5 for
#                           # the phantom (phases 0-9), 1 with [volume.synthetic_motion], else 0
#                           # (for "4dct" an index into phases: 1 for the two above)
# inhale_phase = 0          # end-inhale (calibrate = "phases", the chain)
# [volume.synthetic_motion]  # source = "ct": a synthetic exhale phase (1) of the CT (0, taken
#                            # as end-inhale) by a known motion independent of the model
#                            # (scenes/popi_synthetic_breath.toml is a worked example)
# model = "analytic"         # "analytic" | "large"
# base_motion_mm = 15.0      # diaphragm excursion, mm (0-40)
# density_change = true      # exhaled lung HU follow mass preservation
# noise_hu = 15.0            # CT noise added to each phase (sigma, 0-500)
# seed = 0
# landmarks = 300            # validation landmarks with their exact motion (10-10000)
# coarsen = 2                # the phases' lattice: the warp's source block-averaged by this
# source_coarsen = 1         # the warp's source: the CT block-averaged by this first

[labels]
source = "auto"             # "auto": phantom labels or HU segmentation | "file"
# file = "phantom/labels.nii.gz"       # label image on the reference grid; the phantom's
#                                      # lungs are labels 1 (left) and 2 (right), as segment's
lung_values = [1, 2]        # label values that form the lungs (left, right)
# regions_file = "phantom/regions.nii.gz"   # anchor regions: 1 apex, 2 hilum
# allow_non_lung_mask = false  # accept lungs whose median HU is outside -950..-400

[material]
E = "phantom"               # a number (Pa) | "phantom" (source = "phantom") | "hu-rule" | "map"
E_preset = "gibson-ashby"   # hu-rule preset: "gibson-ashby" | "linear" | "seed"
# E_map = "phantom/E.nii.gz"          # E = "map": Young's modulus image, Pa
nu = 0.35                   # Poisson's ratio (-1 < nu <= 0.499)
density = "phantom"         # a number (kg/m3) | "hu" (rho = HU + 1000) | "phantom"
permeability_m2 = 1e-5      # Darcy permeability of parenchyma
air_viscosity_Pa_s = 1.83e-5
porosity = 0.99
air_density_kg_m3 = 1.205
law = "svk"                 # large-deformation law: "svk" | "neo-hookean" (no compressive limit)

[loading]
waveform = "seed"           # "seed" (inhale 2 s, exhale 3 s) | "sinusoid" | "csv"
# waveform_csv = "run/volume.csv"   # columns time_s, pressure_Pa (the volume.csv of a
#                                   # `voxlung run --out run` folder has them)
calibrate = "volume"        # "volume" | "phases" (two phases) | "none" (then give amplitude_Pa)
target_volume_ml = 500      # tidal volume change (calibrate = "volume"), mL
# amplitude_Pa = -300       # peak pleural-pressure change (negative inflates)
gravity_m_s2 = [0.0, 9.80665, 0.0]  # LPS; supine gravity points posterior (+y)
gravity_reference = "ct"    # "ct" (the CT shows the lung under its weight) | "unloaded"
                            # "ct": the cycle starts and ends at the CT; "unloaded": gravity
                            # is ramped onto the CT geometry (the cycle keeps the sag)
# gravity_ramp_s = 1.0      # "unloaded" only: gravity ramps in over this time

[constraints]
anchors = ["apex", "hilum"] # clamped regions: "apex", "hilum"
chest_wall_stiffness_Pa_per_mm = 50.0   # normal springs on the pleura (chest_wall effect)
chest_wall_faces = "costal" # "costal": all but the diaphragmatic surface | "all"
chest_wall_springs = "normal"  # "normal": along the smoothed pleural normal (the lung slides
                               # along the wall) | "axis": along each voxel face's axis

[effects]
heterogeneity = "auto"      # spatially varying E (off: the lung's mean E)
gravity = true              # body force rho g
chest_wall = "auto"         # pleural springs (on with gravity: they carry the weight)
poroelastic = "auto"        # Darcy air flow coupled to the tissue
nonlinear_geometry = "auto" # large deformation ("auto": on when the linear solve's peak strain
                            # exceeds 0.1; that cycle costs 13-30x the linear one, and the run
                            # says so with its estimate; false keeps the linear model)
inertia = "auto"            # dynamics

[time]
period_s = 5.0
inhale_s = 2.0
dt_s = 0.1                  # output interval (a run above 2000 output times needs --force)
cycles = 1
# output_times_s = [0.0, 2.0, 5.0]   # explicit output times instead of every dt_s

[solver]
# Every tolerance is relative and obeys one rule: 0 < tolerance <= 0.1.
method = "gmg"              # "gmg" | "amg" | "jacobi" | "direct"
rtol = 1e-8                 # linear solves (the cycle's patterns, Newmark steps, the chain)
maxiter = 500
# newton_rtol = 1e-8        # large-deformation Newton solves (default: rtol)
inverse_rtol = 1e-6         # the inverse's forward and adjoint solves
inverse_ftol = 1e-7         # relative objective change that ends an inverse stage
fusion_rtol = 1e-6          # the fusion's CG solve with the registration's confidence
fusion_maxiter = 500
calibration_rtol = 0.01     # the chain's large-deformation calibration: volume-change match
calibration_maxiter = 6     # nonlinear solves it may take

[output]
fields = true               # displacement at every output time (cycle.h5)
movie = true                # MP4 of coronal and axial slices (OpenCV)
landmarks = true            # landmark trajectories (phantom)

# --- The end-to-end chain (optional: any of these sections turns it on; needs two phases,
# and poroelastic and inertia off). Registration of the reference -> inhale phase, a forward
# model with a homogeneous E0 calibrated to the registered volume change, fusion, the inverse
# Young's modulus E*, the forward model with E*, and landmark tables (DESIGN 5, 7);
# scenes/full_pipeline.toml is a worked example.
# [registration]
# preset = "default"        # "fast" | "default" | "accurate"
# sliding = true            # smoothness separately inside/outside the lungs
# [fusion]
# alpha = "auto"            # data weight (dimensionless) or "auto"
# alpha_rule = "auto"       # "auto" (discrepancy with noise_mm) | "discrepancy" | "gcv" | "lcurve"
# noise_mm = "auto"         # registration error per component, mm ("auto": voxel size / 10)
# beta_mm2 = 4.0            # smoothness of the correction, mm2
# confidence = false        # final solve weighted by the registration's confidence tau (CG)
# [inverse]
# enabled = true
# coarsen = 2               # the inverse runs on a 2x coarser lattice (1-8)
# stages = ["regions", "blocks", "voxels"]   # or "adaptive" (blocks split where the data ask)
# block = 4                 # voxels per block edge (blocks stage, 2-64)
# maxiter = 30              # L-BFGS-B iterations per stage
# regularisation = "h1"     # "h1" | "tv"
# reg_weight = "auto"       # a number (dimensionless) or "auto"
# uncertainty = false       # the posterior of log E after E*: E_std/E_resolution.nii.gz
# uncertainty_rank = 40     # its rank, 1-500 (2 x (rank + 10) Hessian products)
# [validation]
# si_layers = 5             # SI layers per lung in the landmark tables
'''
