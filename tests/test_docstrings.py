"""Every runnable example in the library's docstrings runs and prints what it says."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import tdm_mbrl
import tdm_mbrl.controllers
import tdm_mbrl.envs


def library_modules() -> list[str]:
    # envs/ and controllers/ are installed inside the namespace from folders of their own, so
    # each package is walked by itself.
    names = set()
    for package in (tdm_mbrl, tdm_mbrl.envs, tdm_mbrl.controllers):
        names.add(package.__name__)
        for info in pkgutil.walk_packages(package.__path__, prefix=package.__name__ + "."):
            names.add(info.name)
    return sorted(names)


@pytest.mark.parametrize("name", library_modules())
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS, verbose=False)
    assert result.failed == 0, f"{result.failed} docstring example(s) of {name} failed"
