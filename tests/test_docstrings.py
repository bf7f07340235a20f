"""Every runnable example in the library's docstrings runs and prints what it says."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest

import tdm_mbrl


def library_modules() -> list[str]:
    names = []
    for info in pkgutil.walk_packages(tdm_mbrl.__path__, prefix="tdm_mbrl."):
        if info.name != "tdm_mbrl.__main__":
            names.append(info.name)
    return sorted(names)


@pytest.mark.parametrize("name", library_modules())
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS, verbose=False)
    assert result.failed == 0, f"{result.failed} docstring example(s) of {name} failed"
