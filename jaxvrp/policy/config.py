"""Static settings of the policy / critic network: a frozen dataclass validated on
construction."""

from __future__ import annotations

import dataclasses

from jaxvrp.env.config import is_finite, is_int

VARIANTS = ("fast", "transformer")
MATMUL_DTYPES = ("float32", "bfloat16")


def _check_model(ok: bool, field: str, allowed: str, value: object) -> None:
    if not ok:
        raise ValueError(f"ModelConfig.{field} must be {allowed}; got {value!r}")


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Static settings of the policy / critic network, passed whole.

    Attributes:
      variant: "transformer" (masked self-attention over the observed token set at every
        decision), "fast" (per-customer embeddings once per episode, then masked k-NN
        cross-attention from the acting vehicle), or "auto": "transformer" on a GPU/TPU
        backend, "fast" on CPU (resolved by `make_policy`; `resolved()` does it here).
      embed_dim: width D of every token / query embedding.
      num_heads: attention heads; must divide `embed_dim`.
      num_layers: transformer layers ("transformer"); per-customer encoder blocks, run
        once per episode ("fast", no mixing across customers).
      decoder_layers: "fast" only: masked cross-attention rounds per decision (the
        attention model's decoder has one glimpse, the default).
      ff_dim: hidden width of the feed-forward blocks.
      clip: C of the pointer head, logits = C tanh(compatibility).
      share_value: the value head shares the trunk with the policy head (the paper's
        shared-parameter loss); False gives the critic a trunk of its own.
      matmul_dtype: "float32" (default) or "bfloat16": the inputs of every matrix
        product (dense layers, attention scores and read-outs, the pointer) rounded to
        bfloat16, the sums accumulated and returned in float32 (mixed precision, for
        GPUs / TPUs with bf16 matrix units; the `fast` variant's per-decision
        multiply-add forms, which are not matrix products, stay float32). Parameters,
        optimiser states, layer norms, softmaxes and the logits stay float32, so a
        checkpoint loads under either setting.
      depot_guard: the logits refuse the depot (`finfo.min`) to a vehicle at the depot
        while a customer it observes can be reached before its due time at the mean
        speed (`jaxvrp.policy.masks`): in a static instance "depot at the depot" ends
        the vehicle's day, and no policy should end it with work in sight. A mask on the
        outputs, not a parameter, so it can be switched on or off for any trained
        policy; on by default in training and evaluation.
    """

    variant: str = "auto"
    embed_dim: int = 128
    num_heads: int = 8
    num_layers: int = 3
    decoder_layers: int = 1
    ff_dim: int = 512
    clip: float = 10.0
    share_value: bool = True
    matmul_dtype: str = "float32"
    depot_guard: bool = True

    def __post_init__(self) -> None:
        v = self.variant
        _check_model(v in (*VARIANTS, "auto"), "variant", f"one of {(*VARIANTS, 'auto')}", v)
        for name in ("embed_dim", "num_heads", "num_layers", "decoder_layers", "ff_dim"):
            x = getattr(self, name)
            _check_model(is_int(x) and x >= 1, name, "an int >= 1", x)
        d, h = self.embed_dim, self.num_heads
        _check_model(d % h == 0, "num_heads", f"a divisor of embed_dim={d}", h)
        c = self.clip
        _check_model(is_finite(c) and c > 0, "clip", "a finite number > 0", c)
        for name in ("share_value", "depot_guard"):
            s = getattr(self, name)
            _check_model(isinstance(s, bool), name, "a bool", s)
        v = self.matmul_dtype
        _check_model(v in MATMUL_DTYPES, "matmul_dtype", f"one of {MATMUL_DTYPES}", v)

    @classmethod
    def small(cls, **overrides) -> ModelConfig:
        """A narrow config for CPU quickstarts and tests (width 32, 4 heads, 2 layers)."""
        fields = {"embed_dim": 32, "num_heads": 4, "num_layers": 2, "ff_dim": 64}
        return cls(**{**fields, **overrides})

    def resolved(self) -> ModelConfig:
        """This config with "auto" replaced by the variant for the default JAX backend."""
        if self.variant != "auto":
            return self
        import jax

        variant = "fast" if jax.default_backend() == "cpu" else "transformer"
        return dataclasses.replace(self, variant=variant)
