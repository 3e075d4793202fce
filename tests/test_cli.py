"""The command line (`jaxvrp`, `jaxvrp.cli`): each subcommand end to end on small
inputs, and bad options stopped before any compute with the option named."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest
from test_instance_files import SOLOMON

import jaxvrp
from jaxvrp.cli import build_parser, config_from_args, main, sweep_config_from_args
from jaxvrp.eval import EXPERT
from jaxvrp.train.config import TrainConfig


def _help(capsys, *command) -> str:
    """The --help text of `jaxvrp *command`, its whitespace runs made single spaces."""
    with pytest.raises(SystemExit) as exit_info:
        main([*command, "--help"])
    assert exit_info.value.code == 0
    return " ".join(capsys.readouterr().out.split())


def test_version_and_help_answer_without_importing_jax():
    code = (
        "import sys\nfrom jaxvrp.cli import main\n"
        "for argv in (['--help'], ['train', '--help'], ['evaluate', '--help'],"
        " ['render', '--help'], ['--version']):\n"
        "    try:\n        main(argv)\n    except SystemExit:\n        pass\n"
        "print('heavy:', sorted(m for m in ('jax', 'flax', 'optax', 'orbax') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.rstrip().endswith("heavy: []")
    assert f"jaxvrp {jaxvrp.__version__}" in out.stdout


def test_help_quotes_the_defaults_the_code_has(capsys):
    cpu, paper = TrainConfig.preset("cpu"), TrainConfig.preset("paper")
    text = _help(capsys, "train")
    assert (
        f"iterations of the stage (default: {cpu.iterations} (cpu), {paper.iterations} (paper))"
        in text
    )
    assert f"model width {cpu.model.embed_dim} (cpu), {paper.model.embed_dim} (paper)" in text
    assert f"--batch-size INT default: {cpu.batch_size} (cpu), {paper.batch_size} (paper)" in text
    text = _help(capsys, "evaluate")
    assert "(default: 1000)" in text and "(default: 12345)" in text  # SweepConfig's own
    bare = text.replace(" ", "")  # argparse wraps the list at its hyphens
    assert ",".join(jaxvrp.shipped_policies()) in bare  # the names to evaluate
    assert ",".join(jaxvrp.shipped_instances()) in bare


def test_one_spelling_of_the_problem_size_in_every_command(capsys):
    listed = {cmd: _help(capsys, cmd) for cmd in ("train", "evaluate", "render")}
    for cmd, text in listed.items():
        assert "--num-customers" in text and "--num-vehicles" in text, cmd
        assert not re.search(r"(?<![\w-])--(vehicles|sizes|env\.[a-z-]+)\b", text), cmd
    parser = build_parser()
    train = ["train", "--stage", "expert", "--out", "x"]
    for spelling in (["--num-customers", "7", "--num-vehicles", "3"],
                     ["--env.num-customers", "7", "--env.num-vehicles", "3"]):  # fmt: skip
        env = config_from_args(parser.parse_args([*train, *spelling])).env
        assert (env.num_customers, env.num_vehicles) == (7, 3)
    for spelling in (["--num-customers", "7", "--num-vehicles", "3"],
                     ["--sizes", "7", "--vehicles", "3"]):  # fmt: skip
        config = sweep_config_from_args(parser.parse_args(["evaluate", "r", *spelling]))
        assert (config.sizes, config.vehicles) == ((7,), (3,))
    for spelling in ("--num-vehicles", "--vehicles"):
        assert parser.parse_args(["render", "p", spelling, "3"]).num_vehicles == 3


def test_bad_values_name_the_option_in_plain_words(capsys):
    train = ["train", "--stage", "mapg", "--out", "never"]
    for argv, message in [
        ([*train, "--num-vehicles", "0"], "--num-vehicles: EnvConfig.num_vehicles must be"),
        ([*train, "--batch-size", "0"], "--batch-size: TrainConfig.batch_size must be"),
        ([*train, "--model.embed-dim", "abc"], "--model.embed-dim: expected an integer; got 'abc'"),
        (["evaluate", "r", "--num-vehicles", "0"], "--num-vehicles: vehicles must be an int >= 1"),
        (["evaluate", "r", "--instances", "x"], "--instances: expected an integer; got 'x'"),
    ]:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err and "invalid literal" not in err, (argv, err)
    for argv in (["render", "p", "--k1", "x"], [*train, "--iterations", "1.5"]):
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2
        err = capsys.readouterr().err
        assert "expected an integer; got" in err and "invalid int value" not in err


def test_cli_reports_bad_values_before_any_compute(tmp_path, capsys):
    out = tmp_path / "never"
    for extra, message in [
        (["--learning-rate", "-1"], "learning_rate"),
        (["--k2-range", "0", "5"], "k2_range"),
        (["--k1-range", "1", "10"], "k1_range"),  # the default M = 10: k1 <= 9
        (["--model.embed-dim", "30", "--model.num-heads", "4"], "num_heads"),
        (["--normalize-advantages", "maybe"], "--normalize-advantages"),
    ]:
        code = main(["train", "--stage", "mapg", "--out", str(out), *extra])
        assert code == 2
        assert message in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:  # argparse's own check of the choices
        main(["train", "--stage", "mapg", "--out", str(out), "--lr-schedule", "step"])
    assert exit_info.value.code == 2
    assert "--lr-schedule: invalid choice: 'step'" in capsys.readouterr().err
    assert not out.exists()


def test_cli_evaluates_a_file_with_baselines_and_hindsight(tmp_path, capsys):
    pytest.importorskip("pyvrp")
    from jaxvrp.cli import main

    path = tmp_path / "tiny.txt"
    path.write_text(SOLOMON)
    out = tmp_path / "eval"
    args = ["evaluate", "cpu-macopo-k20", "--expert", "cpu-expert", "--file", str(path)]
    args += ["--num-vehicles", "2", "--k2", "1", "3", "--hindsight", "0.05", "--out", str(out)]
    assert main([*args, "--no-progress"]) == 0
    data = json.loads((out / "sweep.json").read_text())
    methods = {r["method"] for r in data["rows"]}
    assert {"cpu-macopo-k20", EXPERT, "earliest_due_feasible", "hindsight"} <= methods
    assert {r["set"] for r in data["rows"]} == {"tiny"}
    recorded = data["settings"]  # the SweepConfig it ran with; sizes do not apply to files
    assert recorded["files"] == [str(path)] and recorded["vehicles"] == [2]
    assert recorded["instances"] is None and recorded["labels"] == ["cpu-macopo-k20"]
    views = {(r["k1"], r["k2"]) for r in data["rows"] if r["method"] == "cpu-macopo-k20"}
    assert views == {(1, 3), (1, 1)}
    for name in ("sweep.csv", "sweep.md", "fig4_k1_tiny.png", "fig5_k2_tiny.png", "tv_tiny.png"):
        assert (out / name).stat().st_size > 0
    hindsight = next(r for r in data["rows"] if r["method"] == "hindsight")
    expert = next(r for r in data["rows"] if r["method"] == EXPERT)
    # Two vehicles reach all three customers in their windows (5 km by 20-40, 10 km any
    # time, 20 km by 50-90): the clairvoyant plan serves all three on time.
    assert (hindsight["served"], hindsight["late"], hindsight["mean"]) == (3.0, 0.0, 3.0)
    expert_reward = expert["served"] - expert["late"] - expert["expired"]  # price = penalty = 1
    assert expert["fraction_of_hindsight"] == pytest.approx(expert_reward / 3.0, abs=1e-6)
    (timing,) = [t for t in data["timings"] if t["method"] == "hindsight"]
    assert timing["solver_s_per_instance"] > 0 and timing["late"] == 0
    assert "hindsight" in capsys.readouterr().out
    # --views replaces the grid for files too (the policy's program is reused); without
    # --num-vehicles the fleet is the file's own (2), and the output says so
    out2 = tmp_path / "views"
    args = ["evaluate", "cpu-macopo-k20", "--expert", "cpu-expert", "--file", str(path)]
    args += ["--views", "1:1", "5:9", "--no-baselines", "--out", str(out2)]
    assert main([*args, "--no-progress"]) == 0
    assert "tiny: 2 vehicles (the file's fleet" in capsys.readouterr().out
    rows = json.loads((out2 / "sweep.json").read_text())["rows"]
    views = {(r["k1"], r["k2"]) for r in rows if r["method"] == "cpu-macopo-k20"}
    assert views == {(1, 1), (1, 3)} and {r["M"] for r in rows} == {2}
    # bad values stop before any compute, with the option named
    assert main(["evaluate", "cpu-expert", "--instances", "0"]) == 2
    assert "instances must be an int >= 1" in capsys.readouterr().err
    assert main(["evaluate", "no-such-run", "--out", str(out)]) == 2
    assert "no-such-run" in capsys.readouterr().err
    assert main(["evaluate", "cpu-expert", "--speed-std", "0.2", "--out", str(out)]) == 2
    assert "speed_std is for files" in capsys.readouterr().err
    assert main(["evaluate", "cpu-expert", "--out", str(path)]) == 2  # a file, not a folder
    assert "is a file" in capsys.readouterr().err
    twice = ["evaluate", "cpu-expert", "cpu-expert", "--label", "a", "a", "--out", str(out)]
    assert main(twice) == 2
    assert "labels must be distinct" in capsys.readouterr().err
    assert main(["evaluate", "cpu-expert", "--expert", "cpu-macopo-k2", "--out", str(out)]) == 2
    assert "not an FO expert" in capsys.readouterr().err


def test_jaxvrp_render_writes_an_episode_and_names_bad_options(tmp_path, capsys):
    from PIL import Image

    from jaxvrp.cli import main

    out = tmp_path / "rule.gif"
    args = ["render", "earliest_due_feasible", "--num-customers", "6", "--num-vehicles", "2"]
    assert main([*args, "--k2", "3", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    frames = int(printed.split("(")[1].split(" frames")[0])
    with Image.open(out) as im:
        assert im.n_frames == frames > 0
    assert main([*args, "--k2", "9", "--out", str(out)]) == 2
    assert "--k2 must be in [1, 6]" in capsys.readouterr().err
    assert main([*args, "--out", str(tmp_path / "e.mp4")]) == 2
    assert main(["render", "no-such-policy", "--out", str(out)]) == 2
    assert "no-such-policy" in capsys.readouterr().err
    html = tmp_path / "lookahead.html"
    assert main([*args, "--k2", "3", "--lookahead", "2:2", "--out", str(html)]) == 0
    assert html.exists() and "lookahead (2 scenarios, 2 candidates)" in capsys.readouterr().out
    assert main([*args, "--lookahead", "0:2", "--out", str(html)]) == 2
    assert "--lookahead: scenarios must be" in capsys.readouterr().err
