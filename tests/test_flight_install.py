"""The flight role's install (issue 18): a fresh venv with only `pip install '<checkout>[flight]'` in it, as a
companion computer installs (docs/companion.md). It has none of the simulator's or training's packages
(Open3D, JSBSim, matplotlib, torch), its `python -m flight --warm-up` fills its own numba cache, its wheel
ships the policies, and its flight process (the installed copy, run outside the repository, with the
policies it ships) flies missions/five_obstacles.yaml against this venv's SITL (simple vehicle) to the goal
and lands.

The venv is built once for the module (a minute, most of it pip; pip's cache makes a second run faster).
The checkout is copied first (what git would commit: tracked and untracked files, not the ignored ones):
pip builds the wheel in the folder it is given, and in the repository that would leave build/ behind,
whose stale files a later wheel would ship. Slow: marked `slow`, run by `make test` (`-m "not slow"`
leaves it out).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest

from flight.log.reader import read_log
from tests.conftest import REPO
from tests.test_security_flight import assert_flown_to_the_goal, start_signed_flight

pytestmark = pytest.mark.slow

PIP_TIMEOUT_S = 1800  # a cold pip cache downloads onnxruntime, numba, llvmlite, numpy, ...
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
SHIPPED_POLICIES = sorted((REPO / "policies" / "models").glob("*.onnx"))
# What only the simulator and training bring; none of it may be importable in the flight install.
NOT_IMPORTABLE = ("open3d", "jsbsim", "torch", "matplotlib", "ray")


def distribution_name(requirement: str) -> str:
    """A requirement's distribution name, normalized (PEP 503): "Open3D_cpu==0.20.0" -> "open3d-cpu"."""
    match = re.match(r"[A-Za-z0-9][A-Za-z0-9._-]*", requirement.strip())
    assert match, requirement
    return re.sub(r"[-_.]+", "-", match.group(0)).lower()


def not_in_the_flight_install() -> set[str]:
    """The distributions of the [sim], [train], [dev] and [cluster] extras that the base install does not list, and
    Open3D's other name: the flight install must have none of them."""
    extras = PYPROJECT["project"]["optional-dependencies"]
    base = {distribution_name(r) for r in PYPROJECT["project"]["dependencies"]}
    others = {distribution_name(r) for role in ("sim", "train", "dev", "cluster") for r in extras[role]}
    return (others | {"open3d", "open3d-cpu", "jsbsim", "torch", "matplotlib"}) - base - {"dualtrack"}


@dataclass
class FlightVenv:
    root: Path
    python: Path
    site_packages: Path
    elsewhere: Path  # a working folder outside the repository: `python -m flight` there imports the installed copy
    env: dict[str, str]  # for its processes: nothing of this venv's, numba's cache in numba_cache
    numba_cache: Path
    pip_seconds: float

    def run(self, *args: str, timeout_s: float = 300.0, env: dict[str, str] | None = None):
        return subprocess.run(
            [str(self.python), *args],
            cwd=self.elsewhere,
            env=env or self.env,
            capture_output=True,
            text=True,
            timeout=timeout_s,
            check=False,
        )

    def inspect(self, code: str) -> dict:
        """The JSON that `code` prints, run by the venv's python."""
        out = self.run("-c", code)
        assert out.returncode == 0, out.stdout + out.stderr
        return json.loads(out.stdout.strip().splitlines()[-1])


def copy_checkout(to: Path) -> None:
    """The files git would commit (tracked, and untracked but not ignored), as they are in the working tree."""
    listed = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=REPO,
        capture_output=True,
        check=True,
    ).stdout.decode()
    for name in filter(None, listed.split("\0")):
        source = REPO / name
        if not source.exists():  # deleted in the working tree, not yet in the index
            continue
        (to / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source, to / name, follow_symlinks=False)


@pytest.fixture(scope="module")
def flight_venv(tmp_path_factory) -> FlightVenv:
    root = tmp_path_factory.mktemp("flight_install")
    source, venv = root / "checkout", root / "venv"
    copy_checkout(source)
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=300)
    python = venv / "bin" / "python"
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    env.update(PYTHONNOUSERSITE="1", NUMBA_CACHE_DIR=str(root / "numba_cache"), PATH=f"{venv / 'bin'}:{env['PATH']}")
    begin = time.monotonic()
    try:
        pip = subprocess.run(
            [str(python), "-m", "pip", "install", "--no-input", f"{source}[flight]"],
            cwd=root,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            timeout=PIP_TIMEOUT_S,
            check=False,
        )
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"pip install '.[flight]' took over {PIP_TIMEOUT_S} s:\n{exc.output or ''}")
    if pip.returncode != 0:
        pytest.fail(f"pip install '.[flight]' failed (exit {pip.returncode}):\n{pip.stdout[-20000:]}")
    elsewhere = root / "elsewhere"
    elsewhere.mkdir()
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    return FlightVenv(
        root, python, Path(site), elsewhere, env, root / "numba_cache", round(time.monotonic() - begin, 1)
    )


