"""The package as users meet it: every public name documented, `__all__` lists that hold
what they name, one version, the type-hint marker."""

from __future__ import annotations

import importlib
import inspect
from pathlib import Path

import pytest

import jaxvrp

PUBLIC_MODULES = ["jaxvrp", "jaxvrp.env", "jaxvrp.policy", "jaxvrp.train", "jaxvrp.eval"]


@pytest.mark.parametrize("module_name", PUBLIC_MODULES)
def test_every_public_name_exists_and_has_a_docstring(module_name):
    module = importlib.import_module(module_name)
    assert inspect.getdoc(module), f"{module_name} has no docstring"
    names = module.__all__
    assert len(names) == len(set(names)), f"{module_name}.__all__ repeats a name"
    undocumented = []
    for name in names:
        obj = getattr(module, name)  # AttributeError: __all__ names what is not there
        if inspect.isclass(obj) or inspect.isfunction(obj):
            if not (obj.__doc__ or "").strip():
                undocumented.append(name)
    assert not undocumented, f"{module_name}: no docstring on {undocumented}"


def test_the_names_users_reach_for_are_exported():
    import jaxvrp.env
    import jaxvrp.eval

    assert {"read_instance", "validate_instance", "pad_instance"} <= set(jaxvrp.env.__all__)
    assert {"file_sweep", "k_sweep", "sweep_instances"} <= set(jaxvrp.eval.__all__)
    assert {"load_policy", "shipped_policies", "read_instance"} <= set(jaxvrp.__all__)
    assert "cpu-expert" in jaxvrp.shipped_policies()


def test_one_version_and_the_type_marker():
    import tomllib

    root = Path(jaxvrp.__file__).resolve().parent
    pyproject = root.parent / "pyproject.toml"
    if pyproject.exists():  # a source tree (or an editable install)
        assert jaxvrp.__version__ == tomllib.loads(pyproject.read_text())["project"]["version"]
    assert (root / "py.typed").is_file()


@pytest.mark.parametrize("module_name", PUBLIC_MODULES)
def test_the_lazy_names_are_exactly_all_and_load_on_first_use(module_name):
    # each package lists its public names once as TYPE_CHECKING imports (jaxvrp._lazy):
    # the lazily loaded names and __all__ must agree, and each name resolves
    from jaxvrp._lazy import _exports

    module = importlib.import_module(module_name)
    assert set(_exports(module.__file__)) == set(module.__all__)
    assert set(module.__all__) <= set(dir(module))
    with pytest.raises(AttributeError, match="has no attribute 'no_such_name'"):
        module.no_such_name  # noqa: B018


def test_the_project_addresses_agree():
    import tomllib

    root = Path(jaxvrp.__file__).resolve().parent.parent
    if not (root / "pyproject.toml").exists():
        pytest.skip("not a source tree")
    urls = tomllib.loads((root / "pyproject.toml").read_text())["project"]["urls"]
    mkdocs = (root / "mkdocs.yml").read_text()
    citation = (root / "CITATION.cff").read_text()
    assert f"repo_url: {urls['Repository']}\n" in mkdocs
    assert f"site_url: {urls['Documentation']}\n" in mkdocs
    assert f'repository-code: "{urls["Repository"]}"' in citation
    assert f'url: "{urls["Documentation"]}"' in citation
