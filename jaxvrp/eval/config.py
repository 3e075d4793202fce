"""`SweepConfig`: every setting of a k-sweep, in one frozen dataclass.

It drives the Python API (`jaxvrp.k_sweep(runs, SweepConfig(...))`, or its fields as
keywords), the `jaxvrp evaluate` options (one option per field, generated from the
fields, their help the class's Attributes section) and
`benchmarks/k_sweep.py`. A bad value raises `ValueError` naming the field and what it
allows, when the config is made: before anything is loaded or compiled.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os

# The fields that hold sequences: given as any sequence (a list, an array), stored as tuples.
_SEQUENCES = ("sizes", "vehicles", "files", "k2", "views", "labels", "hindsight",
              "rolling_k2", "buffers", "lookahead")  # fmt: skip


def _is_int(x) -> bool:
    """An integer (a NumPy one too), not a bool."""
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


def _as_int(x):
    """A NumPy integer as a Python int (the config stays JSON-friendly); else as given."""
    return int(x) if _is_int(x) else x


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """Every setting of a k-sweep of trained runs (the protocol: the Evaluation page).
    Sequences may be given as lists; they are stored as tuples (the config is hashable).
    Each field is also a `jaxvrp evaluate` option, its help the text below.

    Attributes:
      instances: Instances per problem size (generated sets).
      seed: Seed of the fixed instance sets (and of sampling).
      sizes: Customers per instance, one set per size.
      vehicles: Fleet size M, one value or one per size (default: the first run's training fleet;
        for files, the fleet the file states, else 10).
      files: Solomon or VRPLIB files to sweep instead of generated instances, paths or the names of
        the shipped R101 and RC101 (one set each; sizes and instances do not apply).
      speed_std: Travel-speed noise of the files' instances (files only).
      k2: The k2 grid (default: ten values evenly spaced up to N); values above a set's N are left
        out for that set.
      views: These K1:K2 views instead of the grid (k1 clipped to M-1, k2 to N per set): for large
        sizes, where the grid has M-1 views on its k1 axis.
      expert: FO expert run (default: the one the first run was trained against, or the run itself
        for an expert run).
      labels: Names of the runs in tables and plots (default: as given).
      samples: 1 = greedy decoding; S > 1 = the best of S sampled episodes on the instance's own
        realised speeds: a choice made with hindsight, not an online decoding (labelled 'best of S
        (hindsight)' in every output).
      baselines: The heuristics (random, nearest, earliest due).
      hindsight: The PyVRP hindsight reference, seconds per instance (one value, or one per size;
        needs the hindsight extra).
      rolling_horizon: The rolling-horizon baseline: PyVRP re-plans at every decision, seconds each,
        at the full view and at each rolling_k2 (needs the hindsight extra).
      rolling_k2: PO views k2 of the rolling-horizon baseline.
      rolling_iterations: Also stop each re-plan after this many PyVRP iterations (reproducible
        runs).
      workers: Processes for the PyVRP solves (hindsight, rolling horizon).
      lookahead: Lookahead at decision time (jaxvrp.make_lookahead_policy) over the FO expert, every
        run and the earliest-due rule, at the full view: S:C = S futures of what is not known, C
        candidate actions ('all': every valid one); labelled 'lookahead (S scenarios, C candidates)'
        in every output.
      buffers: Pad every set into buffers of N customers and M vehicles: one compiled program per
        method for all sizes (files: one per horizon).
      num_devices: Local devices the instances are split over.
      progress: Progress bars.
    """

    # The instances: generated (`sizes` x `instances`, from `seed`) or read from `files`.
    instances: int = 1000
    seed: int = 12345
    sizes: tuple[int, ...] = (50, 100)
    vehicles: tuple[int, ...] | None = None
    files: tuple[str, ...] | None = None
    speed_std: float = 0.0
    # The views.
    k2: tuple[int, ...] | None = None
    views: tuple[tuple[int, int], ...] | None = None
    # The methods.
    expert: str | None = None
    labels: tuple[str, ...] | None = None
    samples: int = 1
    baselines: bool = True
    hindsight: tuple[float, ...] | None = None
    rolling_horizon: float | None = None
    rolling_k2: tuple[int, ...] = (20,)
    rolling_iterations: int | None = None
    workers: int = 1
    lookahead: tuple[int, int | None] | None = None
    # How it runs (the same results whatever these are).
    buffers: tuple[int, int] | None = None
    num_devices: int = 1
    progress: bool = True

    def __post_init__(self):
        for name in _SEQUENCES:
            value = getattr(self, name)
            if value is None:
                continue
            if isinstance(value, (str, bytes, os.PathLike, dict)) or not hasattr(value, "__iter__"):
                raise ValueError(f"{name} must be a sequence; got {value!r}")  # lists, arrays pass
            if name == "views":
                value = tuple(
                    tuple(map(_as_int, v)) if hasattr(v, "__iter__") else v for v in value
                )
            elif name == "files":
                value = tuple(map(str, value))
            else:
                value = tuple(map(_as_int, value))
            object.__setattr__(self, name, value)
        self._check()

    def _check(self) -> None:
        def ints(name, lo, value=None, optional=False):
            value = getattr(self, name) if value is None else value
            if optional and value is None:
                return
            if not (_is_int(value) and value >= lo):
                raise ValueError(f"{name} must be an int >= {lo}; got {value!r}")

        def positive(name, value):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
            if not (ok and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a number of seconds > 0; got {value!r}")

        for name in ("instances", "samples", "workers", "num_devices"):
            ints(name, 1)
        ints("seed", -(2**63))
        ints("rolling_iterations", 1, optional=True)
        if not self.sizes:
            raise ValueError("sizes must name at least one problem size")
        for n in self.sizes:
            ints("sizes", 1, n)
        for name in ("vehicles", "k2", "rolling_k2"):
            for v in getattr(self, name) or ():
                ints(name, 1, v)
        per_set = 1 if self.files else len(self.sizes)
        for name in ("vehicles", "hindsight"):
            value = getattr(self, name)
            if value is not None and len(value) not in {1, per_set}:
                what = (
                    "one value with files"
                    if self.files
                    else f"one value or one per size ({per_set})"
                )
                raise ValueError(f"{name} takes {what}; got {len(value)}")
        for t in self.hindsight or ():
            positive("hindsight", t)
        if self.rolling_horizon is not None:
            positive("rolling_horizon", self.rolling_horizon)
            if self.num_devices > 1:
                raise ValueError("rolling_horizon runs on one device (num_devices = 1)")
        if self.views is not None:
            bad = [v for v in self.views if not (
                isinstance(v, tuple) and len(v) == 2
                and all(_is_int(x) for x in v)
                and v[0] >= 0 and v[1] >= 1)]  # fmt: skip
            if not self.views or bad:
                raise ValueError(
                    f"views must be (k1, k2) pairs with k1 >= 0 and k2 >= 1; got {self.views}"
                )
        if self.lookahead is not None:
            ok = len(self.lookahead) == 2 and _is_int(self.lookahead[0])
            ok = ok and self.lookahead[0] >= 1
            c = self.lookahead[1] if len(self.lookahead) == 2 else None
            if not (ok and (c is None or (_is_int(c) and c >= 1))):
                raise ValueError(
                    "lookahead must be (scenarios, candidates) with scenarios an int >= 1 and "
                    f"candidates an int >= 1 or None (every valid action); got {self.lookahead}"
                )
        if self.buffers is not None:
            if len(self.buffers) != 2:
                raise ValueError(f"buffers must be (N, M); got {self.buffers}")
            for v in self.buffers:
                ints("buffers", 1, v)
        if self.files is not None and not self.files:
            raise ValueError("files must name at least one file (or be None)")
        ok = isinstance(self.speed_std, (int, float)) and math.isfinite(self.speed_std)
        if not (ok and self.speed_std >= 0.0):
            raise ValueError(f"speed_std must be a finite number >= 0; got {self.speed_std!r}")
        if self.speed_std != 0.0 and not self.files:
            raise ValueError("speed_std is for files (generated instances draw their own speeds)")
        if self.labels is not None and (
            len(set(self.labels)) != len(self.labels)
            or not all(isinstance(x, str) and x for x in self.labels)
        ):
            raise ValueError(f"labels must be distinct, non-empty names; got {self.labels}")

    def fleet(self, index: int, default: int) -> int:
        """The fleet size of the `index`-th set (`default` where `vehicles` is None)."""
        if self.vehicles is None:
            return default
        return self.vehicles[0] if len(self.vehicles) == 1 else self.vehicles[index]

    def hindsight_time(self, index: int) -> float | None:
        """The hindsight reference's seconds per instance on the `index`-th set."""
        if self.hindsight is None:
            return None
        return self.hindsight[0] if len(self.hindsight) == 1 else self.hindsight[index]

    def k2_for(self, n: int) -> list[int] | None:
        """The k2 grid of a set of `n` customers (None: the default grid)."""
        return None if self.k2 is None else [k for k in self.k2 if k <= n]
