"""The documentation quotes the code's defaults, and points nowhere outside the repository.

Pure Python and quick: the config modules import no JAX, and the pages are read as
text. Each test names the
page and the statement it reads, so a default changed in the code fails here until the
page says the new value.
"""

from __future__ import annotations

import ast
import json
import re
import types
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TOP = ("README.md", "benchmarks/README.md", "benchmarks/RESULTS.md")
PAGES = sorted([*(ROOT / p for p in TOP), *(ROOT / "docs").rglob("*.md")])


@cache
def configs() -> types.SimpleNamespace:
    """TrainConfig, ModelConfig, EnvConfig and SweepConfig: pure-Python modules (the
    package's names load lazily, so nothing here imports JAX)."""
    from jaxvrp.env.config import EnvConfig
    from jaxvrp.eval.config import SweepConfig
    from jaxvrp.policy.config import ModelConfig
    from jaxvrp.train.config import TrainConfig

    return types.SimpleNamespace(
        TrainConfig=TrainConfig, ModelConfig=ModelConfig, EnvConfig=EnvConfig,
        SweepConfig=SweepConfig,
    )  # fmt: skip


def text(relative: str) -> str:
    """A file of the repository, its whitespace runs (line breaks too) as single spaces."""
    return " ".join((ROOT / relative).read_text(encoding="utf-8").split())


def number(s: str) -> float:
    """'2,100' -> 2100.0, '1e-3' -> 0.001."""
    return float(s.replace(",", ""))


def found(pattern: str, relative: str) -> list[tuple[str, ...]]:
    """Every match of `pattern` in the page (at least one, else the test fails)."""
    matches = [m.groups() for m in re.finditer(pattern, text(relative))]
    assert matches, f"{relative}: no statement matching {pattern!r}"
    return matches


# --------------------------------------------------------------------- the presets


def test_cpu_preset_as_the_pages_state_it():
    cpu = configs().TrainConfig.preset("cpu")
    width, iterations, batch = cpu.model.embed_dim, cpu.iterations, cpu.batch_size
    stated = [
        ("README.md", r"`--preset cpu` trains the `cpu` preset: width (\d+), ([\d,]+) iterations "
         r"of (\d+) episodes"),
        ("docs/getting-started.md", r"`--preset cpu` is the `cpu` preset as it stands: width "
         r"(\d+), ([\d,]+) iterations of (\d+) episodes"),
        ("docs/training.md", r"`cpu` \(a small `fast` model, width (\d+), ([\d,]+) iterations "
         r"of batch (\d+), Adam"),
    ]  # fmt: skip
    for page, pattern in stated:
        for w, it, b in found(pattern, page):
            assert (number(w), number(it), number(b)) == (width, iterations, batch), page
    # The training page's learning rate, and the design page's whole recipe.
    (lr,) = found(r"`cpu` \(a small `fast` model, width \d+, [\d,]+ iterations of batch \d+, "
                  r"Adam ([\d.e-]+),", "docs/training.md")[0]  # fmt: skip
    assert number(lr) == cpu.learning_rate
    ((w, heads, blocks, ff, b, lr, clip, scale, beta1_lr),) = found(
        r"`cpu` is a small `fast` model \(width (\d+), (\d+) heads, (\d+) encoder blocks, "
        r"feed-forward (\d+)\) at batch (\d+), Adam ([\d.e-]+) with gradient clipping at "
        r"([\d.]+), normalised advantages, returns scaled by ([\d.]+), beta1 lr ([\d.e-]+)",
        "docs/design.md",
    )
    m = cpu.model
    assert (number(w), number(heads), number(blocks), number(ff)) == (
        m.embed_dim,
        m.num_heads,
        m.num_layers,
        m.ff_dim,
    )
    assert (number(b), number(lr), number(clip), number(scale), number(beta1_lr)) == (
        cpu.batch_size,
        cpu.learning_rate,
        cpu.max_grad_norm,
        cpu.return_scale,
        cpu.beta1_learning_rate,
    )
    assert cpu.normalize_advantages
    ((it,),) = found(r"and the paper's H-bar = 1 \(held against KL\), ([\d,]+) iterations",
                     "docs/design.md")  # fmt: skip
    assert number(it) == iterations
    assert cpu.target_divergence == 1 and cpu.divergence == "kl"
    # RESULTS.md's protocol: the preset's width, overridden by reproduce.sh.
    results = "benchmarks/RESULTS.md"
    ((w,),) = found(r"`reproduce.sh` overrides the preset's width (\d+) with", results)
    assert number(w) == width
    ((it,),) = found(r"the preset's ([\d,]+) iterations overridden", results)
    assert number(it) == iterations


