"""The project as a built wheel, not only as a checkout: pyproject.toml's package list is every
package there is, and a wheel installed from benchmarks/offline_bundle.sh's bundle (as on a
machine without network) trains from its own packaged configs (conf/ ships as motion_rvq/conf),
without the checkout on its path."""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest
from setuptools import find_namespace_packages

REPO = Path(__file__).resolve().parent.parent


def test_the_package_list_is_every_package_and_the_configs():
    tomllib = pytest.importorskip("tomllib")
    listed = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    found = find_namespace_packages(
        where=str(REPO), include=["motion_rvq*", "datamodules*", "hydra_plugins*"]
    )
    wanted = {*found, "motion_rvq.conf"}
    assert set(listed) == wanted, (
        f"pyproject.toml's [tool.setuptools] packages: add {sorted(wanted - set(listed))}, "
        f"remove {sorted(set(listed) - wanted)}"
    )


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> tuple[Path, Path]:
    """benchmarks/offline_bundle.sh's folder for this checkout, and its install.sh's install into a
    folder (the wheels only, no dependencies, no index): (the bundle, the installed folder)."""
    root = tmp_path_factory.mktemp("offline")
    made = subprocess.run(["bash", str(REPO / "benchmarks" / "offline_bundle.sh"), str(root / "bundle")],
                          capture_output=True, text=True, env={**os.environ, "PYTHON": sys.executable})  # fmt: skip
    assert made.returncode == 0, made.stderr[-3000:]
    assert "offline_bundle: 4 wheels and" in made.stdout  # the project's, hydra-core's, omegaconf's, antlr4's
    from datamodules import deepmimic

    assert len(deepmimic.clip_paths(root / "bundle" / "motions")) == 20  # all of data=demo's clips
    target = root / "site"
    installed = subprocess.run(["bash", str(root / "bundle" / "install.sh"), str(target)], capture_output=True,
                               text=True, env={**os.environ, "PYTHON": sys.executable})  # fmt: skip
    assert installed.returncode == 0, installed.stderr[-3000:]
    assert f'export PYTHONPATH="{target}' in installed.stdout
    assert "motion-rvq installed; still missing here: nothing" in installed.stdout  # all here, in this venv
    return root / "bundle", target


def test_an_installed_wheel_trains_from_its_own_configs(bundle, tmp_path):
    """`motion-rvq-train` as its console script runs it (`motion_rvq.cli.train:cli`), from an empty
    directory, with the installed folder first on the path and site's processing off (-S), so
    neither the checkout nor an editable install of it is found; the dependencies come from this
    environment. data=demo from the bundle's clips, as on a machine without pybullet."""
    clips, installed = bundle[0] / "motions", bundle[1]
    paths = sysconfig.get_paths()
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join(dict.fromkeys([str(installed), paths["purelib"], paths["platlib"]])),
    }
    code = (
        "import sys, motion_rvq\n"
        "from motion_rvq.cli.common import CONFIG_DIR\n"
        "print('package', motion_rvq.__file__)\n"
        "print('configs', CONFIG_DIR)\n"
        "from motion_rvq.cli.train import cli\n"
        f"sys.argv = ['motion-rvq-train', '+data.builder_kwargs.motions_dir={clips}', 'trainer.max_steps=2']\n"
        "cli()\n"
    )
    proc = subprocess.run([sys.executable, "-S", "-c", code], cwd=tmp_path, env=env, capture_output=True,
                          text=True, timeout=600)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = dict(
        line.split(" ", 1) for line in proc.stdout.splitlines() if line.startswith(("package ", "configs "))
    )
    assert Path(lines["package"]).is_relative_to(installed)
    assert Path(lines["configs"]) == installed / "motion_rvq" / "conf"
    assert "finished" in proc.stdout and "at step 2" in proc.stdout
    assert len(list(tmp_path.glob("outputs/*/*/checkpoints/last.ckpt"))) == 1
