"""Build of the compiled modules, control._hqp_kernels and control._task_kernels (Cython); everything else is in
pyproject.toml. -ffp-contract=off: no fused multiply-adds, so the task rows' kernels round as numpy does."""

import numpy as np
from Cython.Build import cythonize
from setuptools import Extension, setup


def _extension(name: str) -> Extension:
    return Extension(f"control.{name}", [f"control/{name}.pyx"], include_dirs=[np.get_include()],
                     extra_compile_args=["-O3", "-ffp-contract=off"],
                     define_macros=[("NPY_NO_DEPRECATED_API", "NPY_1_7_API_VERSION")])


setup(ext_modules=cythonize([_extension("_hqp_kernels"), _extension("_task_kernels")],
                            compiler_directives={"language_level": "3"}))
