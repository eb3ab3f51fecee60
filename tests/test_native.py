"""The native modules: declared in setup.py, built when the project is installed, imported at run time
without a compiler; a missing one is named, with how to build it; one built from other sources than the
tree's (a stale in-place build) is refused, saying to reinstall."""

from __future__ import annotations

import importlib
import importlib.util
import os
import runpy
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import setuptools

from curvvae import native

ROOT = Path(__file__).resolve().parents[1]


def _setup() -> dict:
    """setup.py's globals, read without running setup()."""
    mp = pytest.MonkeyPatch()
    mp.setattr(setuptools, "setup", lambda **kw: None)
    try:
        return runpy.run_path(str(ROOT / "setup.py"), run_name="setup")
    finally:
        mp.undo()


def _extensions() -> list[setuptools.Extension]:
    return _setup()["ext_modules"]


def test_every_declared_module_is_built_and_imports():
    names = [e.name for e in _extensions()]
    assert {"services.rt_controller._tick", "services.planner._native", "curvvae.models._fused_vae"} <= set(names)
    for name in names:
        assert native.require(name, "this test").__name__ == name


def test_nothing_installed_is_built_for_the_build_host_alone():
    for e in _extensions():
        assert not any(f.startswith(("-march=native", "-mtune=native", "-mcpu=native")) for f in e.extra_compile_args), e.name


def test_the_modules_import_with_no_compiler_on_the_path(tmp_path):
    names = [e.name for e in _extensions()]
    env = {**os.environ, "PATH": str(tmp_path), "CC": str(tmp_path / "no-cc")}  # an empty folder: no cc, no gcc
    code = ("import sys; from curvvae import native; [native.require(n, 'this test') for n in sys.argv[1:]]; "
            "print('ok')")
    proc = subprocess.run([sys.executable, "-c", code, *names], env=env, cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def test_a_missing_module_is_named_with_what_needs_it_and_how_to_build_it():
    with pytest.raises(native.NativeUnavailable) as e:
        native.require("services.runtime._not_built", "the loop's spinner")
    text = str(e.value)
    assert "services.runtime._not_built" in text and "the loop's spinner" in text and "scripts/setup.sh" in text
    assert importlib.util.find_spec("services.runtime._not_built") is None


# -- built from the sources in the tree -----------------------------------------------------------------


def test_each_module_carries_the_digest_of_its_c_file_and_everything_it_includes():
    setup = _setup()
    for e in _extensions():
        module = importlib.import_module(e.name)
        files = module.SOURCES.split(":")
        assert files == setup["sources"](e.sources[0]) and files[0] == e.sources[0], e.name
        assert "curvvae/native.h" in files  # the bindings' shared part is in every digest
        assert module.SOURCE_SHA256 == native.source_digest(ROOT, files), e.name
        assert native.stale_reason(module) is None


def test_every_c_file_of_the_project_is_built_or_included_by_a_module():
    built = {f for e in _extensions() for f in _setup()["sources"](e.sources[0])}
    on_disk = {p.relative_to(ROOT).as_posix() for top in ("curvvae", "services", "proto")
               for p in (ROOT / top).rglob("*.[ch]")}
    assert on_disk <= built, on_disk - built


def _copy(module_name: str, tmp: Path, change: bytes | None) -> object:
    """The built module `module_name` and its sources copied into `tmp` as they lie in the tree, the first
    source's first byte replaced by `change` (None: left alone), the copy loaded under its own name."""
    built = importlib.import_module(module_name)
    so = Path(built.__file__)
    target = tmp / so.relative_to(ROOT)
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(so, target)
    for i, rel in enumerate(built.SOURCES.split(":")):
        (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
        data = (ROOT / rel).read_bytes()
        if i == 0 and change is not None:
            assert data[:1] != change
            data = change + data[1:]
        (tmp / rel).write_bytes(data)
    spec = importlib.util.spec_from_file_location(module_name, target)
    try:
        copy = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(copy)
    finally:
        sys.modules[module_name] = built  # loading an extension module puts it there: the built one stays
    return copy


@pytest.mark.parametrize("name", ["services.planner._native", "curvvae.models._fused_vae"])
def test_a_module_whose_source_changed_after_its_build_is_refused_saying_to_reinstall(tmp_path, monkeypatch, name):
    assert native.stale_reason(_copy(name, tmp_path / "same", None)) is None
    stale = _copy(name, tmp_path / "edited", b"#")  # one byte of the C file differs from what was built
    reason = native.stale_reason(stale)
    assert reason is not None and "sources changed after it was built" in reason and stale.SOURCES.split(":")[0] in reason
    # require refuses it: the copy stands where the import finds the module
    monkeypatch.setitem(sys.modules, name, stale)
    with pytest.raises(native.NativeStale) as e:
        native.require(name, "this test")
    assert name in str(e.value) and "stale" in str(e.value) and "pip install -e ." in str(e.value)
    assert "bash scripts/setup.sh" in str(e.value)


def test_a_header_change_makes_every_module_that_includes_it_stale(tmp_path):
    copy = _copy("services.rt_controller._tick", tmp_path, None)
    header = tmp_path / "curvvae" / "native.h"
    header.write_bytes(header.read_bytes() + b"\n")
    assert "curvvae/native.h" in native.stale_reason(copy)


def test_a_module_built_without_a_digest_is_stale_and_one_without_its_sources_is_taken_as_built(tmp_path):
    class Module:  # what an extension module built outside setup.py exposes: no digest
        __name__ = "services.planner._native"
        __file__ = str(tmp_path / "services" / "planner" / "_native.so")

    assert "without the digest" in native.stale_reason(Module())
    copy = _copy("services.planner._native", tmp_path / "installed", b"#")
    for rel in copy.SOURCES.split(":"):
        (tmp_path / "installed" / rel).unlink()  # an install that did not copy the C files: nothing to compare
    assert native.stale_reason(copy) is None


def test_the_digest_covers_the_paths_the_order_and_every_byte(tmp_path):
    (tmp_path / "a.c").write_bytes(b"ab")
    (tmp_path / "b.h").write_bytes(b"c")
    base = native.source_digest(tmp_path, ["a.c", "b.h"])
    assert native.source_digest(tmp_path, ["b.h", "a.c"]) != base
    (tmp_path / "a.c").write_bytes(b"a")
    (tmp_path / "b.h").write_bytes(b"bc")  # the same bytes in all, moved from one file to the other
    assert native.source_digest(tmp_path, ["a.c", "b.h"]) != base
