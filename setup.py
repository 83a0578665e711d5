"""Build of the compiled modules, control._hqp_kernels, control._task_kernels, control._gait_kernels and
planner._trajectory_kernels (Cython);
everything else is in pyproject.toml. -ffp-contract=off: no fused multiply-adds, so the task rows' and the gait's
kernels round as their references do; -fno-builtin-pow for the gait's, whose powers must call libm's pow as
Python's ** does (the compiler would turn pow(x, 2) into x * x)."""

import numpy as np
from Cython.Build import cythonize
from setuptools import Extension, setup


def _extension(name: str, *flags: str, package: str = "control") -> Extension:
    return Extension(f"{package}.{name}", [f"{package}/{name}.pyx"], include_dirs=[np.get_include()],
                     extra_compile_args=["-O3", "-ffp-contract=off", *flags],
                     define_macros=[("NPY_NO_DEPRECATED_API", "NPY_1_7_API_VERSION")])


setup(ext_modules=cythonize([_extension("_hqp_kernels"), _extension("_task_kernels"),
                             _extension("_gait_kernels", "-fno-builtin-pow"),
                             _extension("_trajectory_kernels", package="planner")],
                            compiler_directives={"language_level": "3"}))
