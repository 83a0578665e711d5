# cython: language_level=3
"""New float64 and intp numpy arrays, a float64 array's data, and any array as a C-contiguous float64 one, without
numpy's per-call overhead: the helpers that the compiled kernels (control/_hqp_kernels.pyx, _task_kernels.pyx,
_gait_kernels.pyx, planner/_trajectory_kernels.pyx) share (each module calls cnp.import_array())."""

cimport numpy as cnp

import numpy as np


cdef inline object _empty1(Py_ssize_t n):
    cdef cnp.npy_intp d = n
    return cnp.PyArray_EMPTY(1, &d, cnp.NPY_DOUBLE, 0)


cdef inline object _zeros1(Py_ssize_t n):
    cdef cnp.npy_intp d = n
    return cnp.PyArray_ZEROS(1, &d, cnp.NPY_DOUBLE, 0)


cdef inline object _empty2(Py_ssize_t m, Py_ssize_t n, int fortran):
    cdef cnp.npy_intp d[2]
    d[0] = m
    d[1] = n
    return cnp.PyArray_EMPTY(2, d, cnp.NPY_DOUBLE, fortran)


cdef inline object _zeros2(Py_ssize_t m, Py_ssize_t n, int fortran):
    cdef cnp.npy_intp d[2]
    d[0] = m
    d[1] = n
    return cnp.PyArray_ZEROS(2, d, cnp.NPY_DOUBLE, fortran)


cdef inline object _iempty(Py_ssize_t n):
    cdef cnp.npy_intp d = n
    return cnp.PyArray_EMPTY(1, &d, cnp.NPY_INTP, 0)


cdef inline double* _d(object a):
    return <double*>cnp.PyArray_DATA(<cnp.ndarray>a)


cdef inline object _contiguous(object a, Py_ssize_t n):
    """``a`` as a C-contiguous float64 numpy array of n entries: itself when it is one (the callers' own arrays,
    Pinocchio's), else a contiguous copy; ValueError for another number of entries."""
    cdef cnp.ndarray x
    if type(a) is np.ndarray:
        x = <cnp.ndarray>a
        if cnp.PyArray_TYPE(x) == cnp.NPY_DOUBLE and cnp.PyArray_IS_C_CONTIGUOUS(x) and cnp.PyArray_SIZE(x) == n:
            return x
    x = np.ascontiguousarray(a, dtype=np.float64)
    if cnp.PyArray_SIZE(x) != n:
        raise ValueError(f"expected an array of {n} entries, got shape {np.shape(a)}")
    return x
