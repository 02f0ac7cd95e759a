"""IcpRefine: the run-config setting of the test-time ICP (the algorithm: tests/core/test_registration.py)."""

import pytest

from ssconv_jax.common.config import ConfigError
from ssconv_jax.pipelines.pose_refine import IcpRefine, refiner


@pytest.mark.parametrize("kw, message", [
    ({"iters": 0}, "IcpRefine.iters: must be an integer >= 1, got 0"),
    ({"iters": True}, "IcpRefine.iters: must be an integer >= 1, got True"),
    ({"model_points": 2}, "IcpRefine.model_points: must be an integer >= 3, got 2"),
    ({"model_points": 512.0}, "IcpRefine.model_points: must be an integer >= 3, got 512.0"),
    ({"keep": 0.0}, "IcpRefine.keep"), ({"max_rotation_deg": 0.0}, "IcpRefine.max_rotation_deg"),
    ({"metric": "normal"}, "IcpRefine.metric")])
def test_bad_settings_are_named(kw, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(".", r"\.")):
        IcpRefine(**kw)


def test_round_trip_and_one_jitted_refiner_per_setting():
    assert IcpRefine.from_dict(IcpRefine().to_dict()) == IcpRefine()
    assert refiner(IcpRefine()) is refiner(IcpRefine()) is not refiner(IcpRefine(iters=5))
