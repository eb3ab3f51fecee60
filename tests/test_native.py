"""curvvae.native: a C file built once, loaded once per process, or a reason why not."""

from __future__ import annotations

import ctypes

import pytest

from curvvae import native


@pytest.fixture
def source(tmp_path, monkeypatch):
    monkeypatch.setenv("CURVVAE_CACHE_DIR", str(tmp_path / "cache"))
    path = tmp_path / "_twice.c"
    path.write_text("int twice(int x) { return 2 * x; }\nint version(void) { return 3; }\n")
    return path


def test_a_library_is_built_declared_and_loaded_once(source):
    lib = native.Library(source, ["-O2"], {"twice": (ctypes.c_int, [ctypes.c_int])})
    first = lib.get()
    assert first is not None and lib.error is None and first.twice(21) == 42
    assert lib.get() is first
    assert len(list((source.parent / "cache").glob("twice-*.so"))) == 1


def test_a_failed_check_or_compile_makes_it_unavailable_with_the_reason(source, tmp_path):
    wrong = native.Library(source, ["-O2"], {"version": (ctypes.c_int, [])},
                           check=lambda lib: None if lib.version() == 4 else f"version {lib.version()} != 4")
    assert wrong.get() is None and wrong.error == "version 3 != 4"
    broken = tmp_path / "_broken.c"
    broken.write_text("int f( {\n")
    bad = native.Library(broken, ["-O2"], {})
    assert bad.get() is None and "compiling _broken.c failed" in bad.error
    with pytest.raises(native.NativeUnavailable, match="compiling _broken.c failed"):
        native.load(broken, ["-O2"])


def test_require_raises_the_reason(source):
    lib = native.Library(source, ["-O2"], {}, check=lambda lib: "does not fit")
    with pytest.raises(native.NativeUnavailable, match="does not fit"):
        lib.require()
