"""The generic config machinery (ssconv_jax/common/config.py) on small hand-made dataclasses."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ssconv_jax.common.config import (
    ConfigError,
    ConfigMixin,
    check_min_int,
    config_from_dict,
    config_to_dict,
)


@dataclasses.dataclass
class Inner(ConfigMixin):
    width: int = 8
    scale: float = 1.0


@dataclasses.dataclass
class Outer(ConfigMixin):
    name: str = "a"
    steps: int = 10
    rate: float | None = None
    devices: int | None = None
    sizes: tuple[int, ...] = (1, 2)
    pair: tuple[float, float] = (0.0, 1.0)
    flag: bool = False
    inner: Inner = dataclasses.field(default_factory=lambda: Inner(width=4))

    def __post_init__(self):
        if self.steps < 1:
            raise ValueError(f"Outer.steps must be >= 1, got {self.steps}")


def test_values_are_converted_losslessly():
    cfg = Outer.from_dict({"steps": "7", "rate": "1e-3", "devices": "2", "sizes": [3, 4],
                           "pair": ["0.5", 2], "flag": np.bool_(True), "name": "b"})
    assert (cfg.steps, cfg.rate, cfg.devices, cfg.sizes, cfg.pair, cfg.flag) == (7, 1e-3, 2, (3, 4),
                                                                                 (0.5, 2.0), True)
    assert Outer.from_dict({"steps": 3.0, "rate": None}).steps == 3
    assert Outer.from_dict(config_to_dict(cfg)) == cfg
    assert config_to_dict(cfg)["sizes"] == [3, 4]


def test_partial_nested_dict_keeps_the_fields_own_default():
    assert Outer.from_dict({"inner": {"scale": 2.0}}).inner == Inner(width=4, scale=2.0)


@pytest.mark.parametrize(("data", "message"), [
    ({"stepz": 1}, "Outer: unknown key(s) 'stepz'; known keys:"),
    ({"steps": True}, "Outer.steps: expected an int, got True"),
    ({"steps": 2.5}, "Outer.steps: expected an int, got 2.5"),
    ({"flag": 1}, "Outer.flag: expected true or false, got 1"),
    ({"rate": "fast"}, "Outer.rate: expected a number or null, got 'fast'"),
    ({"pair": [1.0]}, "Outer.pair: expected a list of 2 values"),
    ({"inner": {"width": "w"}}, "Outer.inner.width: expected an int, got 'w'"),  # the full key path
    ({"steps": 0}, "Outer.steps must be >= 1, got 0"),
])
def test_errors_name_the_field(data, message):
    with pytest.raises(ConfigError) as info:
        Outer.from_dict(data)
    assert str(info.value).startswith(message)


@pytest.mark.parametrize("value", [math.nan, math.inf, "-inf", "nan"])
def test_non_finite_floats_are_refused_also_in_optional_fields(value):
    with pytest.raises(ConfigError, match=r"^Outer.rate: must be a finite number"):
        Outer.from_dict({"rate": value})
    with pytest.raises(ConfigError, match=r"^Inner.scale: must be a finite number"):
        config_from_dict(Inner, {"scale": value})


def test_load_reads_yaml(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("steps: 4\nrate: 1e-3\ninner:\n  width: 2\n")
    assert Outer.load(path) == Outer(steps=4, rate=1e-3, inner=Inner(width=2))
    path.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="expected a mapping"):
        Outer.load(path)


def test_check_min_int_takes_python_and_numpy_ints_only():
    for ok in (1, 7, np.int64(3), np.int32(1)):
        check_min_int("n", ok, 1)
    for bad in (0, -2, np.int64(0), 2.0, 2.5, True, "3", None):
        with pytest.raises(ConfigError, match=r"^n: must be an integer >= 1, got"):
            check_min_int("n", bad, 1)
