/*
 * pipeline._core: the one file of pipeline/core that knows about Python.
 *
 * Everything else in this folder is plain C99 with no allocation and no
 * global state, so it can be lifted onto a flight computer as it is.  This
 * file only converts NumPy arrays (already made C-contiguous float64 by the
 * Python side) into pointers and loops over the batch.
 *
 * Sections: each solver family owns one section below and one block of the
 * method table; keep additions inside your section.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#define NPY_NO_DEPRECATED_API NPY_1_7_API_VERSION
#include <numpy/arrayobject.h>

/* ===== section: P3P ===== */

/* ===== end section: P3P ===== */

/* ===== section: OLAE and pose ===== */

/* ===== end section: OLAE and pose ===== */

static PyMethodDef core_methods[] = {
    /* ----- methods: P3P ----- */
    /* ----- methods: OLAE and pose ----- */
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef core_module = {
    PyModuleDef_HEAD_INIT, "_core",
    "Compiled orthopose solver core (P3P, OLAE, pose stage).", -1, core_methods,
    NULL, NULL, NULL, NULL
};

PyMODINIT_FUNC PyInit__core(void)
{
    import_array();
    return PyModule_Create(&core_module);
}
