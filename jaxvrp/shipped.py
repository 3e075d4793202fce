"""What ships inside the package, by name: the trained policies (`shipped_policies`,
loaded with `jaxvrp.load_policy(name)`) and two Solomon VRPTW instances
(`shipped_instances`, R101 and RC101: `jaxvrp.read_instance("R101")`,
`jaxvrp evaluate POLICY --file R101`). Pure Python: the command line lists these names
in its help without importing JAX.
"""

from __future__ import annotations

from pathlib import Path

POLICIES = Path(__file__).resolve().parent / "policies"
INSTANCES = Path(__file__).resolve().parent / "data" / "solomon"
CONFIG_FILE = "config.json"


def shipped_policies() -> list[str]:
    """Names of the policies that ship with jaxvrp (`load_policy(name)`)."""
    if not POLICIES.is_dir():
        return []
    return sorted(p.name for p in POLICIES.iterdir() if (p / CONFIG_FILE).is_file())


def shipped_instances() -> list[str]:
    """Names of the instance files that ship with jaxvrp (`example_file(name)`)."""
    if not INSTANCES.is_dir():
        return []
    return sorted(p.stem for p in INSTANCES.glob("*.txt"))


def example_file(name: str) -> Path:
    """The path of the shipped instance file `name` ("R101" or "RC101", with or without
    ".txt"); `ValueError` naming the shipped ones for any other name."""
    stem = str(name).removesuffix(".txt")
    if stem not in shipped_instances():
        raise ValueError(
            f"{name}: no instance file of that name ships with jaxvrp (shipped: "
            f"{', '.join(shipped_instances()) or 'none'})"
        )
    return INSTANCES / f"{stem}.txt"


def instance_path(path_or_name: str | Path) -> Path:
    """`path_or_name` itself if that file exists, else the shipped instance of that name
    (as `run_path` resolves policies); the path unchanged if it is neither (the reader
    then says there is no such file)."""
    path = Path(path_or_name)
    if path.exists() or str(path_or_name).removesuffix(".txt") not in shipped_instances():
        return path
    return example_file(str(path_or_name))
