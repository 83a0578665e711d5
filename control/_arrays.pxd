# cython: language_level=3
"""New float64 and intp numpy arrays, and a float64 array's data, without numpy's per-call overhead: the helpers
that control/_hqp_kernels.pyx and control/_task_kernels.pyx share (each module calls cnp.import_array())."""

cimport numpy as cnp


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
