"""`EnvConfig` (`jaxvrp.env.config`): every bad value names its field; derived sizes."""

from __future__ import annotations

import pytest

from jaxvrp import EnvConfig


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("num_customers", 0),
        ("num_customers", 2.5),
        ("num_customers", True),
        ("num_vehicles", 0),
        ("horizon", 0.0),
        ("horizon", float("nan")),
        ("mean_speed", -1.0),
        ("speed_std", -0.1),
        ("min_speed_ratio", 0.0),
        ("penalty", -1.0),
        ("price", float("inf")),
        ("grid_size", 0),
        ("service_range", (30, 10)),
        ("window_range", (-1, 5)),
        ("p_tw_choices", ()),
        ("p_tw_choices", (0.5, 1.5)),
        ("dynamic_ratio", 1.5),
        ("dynamic_ratio", -0.1),
        ("speed_factors", (1.0,)),
        ("speed_factors", (1.0,) * 9 + (0.0,)),
        ("max_k1", 10),
        ("max_k1", -1),
        ("max_k2", 0),
        ("max_k2", 51),
        ("max_k2", True),
    ],
)
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"EnvConfig.{field}"):
        EnvConfig(**{field: value})


def test_max_steps_bound():
    assert EnvConfig().max_steps == 2 * 50 + 10
    assert EnvConfig(dynamic_ratio=0.2).max_steps == 2 * 50 + 10 * 51
    assert EnvConfig(num_customers=4, num_vehicles=2).max_steps == 10
