"""Every name the packages export resolves to the object of the module it names."""
import importlib

import pytest

import dbmm_rl
import envs


@pytest.mark.parametrize("package", [dbmm_rl, envs], ids=["dbmm_rl", "envs"])
def test_every_export_resolves(package):
    for name in package.__all__:
        module = importlib.import_module(package._EXPORTS[name])
        assert getattr(package, name) is getattr(module, name)


def test_unknown_attribute_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no_such_name"):
        _ = dbmm_rl.no_such_name


def test_gymnasium_ids_registered_on_import():
    import gymnasium

    for env_id in ("dbmm/BridgeMaintenance-v0", "dbmm/ContinuousMaintenance-v0", "dbmm/RailwayMaintenance-v0"):
        assert env_id in gymnasium.registry


def test_every_package_directory_is_shipped():
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    setuptools = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    on_disk = {".".join(p.parent.relative_to(root).parts) for top in ("dbmm_rl", "envs")
               for p in (root / top).rglob("__init__.py")}
    assert set(setuptools["packages"]) == on_disk | {"dbmm_rl.conf"}
    assert setuptools["package-dir"] == {"dbmm_rl.conf": "conf"}
    shipped = {p.relative_to(root / "conf").as_posix() for p in (root / "conf").rglob("*.yaml")}
    patterns = setuptools["package-data"]["dbmm_rl.conf"]
    assert all(any(Path(f).match(pat) or ("/" not in f and pat == "*.yaml") for pat in patterns) for f in shipped)
