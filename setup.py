"""The native parts, compiled when the project is installed (`pip install .` / scripts/setup.sh).

Each is a CPython extension module written against the C API: its functions are called as C from
C, so the compiler checks every prototype, and a call keeps the GIL (what the realtime loop wants:
releasing it around a few-microsecond call would let any other thread take the loop's place).
Nothing is compiled at run time; a module that failed to build fails the install, and a service
whose module is missing refuses to start, naming it (`curvvae.native.require`).

No -march=native: what is installed computes the same on every machine of its architecture,
except where a module picks an instruction-set variant at run time (the training kernels,
curvvae/models/fused.py), which changes rounding only.
"""

from setuptools import Extension, setup

# warnings that are bugs in this code base: a prototype, a pointer or an integer that does not fit
_STRICT = ["-std=c11", "-Wall", "-Werror=implicit-function-declaration", "-Werror=incompatible-pointer-types",
           "-Werror=int-conversion", "-Werror=return-type"]


def _module(name: str, source: str, flags: list[str], libraries: tuple[str, ...] = ()) -> Extension:
    return Extension(name, [source], extra_compile_args=_STRICT + flags, libraries=list(libraries))


ext_modules = [
    # idle-priority spinners (services/runtime/realtime.py: KeepAwake)
    _module("services.runtime._awake", "services/runtime/_awake.c", ["-O2", "-pthread"], ("pthread",)),
    # the realtime controller's tick (services/rt_controller/kernel.py): no FMA contraction, so it matches its
    # numpy oracle (tests/services/rt_controller/oracle.py) to the last bit
    _module("services.rt_controller._tick", "services/rt_controller/_tick.c",
            ["-O2", "-ffp-contract=off", "-fno-math-errno"], ("m",)),
]

setup(ext_modules=ext_modules)
