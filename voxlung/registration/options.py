"""Settings of :func:`voxlung.register`: one frozen :class:`RegistrationOptions` and the named
presets as instances of it (the ``(name, {options})`` style of pyamg).

A run is declared by an options object, or by a preset name, changed with
:meth:`RegistrationOptions.replace`::

    from voxlung.registration import PRESETS, register

    opts = PRESETS["accurate"].replace(levels=4)
    result = register(fixed, moving, grid=grid, options=opts)
    result = register(fixed, moving, grid=grid, options="fast", mask_ring=0)  # the same way

Every field is checked when the object is made; a bad value is a
:class:`RegistrationOptionError` (an :class:`~voxlung.errors.InputError`) that names the key,
the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import numbers
from dataclasses import dataclass

import numpy as np

from voxlung.errors import InputError

__all__ = ["RegistrationOptions", "PRESETS", "RegistrationOptionError",
           "UnknownRegistrationOptionError", "resolve_options"]


class RegistrationOptionError(InputError):
    """A registration option outside what is allowed.

    Attributes
    ----------
    key : str
        The option's name (a :class:`RegistrationOptions` field, ``"preset"`` or
        ``"options"``).
    value : object
        The value given.
    allowed : str
        What the option accepts.
    """

    def __init__(self, key: str, value, allowed: str):
        super().__init__(f"registration option {key} = {value!r}: must be {allowed}")
        self.key, self.value, self.allowed = key, value, allowed


class UnknownRegistrationOptionError(RegistrationOptionError, TypeError):
    """A keyword that is no registration option (also a ``TypeError``, as an unexpected
    keyword argument was before the options object)."""

    def __init__(self, key: str, value=None):
        names = ", ".join(f.name for f in dataclasses.fields(RegistrationOptions))
        InputError.__init__(self, f"unknown registration option {key!r}; the options are: "
                            f"{names}")
        self.key, self.value, self.allowed = key, value, names


@dataclass(frozen=True)
class RegistrationOptions:
    """How :func:`voxlung.register` solves: pyramid, warps, sweeps, energy and its lung-CT
    terms, what it reports. The defaults are the ``"default"`` preset.

    The energy of a warp (:mod:`voxlung.registration._optical_flow`), on the lattice in mm,
    with ``ρ`` the linearised residual of brightness constancy and ``h_e`` the edge length::

        E(u) = Σ_x w(x) ψ(ρ(u)²) + α Σ_edges s_e φ(|∇u|²) |u_a − u_b|² / h_e²

    Attributes
    ----------
    levels : int >= 1
        Largest number of pyramid levels ``L`` (the coarsest still at least ``min_size``
        voxels along every halved axis).
    warps : int >= 1
        Linearisations (warps) of the data term per level.
    iterations : int >= 1
        Red-black SOR sweeps per warp.
    omega : float in (0, 2)
        SOR relaxation factor ω.
    alpha : float > 0
        Smoothness weight α, squared normalised-intensity units (independent of the spacing:
        gradients are per mm and the flow is in mm). Holds on images that are not CT;
        on CT (``normalize`` resolved to ``"hu"``) ``ct_alpha`` holds instead.
    ct_alpha : float > 0 or None
        α on CT images, coarser pyramid levels. On the density scale of CT (air 0, water 1)
        the parenchyma's texture has a far smaller contrast than a [0, 1] texture, so the
        same α smooths much more. None: ``alpha``.
    ct_alpha_finest : float > 0 or None
        α on the finest (input) level of CT images. None: ``ct_alpha``.
    model : {"quadratic", "tv"}
        Penalties ψ, φ: the identity (Horn–Schunck) or Charbonnier (robust L1 data term and
        TV smoothness, lagged weights).
    finest_level : int >= 0
        Stop at this pyramid level (0 = the input lattice) and resample the field up to the
        input grid; a level beyond the pyramid's depth means its coarsest level.
    min_size : int >= 1
        Fewest voxels along an axis that the pyramid still halves to.
    sliding : bool or None
        Smooth inside and outside the mask separately (``s_e = slide_weight`` across its
        boundary). None: True when a mask is given.
    slide_weight : float in [0, 1]
        Coupling ``s_e`` left across the mask boundary when sliding (0 = free sliding).
    normalize : {"auto", "hu", "minmax", "none"}
        Intensity normalisation (:func:`~voxlung.registration.normalize_intensities`) and
        the intensity-convention rule of :func:`~voxlung.register`.
    mass_preserving : bool
        Lagged mass-preserving data term ``ρ_M(X + u) det(I + ∇u) = ρ_F(X)`` (densities from
        HU). Superseded by ``density="local"``.
    density : {"none", "local"}
        ``"local"``: inside the mask, the warped moving image is scaled by the smooth local
        ratio of lung densities (window ``density_sigma_mm``), so parenchyma that is darker
        or brighter in the other phase (HU + 1000 ∝ 1/J) still matches. A lung-CT term.
    density_sigma_mm : float > 0
        Gaussian σ of that local density ratio, mm.
    median : bool
        Compartment-wise 3³ median of the flow after every warp, the outlier guard (no voxel
        jumps tens of mm in the textureless airway lumen). A lung-CT term.
    data_norm : float >= 0
        ζ of the normalised data term, weight ``ζ² / (|∇I|² + ζ²)`` (per mm on the density
        scale; 0.025 = 25 HU/mm), so pleura and vessel walls stop dominating the
        parenchyma's texture. 0 = off. A lung-CT term.
    edge_data : float in [0, 1]
        Data weight ``w`` in the one-voxel layer on both sides of the mask boundary (only
        with ``sliding``; 1 = off): there the samples mix lung and chest wall that slide
        along each other. A lung-CT term.
    mask_ring : int >= 0
        On the finest level of CT images with ``sliding``, the lung compartment grown by
        this many face-neighbour layers (a segmented mask misses lung at its edge); 0 = off.
        Pass 0 with an exact (not segmented) mask.
    ring_data : float in [0, 1]
        Data weight ``w`` in that ring.
    ring_eps : float >= 0
        ε of the ring's robust weight ``ε² / (ρ² + ε²)`` (density units; 0.1 = 100 HU), so
        the chest wall's texture that does not move with the lung stops dragging it; 0 = off.
    dtype : {float32, float64}
        Working precision (stored as a :class:`numpy.dtype`).
    inverse_consistency : bool
        Also register moving → fixed and report the inverse-consistency error.
    diagnostics : bool
        Compute Jacobian, residual and mask statistics (τ is always computed).

    Notes
    -----
    The lung-CT terms (``density``, ``median``, ``data_norm``, ``edge_data``, ``mask_ring``)
    act only on images normalised as CT; other images (e.g. synthetic textures in [0, 1])
    are registered without them, and ``diagnostics["hu_terms"]`` says what ran. The presets'
    values were chosen on the registration evaluation set
    (``benchmarks/registration_eval.py``); the reasons are in :data:`PRESETS`.
    """

    levels: int = 5
    warps: int = 4
    iterations: int = 12
    omega: float = 1.9
    alpha: float = 0.02
    ct_alpha: float | None = 0.005
    ct_alpha_finest: float | None = 0.003
    model: str = "quadratic"
    finest_level: int = 0
    min_size: int = 8
    sliding: bool | None = None
    slide_weight: float = 0.0
    normalize: str = "auto"
    mass_preserving: bool = False
    density: str = "local"
    density_sigma_mm: float = 24.0
    median: bool = True
    data_norm: float = 0.025
    edge_data: float = 0.3
    mask_ring: int = 1
    ring_data: float = 0.3
    ring_eps: float = 0.1
    dtype: np.dtype = np.dtype(np.float32)
    inverse_consistency: bool = False
    diagnostics: bool = True

    def __post_init__(self):
        for key, lo in (("levels", 1), ("warps", 1), ("iterations", 1), ("finest_level", 0),
                        ("min_size", 1), ("mask_ring", 0)):
            self._set(key, _integer(key, getattr(self, key), lo))
        for key in ("median", "mass_preserving", "inverse_consistency", "diagnostics"):
            self._set(key, _boolean(key, getattr(self, key)))
        if self.sliding is not None:
            self._set("sliding", _boolean("sliding", self.sliding))
        _positive("alpha", self.alpha)
        for key in ("ct_alpha", "ct_alpha_finest"):
            if getattr(self, key) is not None:
                _positive(key, getattr(self, key))
        _positive("density_sigma_mm", self.density_sigma_mm)
        self._set("omega", _in_range("omega", self.omega, 0.0, 2.0, closed=False))
        self._set("data_norm", _non_negative("data_norm", self.data_norm))
        self._set("ring_eps", _non_negative("ring_eps", self.ring_eps))
        for key in ("edge_data", "ring_data"):
            self._set(key, _in_range(key, getattr(self, key), 0.0, 1.0))
        _in_range("slide_weight", self.slide_weight, 0.0, 1.0)
        for key, choices in (("model", ("quadratic", "tv")), ("density", ("none", "local")),
                             ("normalize", ("auto", "hu", "minmax", "none"))):
            if getattr(self, key) not in choices:
                raise RegistrationOptionError(key, getattr(self, key),
                                              "one of " + ", ".join(map(repr, choices)))
        self._set("dtype", _float_dtype(self.dtype))

    def _set(self, key: str, value) -> None:
        object.__setattr__(self, key, value)  # the checked value in its canonical type

    def replace(self, **changes) -> RegistrationOptions:
        """A copy with ``changes`` (:func:`dataclasses.replace`), checked again.

        An ``alpha`` given without ``ct_alpha`` holds on every image (``ct_alpha`` and
        ``ct_alpha_finest`` become None), and an ``alpha`` or ``ct_alpha`` given without
        ``ct_alpha_finest`` holds on every level (``ct_alpha_finest`` becomes None).

        Raises
        ------
        UnknownRegistrationOptionError
            A key that is no field.
        RegistrationOptionError
            A value outside what its field allows.
        """
        names = {f.name for f in dataclasses.fields(self)}
        for key, value in changes.items():
            if key not in names:
                raise UnknownRegistrationOptionError(key, value)
        if "alpha" in changes and "ct_alpha" not in changes:
            changes["ct_alpha"] = None
        if ("alpha" in changes or "ct_alpha" in changes) and "ct_alpha_finest" not in changes:
            changes["ct_alpha_finest"] = None
        return dataclasses.replace(self, **changes)

    def resolved(self) -> RegistrationOptions:
        """The values a run uses: ``ct_alpha`` and ``ct_alpha_finest`` filled in from the
        α they follow, ``finest_level`` at most ``levels - 1``."""
        ct_alpha = self.alpha if self.ct_alpha is None else self.ct_alpha
        finest = ct_alpha if self.ct_alpha_finest is None else self.ct_alpha_finest
        return dataclasses.replace(self, ct_alpha=ct_alpha, ct_alpha_finest=finest,
                                   finest_level=min(self.finest_level, self.levels - 1))

    def as_dict(self) -> dict:
        """The fields as a JSON-ready dict (``dtype`` as its name)."""
        out = dataclasses.asdict(self)
        out["dtype"] = str(self.dtype)
        return out


def _integer(key: str, value, lo: int) -> int:
    ok = (isinstance(value, numbers.Integral) and not isinstance(value, bool | np.bool_)) or (
        isinstance(value, float) and value.is_integer())
    if not ok or int(value) < lo:
        raise RegistrationOptionError(key, value, f"an integer >= {lo}")
    return int(value)


def _boolean(key: str, value) -> bool:
    if isinstance(value, bool | np.bool_) or (isinstance(value, numbers.Integral)
                                               and value in (0, 1)):
        return bool(value)
    raise RegistrationOptionError(key, value, "True or False")


def _real(key: str, value, allowed: str) -> float:
    if isinstance(value, bool | np.bool_) or not isinstance(value, numbers.Real):
        raise RegistrationOptionError(key, value, allowed)
    return float(value)


def _positive(key: str, value) -> None:
    allowed = "a finite number > 0"
    x = _real(key, value, allowed)
    if not (np.isfinite(x) and x > 0):
        raise RegistrationOptionError(key, value, allowed)


def _non_negative(key: str, value) -> float:
    allowed = "a finite number >= 0"
    x = _real(key, value, allowed)
    if not (np.isfinite(x) and x >= 0):
        raise RegistrationOptionError(key, value, allowed)
    return x


def _in_range(key: str, value, lo: float, hi: float, *, closed: bool = True) -> float:
    allowed = f"a number in [{lo:g}, {hi:g}]" if closed else f"a number in ({lo:g}, {hi:g})"
    x = _real(key, value, allowed)
    inside = (lo <= x <= hi) if closed else (lo < x < hi)
    if not inside:
        raise RegistrationOptionError(key, value, allowed)
    return x


def _float_dtype(value) -> np.dtype:
    try:
        dt = np.dtype(value)
    except TypeError:
        dt = None
    if dt not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise RegistrationOptionError("dtype", value, "float32 or float64")
    return dt


#: Named settings, as :class:`RegistrationOptions`. Each uses, on CT images, the lung-CT
#: terms: the data term that absorbs the lung's density change (``density="local"``), the
#: compartment-wise median after every warp, a normalised data term (``data_norm``), a
#: weaker data term in the mask's boundary layer (``edge_data``) and its own α
#: (``ct_alpha``). ``default`` and ``accurate`` add a 24 mm density window and, on the finest
#: level, the lung grown by one voxel with a robust data weight in the ring (``mask_ring``,
#: ``ring_data``, ``ring_eps``) and their own α there (``ct_alpha_finest``). ``fast`` stops
#: at half resolution (``finest_level=1``). All chosen on the registration evaluation set
#: (``benchmarks/registration_eval.py``: POPI texture at 3.9 mm, four motion models with and
#: without density change), where they are ordered by accuracy (mean endpoint error over
#: its eight pairs: ``fast`` the least accurate, ``accurate`` the most; that script runs
#: SimpleITK demons beside them). ``default`` runs 12 SOR sweeps per warp at ω = 1.9 (as
#: accurate there as more sweeps at ω = 1.8), ``accurate`` 6 warps of 20 sweeps at ω = 1.9.
#: Each lung-CT term was kept because it lowered the mean endpoint error on that set:
#: ``ct_alpha`` below α (a smaller one was no better); ``edge_data`` 0.3 on the pairs
#: without density change (0, no data in the layer, was worse); the 24 mm density window
#: against 12 mm on the mechanical pair; the ring with its robust weight and
#: ``ct_alpha_finest`` on the random-field pair.
PRESETS: dict[str, RegistrationOptions] = {
    "fast": RegistrationOptions(
        levels=4, warps=3, iterations=20, omega=1.8, alpha=0.02, ct_alpha=0.005,
        ct_alpha_finest=None, model="quadratic", finest_level=1, density="local",
        density_sigma_mm=12.0, median=True, data_norm=0.025, edge_data=0.3, mask_ring=0,
        ring_data=0.0, ring_eps=0.0),
    "default": RegistrationOptions(
        levels=5, warps=4, iterations=12, omega=1.9, alpha=0.02, ct_alpha=0.005,
        ct_alpha_finest=0.003, model="quadratic", finest_level=0, density="local",
        density_sigma_mm=24.0, median=True, data_norm=0.025, edge_data=0.3, mask_ring=1,
        ring_data=0.3, ring_eps=0.1),
    "accurate": RegistrationOptions(
        levels=5, warps=6, iterations=20, omega=1.9, alpha=0.02, ct_alpha=0.005,
        ct_alpha_finest=0.003, model="quadratic", finest_level=0, density="local",
        density_sigma_mm=24.0, median=True, data_norm=0.025, edge_data=0.3, mask_ring=1,
        ring_data=0.3, ring_eps=0.1),
}


def resolve_options(options=None, preset: str | None = None, **overrides):
    """The options a call of :func:`~voxlung.register` declares.

    Parameters
    ----------
    options : RegistrationOptions, str or None
        An options object or a name in :data:`PRESETS` (None: ``"default"``).
    preset : str, optional
        The name of a preset, the keyword of :func:`~voxlung.register` before the options
        object; give ``options`` or ``preset``, not both.
    **overrides
        Fields of :class:`RegistrationOptions`, applied with
        :meth:`RegistrationOptions.replace`; a value None means "not given" and is dropped.

    Returns
    -------
    base : RegistrationOptions
        The options object or preset before the overrides.
    options : RegistrationOptions
        ``base`` with the overrides.
    name : str or None
        The preset's name (None for an options object that is no preset).
    given : dict
        The overrides applied (None values dropped).
    """
    if preset is not None and options is not None:
        raise RegistrationOptionError("preset", preset, "left out when options is given")
    choice = preset if preset is not None else ("default" if options is None else options)
    if isinstance(choice, str):
        if choice not in PRESETS:
            raise RegistrationOptionError("options" if preset is None else "preset", choice,
                                          "one of " + ", ".join(map(repr, PRESETS)))
        base, name = PRESETS[choice], choice
    elif isinstance(choice, RegistrationOptions):
        base = choice
        name = next((k for k, v in PRESETS.items() if v == choice), None)
    else:
        raise RegistrationOptionError("options", choice, "a RegistrationOptions or one of "
                                      + ", ".join(map(repr, PRESETS)))
    given = {k: v for k, v in overrides.items() if v is not None}
    return base, (base.replace(**given) if given else base), name, given
