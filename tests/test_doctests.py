"""The ``>>>`` examples in the docstrings of every module of ``dbmm_rl`` and ``envs`` run and
print what they show."""
import doctest
import importlib
import pkgutil
import types

import pytest

import dbmm_rl
import envs

FLAGS = doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE


def _modules() -> list[str]:
    names = []
    for package in (dbmm_rl, envs):
        names.append(package.__name__)
        for info in pkgutil.walk_packages(package.__path__, prefix=package.__name__ + "."):
            names.append(info.name)
    return sorted(names)


def run_doctests(module: types.ModuleType) -> doctest.TestResults:
    """Run the examples of ``module`` (its own objects only) and return (failed, attempted)."""
    runner = doctest.DocTestRunner(optionflags=FLAGS)
    for test in doctest.DocTestFinder(exclude_empty=True).find(module, module.__name__):
        runner.run(test)
    return runner.summarize(verbose=False)


@pytest.mark.parametrize("name", _modules())
def test_module_examples(name):
    failed, _ = run_doctests(importlib.import_module(name))
    assert failed == 0, f"{failed} doctest example(s) of {name} failed (output above)"


def test_examples_are_found_and_a_wrong_one_fails():
    attempted = {name: run_doctests(importlib.import_module(name)).attempted
                 for name in ("dbmm_rl.training.config", "dbmm_rl.benchmarks.registry", "dbmm_rl.benchmarks.metrics")}
    assert all(count > 0 for count in attempted.values()), attempted
    module = types.ModuleType("wrong_example")
    module.__doc__ = ">>> 1 + 1\n3\n"
    assert run_doctests(module) == (1, 1)