def test_paper_preset_as_the_training_page_states_it():
    paper = configs().TrainConfig.preset("paper")
    ((b, lr, epochs, per_epoch),) = found(
        r"`paper` \(the paper's hyper-parameters: batch (\d+), Adam ([\d.e-]+), (\d+) epochs "
        r"of ([\d,]+) iterations\)",
        "docs/training.md",
    )
    assert (number(b), number(lr)) == (paper.batch_size, paper.learning_rate)
    assert number(per_epoch) == paper.iterations_per_epoch
    assert number(epochs) * number(per_epoch) == paper.iterations


def test_stage_two_views_by_default():
    """The training page's "policy 2 by default: k1 = 9, k2 ~ U(10, 50)"."""
    ((k1, k2_lo, k2_hi),) = found(
        r"the paper's policy 2 by default: k1 = (\d+), k2 ~ U\((\d+), (\d+)\)", "docs/training.md"
    )
    (k1_lo, k1_hi), k2 = configs().TrainConfig.preset("cpu", "macopo").ks
    assert (int(k1), int(k1)) == (k1_lo, k1_hi)
    assert (int(k2_lo), int(k2_hi)) == k2


def reproduce_expert_command() -> str:
    """The command `benchmarks/reproduce.sh` gives to rebuild the shipped `cpu-expert`."""
    lines = (ROOT / "benchmarks" / "reproduce.sh").read_text(encoding="utf-8").splitlines()
    start = next(i for i, line in enumerate(lines) if "jaxvrp train --stage expert" in line)
    command = []
    for line in lines[start:]:
        part = line.lstrip("#").strip()
        command.append(part.removesuffix("\\").strip())
        if not part.endswith("\\"):
            break
    return " ".join(command)


def test_shipped_expert_command_is_reproduce_sh_s_and_matches_its_config():
    command = reproduce_expert_command()
    for page in ("README.md", "docs/training.md", "docs/getting-started.md"):
        quoted = found(r"`(jaxvrp train --stage expert --preset cpu --lr-schedule[^`]*)`", page)
        # the same command, its run directory where the user wants it
        assert [q.split(" --out ")[0] for (q,) in quoted] == [command.split(" --out ")[0]], page
    # Its overrides are the shipped policy's config.
    tokens = command.split()
    option = {tokens[i]: tokens[i + 1] for i in range(len(tokens) - 1) if tokens[i][:2] == "--"}
    shipped = json.loads((ROOT / "jaxvrp/policies/cpu-expert/config.json").read_text())
    assert int(option["--iterations"]) == shipped["iterations"]
    assert int(option["--seed"]) == shipped["seed"]
    assert option["--lr-schedule"] == shipped["lr_schedule"]
    assert int(option["--model.embed-dim"]) == shipped["model"]["embed_dim"]
    assert int(option["--model.ff-dim"]) == shipped["model"]["ff_dim"]
    # ... which differs from the preset: the reason the pages say so.
    assert shipped["model"]["embed_dim"] != configs().TrainConfig.preset("cpu").model.embed_dim


# --------------------------------------------------------------------- model, env, sweep


def test_model_config_defaults_on_the_policy_page():
    ((fields,),) = found(r"`ModelConfig\(variant, ([^)]*)\)`", "docs/policy.md")
    model = configs().ModelConfig()
    for item in fields.split(", "):
        name, value = item.split("=")
        assert getattr(model, name) == ast.literal_eval(value), name
    ((w,),) = found(r"`ModelConfig.small\(\)` is width (\d+)", "docs/policy.md")
    assert number(w) == configs().ModelConfig.small().embed_dim


