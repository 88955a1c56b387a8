"""Tests that need a Debian package: skip on a fresh machine, fail in CI.

The README's test command must pass on a machine with only Python, gcc and
make, so a test whose tool or library comes from Debian skips there with a
reason naming the package.  CI (``CI=true``, set by ``.ci/run``, which
installs the packages) must run every one of them, so there the same gap is a
failure instead of a silent skip.
"""
import importlib
import os
import shutil

import pytest


def in_ci() -> bool:
    return os.environ.get("CI", "").lower() == "true"


def missing(what: str, package: str) -> None:
    """Skip (fresh machine) or fail (CI) because ``what`` needs Debian's ``package``."""
    reason = f"{what} needs Debian's {package} (apt-get install {package})"
    if in_ci():
        pytest.fail(f"CI=true but {reason}", pytrace=False)
    pytest.skip(reason, allow_module_level=True)


def require_program(program: str, package: str) -> str:
    """The path of ``program``, or skip/fail naming the Debian package that ships it."""
    path = shutil.which(program)
    if path is None:
        missing(f"the program {program}", package)
    return path


def import_or_skip(module: str, package: str):
    """Import ``module``; a missing native library raises OSError, not ImportError
    (ecospy without libtbb12), so both mean: the system package is missing."""
    try:
        return importlib.import_module(module)
    except (ImportError, OSError) as exc:
        missing(f"import {module} ({exc})", package)

