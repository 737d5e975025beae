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
