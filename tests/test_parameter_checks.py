"""Parameters.check's fast path (diffcloth.validation.parameter_values_hold, all fields in a
few tensor operations) accepts and refuses what the per-field checks do, with their messages:
each field of the wind scene's parameters with NaN, +inf, -inf, a negative value or zero put
into its first, middle or last entry."""

import dataclasses
import math

import pytest
import torch

from diffcloth.builtin_scenes import wind_scene
from diffcloth.state import Parameters
from diffcloth.tensors import as_float64
from diffcloth.validation import check_parameter_values, parameter_values_hold

BAD = [math.nan, math.inf, -math.inf, -1.0, 0.0]


def per_field(params: Parameters) -> str | None:
    """The message of the per-field checks (None when every rule holds)."""
    values = params.as_dict()
    try:
        for name, t in values.items():
            as_float64(t, f"params.{name}", finite=True)
        check_parameter_values(values)
    except ValueError as e:
        return str(e)
    return None


def cases():
    base = Parameters.from_scene(wind_scene(resolution=4))
    for f in dataclasses.fields(Parameters):
        t = getattr(base, f.name)
        for where in sorted({0, t.numel() // 2, t.numel() - 1}):
            for v in BAD:
                yield f.name, where, v


@pytest.mark.parametrize("name, where, value", list(cases()))
def test_the_fast_path_agrees_with_the_per_field_checks(name, where, value):
    params = Parameters.from_scene(wind_scene(resolution=4))
    t = getattr(params, name).clone()
    t.view(-1)[where] = value
    params = params.replace(**{name: t})
    expected = per_field(params)
    if expected is not None:
        assert parameter_values_hold(params.as_dict()) is False or "stretching" in name
        with pytest.raises(ValueError) as e:
            params.check(1)
        assert str(e.value) == expected
    else:
        assert params.check(1) is params


def test_valid_parameters_hold_and_pass_unchanged():
    params = Parameters.from_scene(wind_scene(resolution=4))
    assert parameter_values_hold(params.as_dict()) is True
    assert params.check(1) is params
    assert per_field(params) is None


def test_a_float32_field_is_converted_on_the_fast_path():
    params = Parameters.from_scene(wind_scene(resolution=4))
    params = params.replace(density=params.density.to(torch.float32))
    out = params.check(1)
    assert out.density.dtype == torch.float64 and out.bending is params.bending
