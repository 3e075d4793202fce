"""Static settings of a training run: a frozen dataclass validated on construction, its
presets (`paper`, `cpu`), and its JSON form (what a run directory stores)."""

from __future__ import annotations

import dataclasses
import json
import typing
from typing import Any

from jaxvrp.env.config import EnvConfig, is_finite, is_int
from jaxvrp.policy.config import ModelConfig

STAGES = ("expert", "macopo", "mapg")
DIVERGENCES = ("kl", "cross_entropy")
LR_SCHEDULES = ("constant", "linear", "cosine")
BASELINES = ("critic", "shared", "both")
PRESETS = ("cpu", "paper")
# Fields added after run directories were first written, with the value that older runs
# used without naming it: a stored config that lacks one of them still loads, as it ran.
ADDED_FIELDS: dict[str, Any] = {
    "lr_schedule": "constant",
    "num_devices": 1,
    "init_from": None,
    "baseline": "critic",
    "rollouts_per_instance": 1,
    "augment": False,
}
# depot_guard is the exception: a mask on the outputs, not a parameter, so runs from
# before it load with it on (the default of evaluation and of further training); a
# config.json with "depot_guard": false plays one as it was trained.
ADDED_MODEL_FIELDS: dict[str, Any] = {"matmul_dtype": "float32", "depot_guard": True}
ADDED_ENV_FIELDS: dict[str, Any] = {
    "num_customers_range": None,
    "num_vehicles_range": None,
    "fleet_ratio_range": None,
}


