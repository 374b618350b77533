"""The public face: ``import gtsam_mig as gm`` gives each curated name, the defining module's own object."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

import pytest

import gtsam_mig as gm

FACE = Path(gm.__file__)


@pytest.mark.parametrize("name", gm.__all__)
def test_every_name_is_its_home_modules_object(name):
    value = getattr(gm, name)
    if name in gm._MODULES:
        assert value is importlib.import_module(gm._MODULES[name])
        return
    home = gm._HOMES[name]
    assert value is getattr(importlib.import_module(home), name)
    defined = getattr(value, "__module__", home)
    assert defined == home or defined.startswith(home + "."), f"{name} is defined in {defined}, not under {home}"


def test_type_checkers_see_the_same_names():
    """The TYPE_CHECKING imports (for editors and mypy) list exactly the runtime table."""
    tree = ast.parse(FACE.read_text())
    block = next(n for n in tree.body if isinstance(n, ast.If) and getattr(n.test, "id", "") == "TYPE_CHECKING")
    seen = {}
    for node in block.body:
        assert isinstance(node, ast.ImportFrom)
        for alias in node.names:
            seen[alias.asname or alias.name] = f"{node.module}.{alias.name}"
    runtime = {name: f"{home}.{name}" for name, home in gm._HOMES.items()}
    runtime |= {name: module for name, module in gm._MODULES.items()}
    assert seen == runtime


def test_the_face_is_short_and_listed():
    assert 20 <= len(gm.__all__) <= 60
    assert len(set(gm.__all__)) == len(gm.__all__)
    assert set(gm.__all__) <= set(dir(gm))


def test_importing_the_face_imports_nothing_heavy():
    """Names load on first use: `import gtsam_mig` pulls in neither GTSAM nor any sub-package."""
    code = ("import sys, gtsam_mig; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('gtsam', 'scipy', 'pyproj', 'numba') "
            "or m.startswith('gtsam_mig.')))")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert loaded == "[]"


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'geoposition_fast'"):
        gm.geoposition_fast  # noqa: B018
    from gtsam_mig import cli  # a sub-package that is not a face name still imports

    assert callable(cli.main)


def test_the_face_geopositions_the_shipped_testbed():
    testbed = gm.datasets.reference_log10()
    result = gm.geoposition(testbed.observations(), crs=testbed.crs)
    assert isinstance(result, gm.GeopositionResult) and result.n_images == 10
    with pytest.raises(gm.errors.TooFewImagesError):
        gm.geoposition(testbed.observations()[:1])