def test_the_flight_install_has_no_simulator_and_no_torch(flight_venv):
    installed = flight_venv.inspect(
        "import json, importlib.metadata as m\n"
        "print(json.dumps(sorted({d.metadata['Name'] for d in m.distributions()})))"
    )
    names = {distribution_name(n) for n in installed}
    assert "dualtrack" in names
    assert {distribution_name(r) for r in PYPROJECT["project"]["dependencies"]} <= names
    assert not names & not_in_the_flight_install(), sorted(names & not_in_the_flight_install())

    pip_list = flight_venv.run("-m", "pip", "list", "--format=json")
    assert pip_list.returncode == 0, pip_list.stderr
    assert {distribution_name(p["name"]) for p in json.loads(pip_list.stdout)} >= names - {"pip", "setuptools"}
    check = flight_venv.run("-m", "pip", "check")
    assert check.returncode == 0, check.stdout + check.stderr  # every requirement of what is there is there

    imports = flight_venv.inspect(
        "import importlib, json\n"
        "out = {}\n"
        f"for name in {NOT_IMPORTABLE!r}:\n"
        "    try:\n"
        "        importlib.import_module(name)\n"
        "        out[name] = 'imported'\n"
        "    except ImportError as exc:\n"
        "        out[name] = type(exc).__name__\n"
        "print(json.dumps(out))"
    )
    assert imports == dict.fromkeys(NOT_IMPORTABLE, "ModuleNotFoundError")
    print(f"flight install: pip took {flight_venv.pip_seconds} s; {len(names)} distributions: {sorted(names)}")


def test_the_warm_up_compiles_into_its_own_cache(flight_venv):
    warm = flight_venv.run("-m", "flight", "--warm-up")
    assert warm.returncode == 0, warm.stdout + warm.stderr
    assert f"compiled or loaded ({flight_venv.numba_cache})" in warm.stdout, warm.stdout
    assert int(re.search(r"(\d+) kernel signatures", warm.stdout).group(1)) > 0
    cached = list(flight_venv.numba_cache.rglob("*.nbi"))
    assert cached, f"nothing in {flight_venv.numba_cache}"
    assert not list(flight_venv.site_packages.rglob("*.nbi"))  # nothing beside the installed sources


def test_the_wheel_ships_the_policies(flight_venv):
    assert "*.onnx" in PYPROJECT["tool"]["setuptools"]["package-data"]["*"]
    assert {p.name for p in SHIPPED_POLICIES} >= {"trt.onnx", "cva.onnx"}
    found = flight_venv.inspect(
        "import json, importlib.metadata as m, policies.brain as b\n"
        "files = [str(f) for f in m.files('dualtrack') if str(f).endswith('.onnx')]\n"
        "print(json.dumps({'models_dir': str(b.MODELS_DIR), 'files': sorted(files)}))"
    )
    models_dir = Path(found["models_dir"])
    assert models_dir == flight_venv.site_packages / "policies" / "models"  # the default --models: installed
    assert found["files"] == [f"policies/models/{p.name}" for p in SHIPPED_POLICIES]  # in the wheel's RECORD
    for shipped in SHIPPED_POLICIES:
        assert (models_dir / shipped.name).read_bytes() == shipped.read_bytes()


def test_the_installed_flight_process_flies_five_obstacles_and_lands(flight_venv, tmp_path, cleanup):
    where = flight_venv.inspect(
        "import json, flight, policies, perception; "
        "print(json.dumps([m.__file__ for m in (flight, policies, perception)]))"
    )
    for file in where:
        assert Path(file).is_relative_to(flight_venv.site_packages), where  # the installed copy, not the checkout

    sitl, flight, mission_file = start_signed_flight(
        tmp_path, cleanup, models=None, python=flight_venv.python, cwd=flight_venv.elsewhere, env=flight_venv.env
    )
    rc = flight.wait(180.0)
    assert rc == 0, flight.output
    events = assert_flown_to_the_goal(sitl, flight, mission_file)
    assert next(e for e in events if e["event"] == "exit")["code"] == 0

    # The process's own log: the flight package and the policies it ran were the venv's.
    log = read_log(flight.log_dir)
    assert log.complete and log.problem is None
    main = Path(log.meta["argv"][0])
    assert main == flight_venv.site_packages / "flight" / "__main__.py", main
    for kind in ("trt", "cva"):
        model = log.models[kind]
        assert Path(model["file"]) == flight_venv.site_packages / "policies" / "models" / f"{kind}.onnx"
        shipped = (REPO / "policies" / "models" / f"{kind}.onnx").read_bytes()
        assert model["sha256"] == hashlib.sha256(shipped).hexdigest()
    versions = json.loads(log.dualtrack["versions_json"])
    assert versions["dualtrack"] == PYPROJECT["project"]["version"]
    assert versions["open3d"] is None and versions["open3d-cpu"] is None