def test_instance_distribution_on_the_environment_page():
    env = configs().EnvConfig()
    page = "docs/environment.md"
    ((n, m, h, v),) = found(
        r"\| sizes \| N = (\d+) customers .*?, M = (\d+) vehicles, horizon H = (\d+) min, "
        r"mean speed V = ([\d.]+) km/min \|",
        page,
    )
    assert (int(n), int(m), number(h), number(v)) == (
        env.num_customers,
        env.num_vehicles,
        env.horizon,
        env.mean_speed,
    )
    ((grid,),) = found(r"\| depot and customer coordinates \| U\(0, (\d+)\) each", page)
    assert int(grid) == env.grid_size
    ((price, penalty),) = found(r"\| price r_j / penalty c_pen \| ([\d.]+) / ([\d.]+) ", page)
    assert (number(price), number(penalty)) == (env.price, env.penalty)
    ((choices,),) = found(r"\| p_TW, once per instance \| uniform on \{([^}]*)\}", page)
    assert tuple(map(number, choices.split(", "))) == env.p_tw_choices
    ((lo, hi),) = found(r"\| service time \| U\((\d+), (\d+)\) min", page)
    assert (int(lo), int(hi)) == env.service_range
    ((lo, hi),) = found(r"\| window width \| U\((\d+), (\d+)\) min", page)
    assert (int(lo), int(hi)) == env.window_range
    ((std, ratio),) = found(r"N\(V f_m, ([\d.]+)\^2\) \(`speed_std`\), clipped below at "
                            r"([\d.]+) V", page)  # fmt: skip
    assert (number(std), number(ratio)) == (env.speed_std, env.min_speed_ratio)
    ((ratio,),) = found(r"with probability `dynamic_ratio` \(default ([\d.]+)\)", page)
    assert number(ratio) == env.dynamic_ratio


def test_sweep_defaults_on_the_evaluation_page():
    sweep = configs().SweepConfig()
    ((instances, seed),) = found(
        r"one fixed set of instances \(([\d,]+) by default, seed (\d+):", "docs/evaluation.md"
    )
    assert (number(instances), int(seed)) == (sweep.instances, sweep.seed)
    ((a, b),) = found(r"k1 = M-1 \(Fig. 5\), at N = (\d+) and N = (\d+) \(", "docs/evaluation.md")
    assert (int(a), int(b)) == sweep.sizes
    for page in ("docs/design.md", "benchmarks/RESULTS.md"):
        for _, seed in found(r"(1,000 by default, seed|1,000 fixed instances \(seed) (\d+)", page):
            assert int(seed) == sweep.seed, page


# --------------------------------------------------------------------- the quickstart


def test_quickstart_time_is_stated_the_same_everywhere():
    said = "about 5 minutes on a 2-core CPU"
    docstring = ast.get_docstring(ast.parse((ROOT / "scripts" / "quickstart.py").read_text()))
    for name, body in (
        ("README.md", text("README.md")),
        ("docs/getting-started.md", text("docs/getting-started.md")),
        ("scripts/quickstart.py", " ".join(docstring.split())),
    ):
        assert said in body, name
    # The measured figure once, on the getting-started page only.
    measured = re.findall(r"measured: ([\d.]+) minutes", text("docs/getting-started.md"))
    assert len(measured) == 1 and abs(float(measured[0]) - 5) <= 0.5


# --------------------------------------------------------------------- references


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_pages_point_nowhere_outside_the_repository(page):
    body = page.read_text(encoding="utf-8")
    assert not re.search(r"\bSPEC\b", body), "a SPEC reference (no spec ships with jaxvrp)"
    assert "../shared/" not in body and "shared/data" not in body and "shared/paper" not in body
    assert not re.search(r"^#+ Targets of the", body, re.M), "a heading naming an issue"


def test_instance_counts_do_not_read_as_negative():
    """RESULTS.md's training windows: "12.8k to 25.6k", not "-25.6k"."""
    body = (ROOT / "benchmarks" / "RESULTS.md").read_text(encoding="utf-8")
    assert not re.search(r"\| -[\d.]+k \|", body)
