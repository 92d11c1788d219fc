"""What a newcomer reads and runs first agrees with itself: the package metadata builds without
deprecation warnings, and the README's install line is the Makefile's."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_license_is_an_spdx_expression_with_a_setuptools_that_reads_it():
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert pyproject["project"]["license"] == "MIT"  # a table is deprecated since setuptools 77
    (requirement,) = [r for r in pyproject["build-system"]["requires"] if r.startswith("setuptools")]
    minimum = re.fullmatch(r"setuptools>=(\d+)(\.\d+)*", requirement)
    assert minimum is not None and int(minimum[1]) >= 77, requirement


def test_readme_install_matches_the_makefile():
    makefile = (ROOT / "Makefile").read_text()
    readme = (ROOT / "README.md").read_text()
    (extras,) = re.findall(r"pip install -q -e '\.\[([\w,]+)\]'", makefile)
    assert f"`{extras}` extras" in readme and f"pip install -e '.[{extras}]'" in readme
    assert "https://download.pytorch.org/whl/cpu" in readme  # how CPU-only users avoid the CUDA wheel
