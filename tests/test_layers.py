"""The layers (docs/DESIGN.md, "Layers") hold, and the contract that checks them catches what it must.

`lint-imports` runs the contracts of pyproject.toml; `make test` runs it before the tests, and the first test
here runs it too, on the real tree. The others run tests/layers_contract.py's `role_layers` contract on small
packages written for each case: an upward import (at module level, or lazy inside a function), a forbidden
external package (directly, or from a layer below the one it is forbidden to), and a circle between
siblings; each must break the contract, naming the import, and the same packages without it must keep it.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests.conftest import REPO

LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")

CONFIG = """
[importlinter]
root_packages =
    roof
    low
include_external_packages = True
contract_types =
    role_layers: tests.layers_contract.RoleLayersContract

[importlinter:contract:layers]
name = layers
type = role_layers
layers =
    roof.cli
    roof
    low
forbidden_externals =
    roof: extpkg

[importlinter:contract:circles]
name = circles
type = acyclic_siblings
ancestors =
    roof
    low
"""

CLEAN = {
    "low/__init__.py": "",
    "low/core.py": "import math\n",
    "roof/__init__.py": "",
    "roof/mid.py": "from low import core\n",
    "roof/cli/__init__.py": "",
    "roof/cli/main.py": "import extpkg\nfrom roof import mid\nfrom low import core\n",  # the roof may import all
    "extpkg/__init__.py": "",
}


def lint(tmp_path: Path, files: dict[str, str]) -> subprocess.CompletedProcess:
    for name, text in files.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))
    (tmp_path / ".importlinter").write_text(CONFIG)
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{REPO}"}
    return subprocess.run(
        [str(LINT_IMPORTS), "--config", ".importlinter", "--no-cache"],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_the_real_tree_keeps_every_contract():
    result = subprocess.run([str(LINT_IMPORTS), "--no-cache"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "2 kept, 0 broken" in result.stdout


def test_clean_packages_keep_the_contracts(tmp_path):
    result = lint(tmp_path, CLEAN)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "2 kept, 0 broken" in result.stdout


@pytest.mark.parametrize(
    ("name", "text", "reported"),
    [
        ("low/core.py", "from roof import mid\n", "low.core (low) imports roof.mid (roof, a layer above it)"),
        (
            "low/core.py",
            "def later():\n    from roof.cli import main\n    return main\n",
            "low.core (low) imports roof.cli.main (roof.cli, a layer above it)",
        ),
        ("roof/mid.py", "import roof.cli.main\n", "roof.mid (roof) imports roof.cli.main (roof.cli, a layer above it)"),
        ("roof/mid.py", "import extpkg\n", "roof.mid (roof) imports extpkg: extpkg is forbidden to roof"),
        ("low/core.py", "import extpkg\n", "low.core (low) imports extpkg: extpkg is forbidden to low"),
    ],
    ids=["upward", "upward-lazy", "into-the-roof", "external", "external-below"],
)
def test_a_forbidden_import_breaks_the_layers(tmp_path, name, text, reported):
    result = lint(tmp_path, {**CLEAN, name: text})
    assert result.returncode == 1, result.stdout + result.stderr
    out = " ".join(result.stdout.split())  # the report wraps long lines
    assert reported in out, result.stdout
    assert "layers BROKEN" in out


def test_a_circle_between_siblings_breaks_the_contracts(tmp_path):
    files = {**CLEAN, "roof/other.py": "from roof import mid\n", "roof/mid.py": "from roof import other\n"}
    result = lint(tmp_path, files)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "circles BROKEN" in " ".join(result.stdout.split())