def _check(ok: bool, field: str, allowed: str, value: object) -> None:
    if not ok:
        raise ValueError(f"TrainConfig.{field} must be {allowed}; got {value!r}")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training stage, passed whole to `make_train`.

    Attributes:
      stage: "expert" (stage 1: actor and critic on the FO view), "macopo" (stage 2:
        the PO policy guided by a frozen expert, learned beta1) or "mapg" (stage 2 with
        beta1 = 0: no expert at all).
      env: the instance distribution (N, M, ...). Its neighbour buffers are set by the
        stage (`stage_env`), so `max_k1` / `max_k2` here are ignored.
      model: the policy / critic network (its variant resolved when the run starts).
      batch_size: episodes per iteration, over all devices.
      num_devices: devices the batch is split over (data parallelism over a 1-D mesh,
        `jaxvrp.parallel`): each device plays `device_batch_size` = batch_size /
        num_devices of the episodes, the parameters and optimiser states replicated;
        with several processes (`jax.distributed`), the devices of all of them. The
        program is the single-device one partitioned by XLA, so any count draws the
        same episodes and takes the same update (up to the order of floating-point
        sums); a run may resume on another count. On CPU the host is split into N
        devices before jax starts (XLA_FLAGS=--xla_force_host_platform_device_count=N
        or jax_num_cpu_devices; the `jaxvrp` command does it itself).
      iterations: iterations of the whole stage (`epochs * iterations_per_epoch` in the
        paper's terms).
      iterations_per_epoch: for reporting only (the paper's epoch is 2,500 iterations).
      chunk_iterations: iterations jitted together as one `lax.scan`; metrics are
        written and checkpoints saved at chunk boundaries.
      checkpoint_every: save a checkpoint every this many chunks (and at the end).
      learning_rate: Adam step size of the policy / critic parameters (at the start).
      lr_schedule: "constant" (the paper), or "linear" / "cosine": the step size decays
        from `learning_rate` to 0 over `iterations` (a longer or shorter run keeps its
        own schedule: `iterations` is part of the run's config).
      max_grad_norm: clip the global gradient norm to this; None = no clipping.
      beta2: weight of the value error (R - V)^2.
      discount: of the reward-to-go (1 = undiscounted, the default).
      normalize_advantages: standardise the advantages over the live decisions of the
        batch before the policy-gradient term.
      baseline: what the policy gradient's advantage is measured against. "critic" (the
        paper): A_t = R_t - V(s_t). "shared" (POMO's): each instance is played
        `rollouts_per_instance` = K times in the batch (the same instance and the same
        realised speeds, independent actions), and every decision of an episode gets
        A = G - b, G its return and b the mean of the other K-1 returns of its instance
        (the same as R_t against the baseline b minus the rewards already collected, so
        unbiased: b comes from independent episodes). "both": the critic corrected by
        the instance's other episodes, A_t = R_t - V(s_t) - c with c the mean over the
        other K-1 of G - V(s_0), the critic's error on this instance. The critic is
        trained (beta2) whatever the baseline (its value serves lookahead's `depth` and
        the logs); beta2 = 0 leaves it out of the loss.
      rollouts_per_instance: K, the episodes played on each instance of a batch (its
        copies lie next to each other in the batch): `batch_size` / K instances an
        iteration. 1 (default): every episode its own instance. Must divide each
        device's share of the batch (`device_batch_size`), so that no instance's copies
        are split over devices; at least 2 with baseline "shared" or "both".
      augment: the K copies of an instance are its images under the eight symmetries of
        the square map (copy j under symmetry j mod 8, `jaxvrp.env.symmetry`; copy 0 is
        the instance itself): the same distances, windows and speeds, other coordinates
        to read. False: K identical copies.
      return_scale: the critic predicts R / return_scale (so its error is O(1)); the
        advantages are R - return_scale * V. 1 = the literal loss.
      beta1_init: beta1 at the start (MACOPO).
      beta1_learning_rate: Adam step size of log beta1 (MACOPO), minimising
        J = beta1 (target_divergence - sg(E[D])) (paper eq. 19).
      target_divergence: H-bar of eq. 19.
      divergence: the D that beta1 holds against its target: "kl" = KL(mu~ || pi)
        (default: the cross-entropy can never fall below the expert's own entropy, so a
        target below it could never be met) or "cross_entropy" = H(mu~ || pi), the literal
        eq. 19. The policy's loss uses H(mu~ || pi) either way (the same gradient).
      k1_range, k2_range: (lo, hi) of the per-instance k1 and k2, each drawn uniformly
        from lo..hi (stage 2; the expert always sees k1 = M-1, k2 = N). None = the
        paper's policy 2: k1 = M-1, k2 ~ U(min(10, N), N).
      init_from_expert: stage 2 starts from the expert's parameters instead of fresh
        ones (stage 2's model config must equal the expert's in any case).
      init_from: a run directory (any stage) or the name of a shipped policy whose latest
        parameters this run starts from instead of fresh ones (fine-tuning, e.g. on
        other sizes; its model must equal this run's, `depot_guard` aside); run.json
        records the checkpoint. None (default) = fresh parameters.
      seed: of the whole run (instances, k, actions, initial parameters).
    """

    stage: str = "expert"
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    model: ModelConfig = dataclasses.field(default_factory=ModelConfig)
    batch_size: int = 512
    num_devices: int = 1
    iterations: int = 250_000
    iterations_per_epoch: int = 2_500
    chunk_iterations: int = 25
    checkpoint_every: int = 4
    learning_rate: float = 1e-4
    lr_schedule: str = "constant"
    max_grad_norm: float | None = None
    beta2: float = 1.0
    discount: float = 1.0
    normalize_advantages: bool = False
    return_scale: float = 1.0
    baseline: str = "critic"
    rollouts_per_instance: int = 1
    augment: bool = False
    beta1_init: float = 1.0
    beta1_learning_rate: float = 1e-4
    target_divergence: float = 1.0
    divergence: str = "kl"
    k1_range: tuple[int, int] | None = None
    k2_range: tuple[int, int] | None = None
    init_from_expert: bool = False
    init_from: str | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        _check(self.stage in STAGES, "stage", f"one of {STAGES}", self.stage)
        _check(isinstance(self.env, EnvConfig), "env", "an EnvConfig", self.env)
        _check(isinstance(self.model, ModelConfig), "model", "a ModelConfig", self.model)
        for name in ("batch_size", "iterations", "iterations_per_epoch", "chunk_iterations"):
            v = getattr(self, name)
            _check(is_int(v) and v >= 1, name, "an int >= 1", v)
        v = self.checkpoint_every
        _check(is_int(v) and v >= 1, "checkpoint_every", "an int >= 1", v)
        v = self.num_devices
        _check(
            is_int(v) and v >= 1 and self.batch_size % v == 0,
            "num_devices",
            f"an int >= 1 that divides batch_size = {self.batch_size} (batch_size is the "
            "global batch: device_batch_size x num_devices)",
            v,
        )
        for name in ("learning_rate", "return_scale"):
            v = getattr(self, name)
            _check(is_finite(v) and v > 0, name, "a finite number > 0", v)
        for name in ("beta2", "beta1_learning_rate", "target_divergence"):
            v = getattr(self, name)
            _check(is_finite(v) and v >= 0, name, "a finite number >= 0", v)
        v = self.beta1_init
        _check(
            is_finite(v) and v > 0, "beta1_init", "a finite number > 0 (log beta1 is learned)", v
        )
        v = self.max_grad_norm
        _check(v is None or (is_finite(v) and v > 0), "max_grad_norm", "None or a number > 0", v)
        v = self.discount
        _check(is_finite(v) and 0 < v <= 1, "discount", "in (0, 1]", v)
        for name in ("normalize_advantages", "init_from_expert", "augment"):
            v = getattr(self, name)
            _check(isinstance(v, bool), name, "a bool", v)
        _check(self.baseline in BASELINES, "baseline", f"one of {BASELINES}", self.baseline)
        v, share = self.rollouts_per_instance, self.batch_size // self.num_devices
        _check(
            is_int(v) and v >= 1 and share % v == 0,
            "rollouts_per_instance",
            f"an int >= 1 that divides each device's share of the batch (device_batch_size "
            f"= batch_size / num_devices = {self.batch_size} / {self.num_devices} = {share})",
            v,
        )
        if self.baseline != "critic" and v < 2:
            _check(False, "rollouts_per_instance", f">= 2 with baseline {self.baseline!r} "
                   "(the baseline is the mean of an instance's other episodes)", v)  # fmt: skip
        v = self.lr_schedule
        _check(v in LR_SCHEDULES, "lr_schedule", f"one of {LR_SCHEDULES}", v)
        _check(
            self.divergence in DIVERGENCES, "divergence", f"one of {DIVERGENCES}", self.divergence
        )
        _check(is_int(self.seed) and self.seed >= 0, "seed", "an int >= 0", self.seed)
        m, n = self.env.num_vehicles, self.env.num_customers
        for name, lo, hi in (("k1_range", 0, m - 1), ("k2_range", 1, n)):
            r = getattr(self, name)
            ok = r is None or (
                isinstance(r, tuple)
                and len(r) == 2
                and all(is_int(x) for x in r)
                and lo <= r[0] <= r[1] <= hi
            )
            _check(ok, name, f"None or (lo, hi) with {lo} <= lo <= hi <= {hi}", r)
            if self.stage == "expert" and r is not None:
                _check(False, name, "None for stage 'expert' (it sees k1 = M-1, k2 = N)", r)
        if self.stage == "expert" and self.init_from_expert:
            _check(False, "init_from_expert", "False for stage 'expert'", True)
        v = self.init_from
        _check(v is None or (isinstance(v, str) and v != ""), "init_from", "None or a run", v)
        if v is not None and self.init_from_expert:
            _check(False, "init_from", "None when init_from_expert is set (one start)", v)

    # ------------------------------------------------------------------ derived

    @property
    def device_batch_size(self) -> int:
        """Episodes per device and iteration: batch_size / num_devices."""
        return self.batch_size // self.num_devices

    @property
    def num_instances(self) -> int:
        """Instances per iteration: batch_size / rollouts_per_instance."""
        return self.batch_size // self.rollouts_per_instance

    @property
    def ks(self) -> tuple[tuple[int, int], tuple[int, int]]:
        """((k1 lo, hi), (k2 lo, hi)) the episodes of this stage are run with."""
        m, n = self.env.num_vehicles, self.env.num_customers
        if self.stage == "expert":
            return (m - 1, m - 1), (n, n)
        k1 = self.k1_range if self.k1_range is not None else (m - 1, m - 1)
        k2 = self.k2_range if self.k2_range is not None else (min(10, n), n)
        return k1, k2

    @property
    def stage_env(self) -> EnvConfig:
        """`env` with buffers sized by the largest k trained (K1 = k1 hi, K2 = k2 hi)."""
        (_, k1_hi), (_, k2_hi) = self.ks
        return dataclasses.replace(self.env, max_k1=k1_hi, max_k2=k2_hi)

    # ------------------------------------------------------------------ presets

    @classmethod
    def preset(cls, name: str, stage: str = "expert", **overrides) -> TrainConfig:
        """`paper` (the paper's hyper-parameters) or `cpu` (a small model,
        width 64, that trains a stage at N = 50 in about 20 to 30 minutes on a 2-core
        CPU), with overrides."""
        if name == "paper":
            fields: dict[str, Any] = {}
        elif name == "cpu":
            fields = {
                # Width 64: the best of 32 / 64 / 128 within one CPU budget (the iterations
                # each width trains in the same time; benchmarks/RESULTS.md).
                "model": ModelConfig.small(variant="fast", embed_dim=64, ff_dim=128),
                "batch_size": 256,
                "iterations": 2_100,
                "iterations_per_epoch": 100,
                "chunk_iterations": 10,
                "checkpoint_every": 5,
                "learning_rate": 1e-3,
                "max_grad_norm": 1.0,
                "normalize_advantages": True,
                "return_scale": 10.0,
                "beta1_learning_rate": 1e-2,
            }
        else:
            raise ValueError(f"preset must be one of {PRESETS}; got {name!r}")
        return cls(**{**fields, "stage": stage, **overrides})

    # ------------------------------------------------------------------ JSON

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """The inverse of `to_dict` (lists back to tuples). Unknown or missing fields and
        invalid values raise `ValueError` (a stored config must name every field, except
        those of `ADDED_FIELDS`, which take the value older runs used)."""
        if not isinstance(data, dict):
            raise ValueError(f"a TrainConfig must be a JSON object; got {type(data).__name__}")
        fields = {**ADDED_FIELDS, **data}
        env = fields.get("env", {})
        if isinstance(env, dict):
            env = {**ADDED_ENV_FIELDS, **env}
        fields["env"] = _dataclass_from(EnvConfig, env)
        model = fields.get("model", {})
        if isinstance(model, dict):
            model = {**ADDED_MODEL_FIELDS, **model}
        fields["model"] = _dataclass_from(ModelConfig, model)
        return _dataclass_from(cls, fields)


def _dataclass_from(cls, data: dict[str, Any]):
    if isinstance(data, cls):
        return data
    if not isinstance(data, dict):
        raise ValueError(f"{cls.__name__} must be a JSON object; got {data!r}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown, missing = sorted(set(data) - names), sorted(names - set(data))
    if unknown:
        raise ValueError(f"unknown {cls.__name__} fields {unknown}")
    if missing:
        raise ValueError(f"missing {cls.__name__} fields {missing}")
    hints = typing.get_type_hints(cls)
    values = {}
    for name, value in data.items():
        if isinstance(value, list) and "tuple" in str(hints[name]):
            value = tuple(value)
        values[name] = value
    try:
        return cls(**values)
    except TypeError as e:
        raise ValueError(f"{cls.__name__}: {e}") from None
