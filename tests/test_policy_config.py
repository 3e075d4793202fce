"""`ModelConfig` (`jaxvrp.policy.config`): every bad value names its field; the defaults
and the automatic variant."""

from __future__ import annotations

import jax
import pytest

from jaxvrp import EnvConfig, ModelConfig, PolicyModel
from jaxvrp.policy.model import ModelPolicy

ENV = EnvConfig(num_customers=12, num_vehicles=4, max_k1=2, max_k2=6, dynamic_ratio=0.5)


def test_model_config_validation():
    for kwargs, field in [
        ({"variant": "lstm"}, "variant"),
        ({"embed_dim": 0}, "embed_dim"),
        ({"embed_dim": 32, "num_heads": 3}, "num_heads"),
        ({"num_layers": 1.5}, "num_layers"),
        ({"decoder_layers": 0}, "decoder_layers"),
        ({"ff_dim": True}, "ff_dim"),
        ({"clip": 0.0}, "clip"),
        ({"clip": float("nan")}, "clip"),
        ({"share_value": 1}, "share_value"),
    ]:
        with pytest.raises(ValueError, match=rf"ModelConfig\.{field}"):
            ModelConfig(**kwargs)
    with pytest.raises(ValueError, match=r"ModelPolicy\.view"):
        ModelPolicy(None, None, view="full")


def test_auto_variant_is_fast_on_cpu_and_defaults_match_the_field():
    cfg = ModelConfig()
    assert (cfg.embed_dim, cfg.num_heads, cfg.num_layers, cfg.decoder_layers) == (128, 8, 3, 1)
    expected = "fast" if jax.default_backend() == "cpu" else "transformer"
    assert cfg.resolved().variant == expected
    assert PolicyModel.create(cfg, ENV).model_config.variant == expected
