"""The native modules: declared in setup.py, built when the project is installed, imported at run time
without a compiler; a missing one is named, with how to build it."""

from __future__ import annotations

import importlib
import os
import runpy
import subprocess
import sys
from pathlib import Path

import pytest
import setuptools

from curvvae import native

ROOT = Path(__file__).resolve().parents[1]


def _extensions() -> list[setuptools.Extension]:
    """setup.py's ext_modules, read without running setup()."""
    mp = pytest.MonkeyPatch()
    mp.setattr(setuptools, "setup", lambda **kw: None)
    try:
        return runpy.run_path(str(ROOT / "setup.py"), run_name="setup")["ext_modules"]
    finally:
        mp.undo()


def test_every_declared_module_is_built_and_imports():
    names = [e.name for e in _extensions()]
    assert {"services.runtime._awake", "services.rt_controller._tick", "curvvae.models._fused_vae"} <= set(names)
    for name in names:
        assert native.require(name, "this test").__name__ == name


def test_nothing_installed_is_built_for_the_build_host_alone():
    for e in _extensions():
        assert not any(f.startswith(("-march=native", "-mtune=native", "-mcpu=native")) for f in e.extra_compile_args), e.name


def test_the_modules_import_with_no_compiler_on_the_path(tmp_path):
    names = [e.name for e in _extensions()]
    env = {**os.environ, "PATH": str(tmp_path), "CC": str(tmp_path / "no-cc")}  # an empty folder: no cc, no gcc
    code = "import importlib, sys; [importlib.import_module(n) for n in sys.argv[1:]]; print('ok')"
    proc = subprocess.run([sys.executable, "-c", code, *names], env=env, cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def test_a_missing_module_is_named_with_what_needs_it_and_how_to_build_it():
    with pytest.raises(native.NativeUnavailable) as e:
        native.require("services.runtime._not_built", "the loop's spinner")
    text = str(e.value)
    assert "services.runtime._not_built" in text and "the loop's spinner" in text and "scripts/setup.sh" in text
    assert importlib.util.find_spec("services.runtime._not_built") is None
