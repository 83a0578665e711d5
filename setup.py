"""Build of the one compiled module, control._hqp_kernels (Cython); everything else is in pyproject.toml."""

import numpy as np
from Cython.Build import cythonize
from setuptools import Extension, setup

setup(ext_modules=cythonize([Extension("control._hqp_kernels", ["control/_hqp_kernels.pyx"],
                                       include_dirs=[np.get_include()], extra_compile_args=["-O3"],
                                       define_macros=[("NPY_NO_DEPRECATED_API", "NPY_1_7_API_VERSION")])],
                            compiler_directives={"language_level": "3"}))
