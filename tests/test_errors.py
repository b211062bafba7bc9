"""Every exception class the package defines derives from the one root, UwbledgerError."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import pytest

import uwbledger
from uwbledger.errors import UwbledgerError
from uwbledger.io.dwm1001 import Dwm1001Error
from uwbledger.localization.frames import FrameError
from uwbledger.localization.selfcal import SelfCalibrationError


def _package_modules() -> list[str]:
    return [m.name for m in pkgutil.walk_packages(uwbledger.__path__, prefix="uwbledger.")]


def _defined_exceptions() -> list[type[BaseException]]:
    """Exception classes defined (not just imported) in any module of the package."""
    found = []
    for name in _package_modules():
        module = importlib.import_module(name)  # a module that cannot import fails the test
        for obj in vars(module).values():
            if inspect.isclass(obj) and issubclass(obj, BaseException) and obj.__module__ == name:
                found.append(obj)
    return found


def test_the_walk_sees_the_whole_package() -> None:
    names = _package_modules()
    assert "uwbledger.errors" in names
    assert "uwbledger.ledger.fabric.shim" in names  # a subpackage two floors down
    assert len(names) > 50


def test_every_exception_of_the_package_derives_from_the_root() -> None:
    classes = _defined_exceptions()
    assert len(classes) > 10  # the walk found the package's errors at all
    stray = sorted(f"{c.__module__}.{c.__qualname__}" for c in classes if not issubclass(c, UwbledgerError))
    assert stray == []


@pytest.mark.parametrize(
    ("error", "older_base"),
    [(FrameError, ValueError), (SelfCalibrationError, ValueError), (Dwm1001Error, RuntimeError)],
)
def test_errors_keep_their_older_base(error: type[Exception], older_base: type[Exception]) -> None:
    with pytest.raises(older_base):
        raise error("x")
    with pytest.raises(UwbledgerError):
        raise error("x")
