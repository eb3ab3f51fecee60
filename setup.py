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

import platform

from setuptools import Extension, setup

# warnings that are bugs in this code base: a prototype, a pointer or an integer that does not fit
_STRICT = ["-std=c11", "-Wall", "-Werror=implicit-function-declaration", "-Werror=incompatible-pointer-types",
           "-Werror=int-conversion", "-Werror=return-type"]


def _module(name: str, source: str, flags: list[str], libraries: tuple[str, ...] = (),
            depends: tuple[str, ...] = ()) -> Extension:
    return Extension(name, [source], extra_compile_args=_STRICT + flags, libraries=list(libraries),
                     depends=list(depends))


# The training and decoding kernels (curvvae/models/fused.py): GCC vector extensions, 8 floats wide. Built
# once for the architecture's baseline and, on x86-64, again through two one-line wrappers for x86-64-v3
# (AVX2 + FMA) and x86-64-v4 (AVX-512); fused.py imports the best one the CPU runs. -ffp-contract=fast:
# -std=c11 alone turns multiply-add contraction off. -fno-wrapv undoes Python's -fwrapv (meant for CPython's
# own code); for v4, -mprefer-vector-width=256 keeps the auto-vectorised loops (the Adam update) off 512-bit
# registers, which downclock Skylake-AVX512 cores (the kernels' own vectors are 256-bit and get AVX-512's
# 32 registers either way): together they took the single-threaded paper step from 7.3-8.2 ms to 6.6-6.8 ms
# (medians, same runs). -fassociative-math bought nothing measurable, so results keep the source's order.
_FUSED = ["-O3", "-ffp-contract=fast", "-fno-math-errno", "-fno-trapping-math", "-fno-wrapv", "-Wno-psabi",
          "-pthread"]
_FUSED_C = "curvvae/models/_fused_vae.c"
_FUSED_LEVELS = {"_fused_vae_v3": ["-march=x86-64-v3"],
                 "_fused_vae_v4": ["-march=x86-64-v4", "-mprefer-vector-width=256"]}


ext_modules = [
    # idle-priority spinners (services/runtime/realtime.py: KeepAwake)
    _module("services.runtime._awake", "services/runtime/_awake.c", ["-O2", "-pthread"], ("pthread",)),
    # the realtime controller's tick (services/rt_controller/kernel.py): no FMA contraction, so it matches its
    # numpy oracle (tests/services/rt_controller/oracle.py) to the last bit
    _module("services.rt_controller._tick", "services/rt_controller/_tick.c",
            ["-O2", "-ffp-contract=off", "-fno-math-errno"], ("m",)),
    # the planner's inverse kinematics (services/planner/ik.py: held to its numpy statement with Pinocchio's
    # kinematics, tests/services/planner/ik_oracle.py, to rounding) and the time law's sweeps (timing.py: no FMA
    # contraction, so they compute what their Python statement computes to the last bit)
    _module("services.planner._native", "services/planner/_native.c", ["-O2", "-ffp-contract=off", "-fno-math-errno"],
            ("m",)),
    # the training and decoding kernels, baseline build (fused.py)
    _module("curvvae.models._fused_vae", _FUSED_C, _FUSED, ("m", "pthread")),
]
if platform.machine().lower() in ("x86_64", "amd64"):
    ext_modules += [_module(f"curvvae.models.{name}", f"curvvae/models/{name}.c", _FUSED + level, ("m", "pthread"),
                            depends=(_FUSED_C,)) for name, level in _FUSED_LEVELS.items()]

setup(ext_modules=ext_modules)
