"""``register``'s settings are one frozen ``RegistrationOptions``; the presets are instances
of it; a bad option is a named error that says the key, the value and what is allowed; the
keyword calls of before give the same field as the options object (issue 24)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from voxlung.cases.registration import smooth_field_pair
from voxlung.errors import InputError
from voxlung.registration import (
    PRESETS,
    RegistrationOptionError,
    RegistrationOptions,
    UnknownRegistrationOptionError,
    register,
)

#: the presets' values as they were chosen on the registration evaluation set
PRESET_VALUES = {
    "fast": dict(levels=4, warps=3, iterations=20, omega=1.8, alpha=0.02, ct_alpha=0.005,
                 ct_alpha_finest=None, model="quadratic", finest_level=1, density="local",
                 density_sigma_mm=12.0, median=True, data_norm=0.025, edge_data=0.3,
                 mask_ring=0, ring_data=0.0, ring_eps=0.0),
    "default": dict(levels=5, warps=4, iterations=12, omega=1.9, alpha=0.02, ct_alpha=0.005,
                    ct_alpha_finest=0.003, model="quadratic", finest_level=0, density="local",
                    density_sigma_mm=24.0, median=True, data_norm=0.025, edge_data=0.3,
                    mask_ring=1, ring_data=0.3, ring_eps=0.1),
    "accurate": dict(levels=5, warps=6, iterations=20, omega=1.9, alpha=0.02, ct_alpha=0.005,
                     ct_alpha_finest=0.003, model="quadratic", finest_level=0,
                     density="local", density_sigma_mm=24.0, median=True, data_norm=0.025,
                     edge_data=0.3, mask_ring=1, ring_data=0.3, ring_eps=0.1),
}


def test_every_preset_is_a_frozen_options_instance_with_its_values():
    assert list(PRESETS) == ["fast", "default", "accurate"]
    for name, opts in PRESETS.items():
        assert isinstance(opts, RegistrationOptions), name
        assert {k: getattr(opts, k) for k in PRESET_VALUES[name]} == PRESET_VALUES[name]
        with pytest.raises(dataclasses.FrozenInstanceError):
            opts.levels = 2
    assert RegistrationOptions() == PRESETS["default"]


@pytest.mark.parametrize("key, value", [("iterations", -1), ("levels", 0), ("warps", 2.5),
                                        ("alpha", float("nan")), ("alpha", -1.0),
                                        ("ct_alpha", float("inf")), ("omega", 2.0),
                                        ("edge_data", 1.5), ("model", "l7"), ("dtype", "int16"),
                                        ("finest_level", -1), ("median", "yes"),
                                        ("normalize", "zscore")])
def test_a_bad_option_is_a_named_error_that_names_the_key(key, value):
    for make in (lambda: RegistrationOptions(**{key: value}),
                 lambda: PRESETS["fast"].replace(**{key: value})):
        with pytest.raises(RegistrationOptionError) as info:
            make()
        err = info.value
        assert isinstance(err, InputError) and isinstance(err, ValueError)
        assert err.key == key and key in str(err) and err.allowed in str(err)
        assert err.value is value


def test_an_unknown_option_is_a_named_error_from_register_and_replace():
    img = smooth_field_pair((12, 12, 12), amplitude_vox=0.5).fixed
    with pytest.raises(UnknownRegistrationOptionError, match="'iteration'") as info:
        register(img, img, iteration=5)
    assert info.value.key == "iteration" and "iterations" in str(info.value)
    assert isinstance(info.value, TypeError) and isinstance(info.value, InputError)
    with pytest.raises(UnknownRegistrationOptionError, match="'smoothness'"):
        PRESETS["default"].replace(smoothness=1.0)


def test_bad_preset_names_and_both_options_and_preset_are_refused():
    img = smooth_field_pair((12, 12, 12), amplitude_vox=0.5).fixed
    with pytest.raises(RegistrationOptionError, match="'slow'") as info:
        register(img, img, preset="slow")
    assert info.value.key == "preset"
    with pytest.raises(RegistrationOptionError) as info:
        register(img, img, options="slow")
    assert info.value.key == "options"
    with pytest.raises(RegistrationOptionError) as info:
        register(img, img, options=PRESETS["fast"], preset="fast")
    assert info.value.key == "preset"


def test_replace_carries_the_explicit_alpha_rule():
    """An explicit α holds on every image and level unless the CT α's are given too."""
    d = PRESETS["default"]
    r = d.replace(alpha=0.03).resolved()
    assert (r.alpha, r.ct_alpha, r.ct_alpha_finest) == (0.03, 0.03, 0.03)
    r = d.replace(ct_alpha=0.004).resolved()
    assert (r.alpha, r.ct_alpha, r.ct_alpha_finest) == (0.02, 0.004, 0.004)
    r = d.replace(alpha=0.03, ct_alpha=0.001).resolved()
    assert (r.ct_alpha, r.ct_alpha_finest) == (0.001, 0.001)
    r = d.replace(ct_alpha_finest=0.002).resolved()
    assert (r.ct_alpha, r.ct_alpha_finest) == (0.005, 0.002)
    assert PRESETS["fast"].resolved().ct_alpha_finest == 0.005
    assert d.replace(levels=2).resolved().finest_level == 0
    assert PRESETS["fast"].replace(levels=1).resolved().finest_level == 0


def test_keywords_presets_and_options_objects_give_the_same_field():
    """The keyword call of before, the preset name and the options object are one run."""
    p = smooth_field_pair((16, 16, 16), amplitude_vox=1.0, seed=3)
    kw = dict(levels=2, warps=2, iterations=8)
    by_keywords = register(p.fixed, p.moving, grid=p.grid, preset="fast", **kw)
    by_name = register(p.fixed, p.moving, grid=p.grid, options="fast", **kw)
    by_object = register(p.fixed, p.moving, grid=p.grid,
                         options=PRESETS["fast"].replace(**kw))
    for r in (by_name, by_object):
        assert np.array_equal(r.displacement, by_keywords.displacement)
        assert np.array_equal(r.confidence, by_keywords.confidence)
    assert by_keywords.options == by_name.options
    assert by_keywords.options["preset"] == "fast" and by_object.options["preset"] is None
    assert by_keywords.options["iterations"] == 8 and by_keywords.options["dtype"] == "float32"


def test_the_command_line_offers_the_presets_and_plain_help():
    from voxlung.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    reg = sub.choices["register"]
    preset = next(a for a in reg._actions if a.dest == "preset")
    assert list(preset.choices) == list(PRESETS) and preset.default == "default"
    for name in ("register", "segment"):
        text = sub.choices[name].format_help()
        for markup in ("``", ":func:", ":data:", ":class:", ":meth:", ":mod:"):
            assert markup not in text, (name, markup)
        for action in sub.choices[name]._actions:
            assert action.help, (name, action.dest)
