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
/*
 * P3P (pipeline/p3p.py): p3p_batch(variant, bearings (Mf, 9), geometry (Mg, k))
 * with Mf, Mg in {1, N}; geometry is the points (k = 9) for kneip and
 * kneip_normalized, (a, b) (k = 2) for kneip_orthogonal, a (k = 1) for
 * kneip_square.  Returns R (N,4,3,3), t (N,4,3) (unused slots NaN) and
 * n (N,) intp.  The loop runs here, without the GIL.
 */
#include "p3p.h"
#include "p3p_lanes.h"

/* One problem of p3p_batch by the one-problem solver of `kind` (0..3, as in core_p3p_batch). */
static int op_p3p_one(int kind, const double *fm, const double *gm, const op_orthogonal_geometry *geo,
                      double *Rm, double *tm)
{
    switch (kind) {
    case 0: return op_p3p_kneip(fm, gm, Rm, tm);
    case 1: return op_p3p_kneip_normalized(fm, gm, Rm, tm);
    case 2: return op_p3p_kneip_orthogonal(fm, geo, Rm, tm);
    default: return op_p3p_kneip_square(fm, gm[0], Rm, tm);
    }
}

PyDoc_STRVAR(core_p3p_batch_doc,
"p3p_batch(variant, bearings, geometry) -> (R, t, n)\n\n"
"variant: 'kneip', 'kneip_normalized', 'kneip_orthogonal' or 'kneip_square'.\n"
"bearings (Mf, 9), geometry (Mg, k) float64 with Mf, Mg in {1, N}; k = 9 (points),\n"
"2 (a, b) or 1 (a).  R (N,4,3,3), t (N,4,3) NaN beyond n (N,).\n"
"Groups of 4 problems run side by side in lanes (p3p_lanes.h), the rest one at a time;\n"
"the results are bit for bit those of the one-problem solvers either way.");

static PyObject *core_p3p_batch(PyObject *self, PyObject *args)
{
    const char *variant;
    PyObject *fo, *go;
    PyArrayObject *fa = NULL, *ga = NULL, *Ra = NULL, *ta = NULL, *na = NULL;
    int kind, k;
    npy_intp Mf, Mg, N, m, dims[4];
    (void)self;
    if (!PyArg_ParseTuple(args, "sOO", &variant, &fo, &go)) return NULL;
    if (strcmp(variant, "kneip") == 0) { kind = 0; k = 9; }
    else if (strcmp(variant, "kneip_normalized") == 0) { kind = 1; k = 9; }
    else if (strcmp(variant, "kneip_orthogonal") == 0) { kind = 2; k = 2; }
    else if (strcmp(variant, "kneip_square") == 0) { kind = 3; k = 1; }
    else {
        PyErr_Format(PyExc_ValueError, "unknown P3P variant '%s'", variant);
        return NULL;
    }
    fa = (PyArrayObject *)PyArray_FROMANY(fo, NPY_DOUBLE, 2, 2, NPY_ARRAY_IN_ARRAY);
    if (!fa) goto fail;
    ga = (PyArrayObject *)PyArray_FROMANY(go, NPY_DOUBLE, 2, 2, NPY_ARRAY_IN_ARRAY);
    if (!ga) goto fail;
    if (PyArray_DIM(fa, 1) != 9 || PyArray_DIM(ga, 1) != k) {
        PyErr_Format(PyExc_ValueError, "p3p_batch: bearings must be (M, 9) and geometry (M, %d)", k);
        goto fail;
    }
    Mf = PyArray_DIM(fa, 0);
    Mg = PyArray_DIM(ga, 0);
    N = Mf > Mg ? Mf : Mg;
    if ((Mf != 1 && Mf != N) || (Mg != 1 && Mg != N) || Mf == 0 || Mg == 0) {
        if (Mf == 0 || Mg == 0) N = 0;
        else {
            PyErr_SetString(PyExc_ValueError, "p3p_batch: batch sizes must be 1 or equal");
            goto fail;
        }
    }
    dims[0] = N; dims[1] = OP_P3P_MAX_SOLUTIONS; dims[2] = 3; dims[3] = 3;
    Ra = (PyArrayObject *)PyArray_SimpleNew(4, dims, NPY_DOUBLE);
    ta = (PyArrayObject *)PyArray_SimpleNew(3, dims, NPY_DOUBLE);
    na = (PyArrayObject *)PyArray_SimpleNew(1, dims, NPY_INTP);
    if (!Ra || !ta || !na) goto fail;
    {
        const double *f = (const double *)PyArray_DATA(fa), *g = (const double *)PyArray_DATA(ga);
        double *R = (double *)PyArray_DATA(Ra), *t = (double *)PyArray_DATA(ta);
        npy_intp *n = (npy_intp *)PyArray_DATA(na);
        const npy_intp sf = (Mf == 1) ? 0 : 9, sg = (Mg == 1) ? 0 : k;
        op_orthogonal_geometry geo;
        Py_BEGIN_ALLOW_THREADS
        if (kind == 2 && Mg == 1) op_orthogonal_geometry_init(&geo, g[0], g[1]);
        if (kind == 3 && Mg == 1) op_orthogonal_geometry_init(&geo, g[0], g[0]);
        /* groups of OP_LANES problems side by side (op_p3p_general_lanes / op_p3p_canonical_lanes);
         * a lane they flag scalar, and the last N % OP_LANES problems, by the one-problem solver */
        for (m = 0; m + OP_LANES <= N; m += OP_LANES) {
            double fl[9][OP_LANES], Pl[9][OP_LANES], RL[4][9][OP_LANES], tL[4][3][OP_LANES], vL[4][OP_LANES];
            op_orthogonal_geometry gl[OP_LANES];
            const op_orthogonal_geometry *gp[OP_LANES];
            int sq[OP_LANES], nl[OP_LANES], scl[OP_LANES], l, c, s;
            for (l = 0; l < OP_LANES; l++) {
                const double *fm = f + sf * (m + l), *gm = g + sg * (m + l);
                for (c = 0; c < 9; c++) fl[c][l] = fm[c];
                if (kind <= 1) {
                    for (c = 0; c < 9; c++) Pl[c][l] = gm[c];
                } else {
                    /* square: op_p3p_canonical_lanes's geometry (a, a) (p3p_lanes.h) */
                    if (Mg != 1) op_orthogonal_geometry_init(&gl[l], gm[0], kind == 3 ? gm[0] : gm[1]);
                    gp[l] = (Mg != 1) ? &gl[l] : &geo;
                    sq[l] = kind == 3;
                }
            }
            if (kind <= 1)
                op_p3p_general_lanes((const double(*)[OP_LANES])fl, (const double(*)[OP_LANES])Pl, kind, RL, tL, vL,
                                     nl, scl);
            else
                op_p3p_canonical_lanes((const double(*)[OP_LANES])fl, gp, sq, RL, tL, vL, nl, scl);
            for (l = 0; l < OP_LANES; l++) {
                const npy_intp ml = m + l;
                double *Rm = R + 36 * ml, *tm = t + 12 * ml;
                int j = 0;
                if (scl[l]) {
                    j = op_p3p_one(kind, f + sf * ml, g + sg * ml, kind == 2 ? gp[l] : NULL, Rm, tm);
                } else {
                    for (s = 0; s < 4; s++) {
                        if (vL[s][l] != 1.0) continue;
                        for (c = 0; c < 9; c++) Rm[9 * j + c] = RL[s][c][l];
                        for (c = 0; c < 3; c++) tm[3 * j + c] = tL[s][c][l];
                        j++;
                    }
                }
                n[ml] = j;
                for (c = 9 * j; c < 36; c++) Rm[c] = NAN;
                for (c = 3 * j; c < 12; c++) tm[c] = NAN;
            }
        }
        for (; m < N; m++) {
            const double *fm = f + sf * m, *gm = g + sg * m;
            double *Rm = R + 36 * m, *tm = t + 12 * m;
            int c, s;
            if (kind == 2 && Mg != 1) op_orthogonal_geometry_init(&geo, gm[0], gm[1]);
            s = op_p3p_one(kind, fm, gm, &geo, Rm, tm);
            n[m] = s;
            for (c = 9 * s; c < 36; c++) Rm[c] = NAN;
            for (c = 3 * s; c < 12; c++) tm[c] = NAN;
        }
        Py_END_ALLOW_THREADS
    }
    Py_DECREF(fa);
    Py_DECREF(ga);
    return Py_BuildValue("NNN", Ra, ta, na);
fail:
    Py_XDECREF(fa);
    Py_XDECREF(ga);
    Py_XDECREF(Ra);
    Py_XDECREF(ta);
    Py_XDECREF(na);
    return NULL;
}
/*
 * p3p_canonical_lanes(f (M,3,3), a (M,), b (M,), square (M,)): op_p3p_canonical_lanes
 * (p3p_lanes.h) over the batch in groups of OP_LANES (the last group padded with copies of the
 * last problem).  Lane geometry: op_orthogonal_geometry_init(a, b), or (a, a) where square.
 * Returns R (M,4,3,3), t (M,4,3) (NaN in invalid slots), valid (M,4) bool, n (M,) intp,
 * scalar (M,) bool, all straight from the lane routine (no scalar fall-back: a test binding).
 */
#include "p3p_lanes.h"

/* the test bindings' outputs: R (M,4,3,3), t (M,4,3), valid (M,4), n (M,), scalar (M,) */
typedef struct {
    PyArrayObject *R, *t, *valid, *n, *scalar;
} lanes_out;

/* 1 with all five allocated, else 0 with none held (and a Python error set) */
static int lanes_out_new(lanes_out *o, npy_intp M)
{
    npy_intp dims[4] = {M, 4, 3, 3};
    o->R = (PyArrayObject *)PyArray_SimpleNew(4, dims, NPY_DOUBLE);
    o->t = (PyArrayObject *)PyArray_SimpleNew(3, dims, NPY_DOUBLE);
    o->valid = (PyArrayObject *)PyArray_SimpleNew(2, dims, NPY_BOOL);
    o->n = (PyArrayObject *)PyArray_SimpleNew(1, dims, NPY_INTP);
    o->scalar = (PyArrayObject *)PyArray_SimpleNew(1, dims, NPY_BOOL);
    if (o->R && o->t && o->valid && o->n && o->scalar) return 1;
    Py_XDECREF(o->R);
    Py_XDECREF(o->t);
    Py_XDECREF(o->valid);
    Py_XDECREF(o->n);
    Py_XDECREF(o->scalar);
    o->R = o->t = o->valid = o->n = o->scalar = NULL;
    return 0;
}

/* lanes m0 .. m0 + OP_LANES - 1 (those < M) of a lanes P3P call into o, NaN in the slots that hold no
 * candidate */
static void lanes_unpack(npy_intp m0, npy_intp M, double R[4][9][OP_LANES], double t[4][3][OP_LANES],
                         double valid[4][OP_LANES], const int n[OP_LANES], const int scalar[OP_LANES],
                         const lanes_out *o)
{
    double *Ro = (double *)PyArray_DATA(o->R), *to = (double *)PyArray_DATA(o->t);
    npy_bool *vo = (npy_bool *)PyArray_DATA(o->valid), *so = (npy_bool *)PyArray_DATA(o->scalar);
    npy_intp *no = (npy_intp *)PyArray_DATA(o->n);
    int l, s, k;
    for (l = 0; l < OP_LANES && m0 + l < M; l++) {
        const npy_intp m = m0 + l;
        no[m] = n[l];
        so[m] = scalar[l] != 0;
        for (s = 0; s < 4; s++) {
            const int ok = valid[s][l] == 1.0;
            vo[4 * m + s] = (npy_bool)ok;
            for (k = 0; k < 9; k++) Ro[36 * m + 9 * s + k] = ok ? R[s][k][l] : NAN;
            for (k = 0; k < 3; k++) to[12 * m + 3 * s + k] = ok ? t[s][k][l] : NAN;
        }
    }
}

PyDoc_STRVAR(core_p3p_canonical_lanes_doc,
"p3p_canonical_lanes(f, a, b, square) -> (R, t, valid, n, scalar)\n\n"
"f (M,3,3), a, b (M,) float64, square (M,) bool: the tailored P3P in lanes of 4.\n"
"R (M,4,3,3), t (M,4,3) NaN where not valid (M,4); n (M,) accepted count;\n"
"scalar (M,): lanes left to the one-problem solver (their other outputs unspecified).");

static PyObject *core_p3p_canonical_lanes(PyObject *self, PyObject *args)
{
    PyObject *fo, *ao, *bo, *so;
    PyArrayObject *fa = NULL, *aa = NULL, *ba = NULL, *sa = NULL;
    lanes_out o = {NULL, NULL, NULL, NULL, NULL};
    npy_intp M;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOO", &fo, &ao, &bo, &so)) return NULL;
    fa = (PyArrayObject *)PyArray_FROMANY(fo, NPY_DOUBLE, 3, 3, NPY_ARRAY_IN_ARRAY);
    aa = fa ? (PyArrayObject *)PyArray_FROMANY(ao, NPY_DOUBLE, 1, 1, NPY_ARRAY_IN_ARRAY) : NULL;
    ba = aa ? (PyArrayObject *)PyArray_FROMANY(bo, NPY_DOUBLE, 1, 1, NPY_ARRAY_IN_ARRAY) : NULL;
    sa = ba ? (PyArrayObject *)PyArray_FROMANY(so, NPY_INT, 1, 1, NPY_ARRAY_IN_ARRAY) : NULL;
    if (!sa) goto fail;
    M = PyArray_DIM(fa, 0);
    if (PyArray_DIM(fa, 1) != 3 || PyArray_DIM(fa, 2) != 3 || PyArray_DIM(aa, 0) != M ||
        PyArray_DIM(ba, 0) != M || PyArray_DIM(sa, 0) != M) {
        PyErr_SetString(PyExc_ValueError, "p3p_canonical_lanes: f must be (M, 3, 3) and a, b, square (M,)");
        goto fail;
    }
    if (!lanes_out_new(&o, M)) goto fail;
    {
        const double *f = (const double *)PyArray_DATA(fa), *A = (const double *)PyArray_DATA(aa),
                     *B = (const double *)PyArray_DATA(ba);
        const int *sq = (const int *)PyArray_DATA(sa);
        npy_intp m0;
        Py_BEGIN_ALLOW_THREADS
        for (m0 = 0; m0 < M; m0 += OP_LANES) {
            double fl[9][OP_LANES], R[4][9][OP_LANES], t[4][3][OP_LANES], valid[4][OP_LANES];
            op_orthogonal_geometry geo[OP_LANES];
            const op_orthogonal_geometry *gp[OP_LANES];
            int square[OP_LANES], n[OP_LANES], scalar[OP_LANES], l, k;
            for (l = 0; l < OP_LANES; l++) {
                const npy_intp m = (m0 + l < M) ? m0 + l : M - 1;
                for (k = 0; k < 9; k++) fl[k][l] = f[9 * m + k];
                square[l] = sq[m] != 0;
                op_orthogonal_geometry_init(&geo[l], A[m], square[l] ? A[m] : B[m]);
                gp[l] = &geo[l];
            }
            op_p3p_canonical_lanes((const double(*)[OP_LANES])fl, gp, square, R, t, valid, n, scalar);
            lanes_unpack(m0, M, R, t, valid, n, scalar, &o);
        }
        Py_END_ALLOW_THREADS
    }
    Py_DECREF(fa);
    Py_DECREF(aa);
    Py_DECREF(ba);
    Py_DECREF(sa);
    return Py_BuildValue("NNNNN", o.R, o.t, o.valid, o.n, o.scalar);
fail:
    Py_XDECREF(fa);
    Py_XDECREF(aa);
    Py_XDECREF(ba);
    Py_XDECREF(sa);
    return NULL;
}
/*
 * p3p_general_lanes(f (M,3,3), P (M,3,3), normalized): op_p3p_general_lanes over the batch in groups
 * of OP_LANES (the last group padded with copies of the last problem); outputs as
 * p3p_canonical_lanes (a test binding: no scalar fall-back).
 */
PyDoc_STRVAR(core_p3p_general_lanes_doc,
"p3p_general_lanes(f, P, normalized) -> (R, t, valid, n, scalar)\n\n"
"f, P (M,3,3) float64: kneip (normalized false) or kneip_normalized in lanes of 4.\n"
"R (M,4,3,3), t (M,4,3) NaN where not valid (M,4); n (M,) accepted count;\n"
"scalar (M,): lanes left to the one-problem solver (their other outputs unspecified).");

static PyObject *core_p3p_general_lanes(PyObject *self, PyObject *args)
{
    PyObject *fo, *Po;
    int normalized;
    PyArrayObject *fa = NULL, *Pa = NULL;
    lanes_out o = {NULL, NULL, NULL, NULL, NULL};
    npy_intp M;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOp", &fo, &Po, &normalized)) return NULL;
    fa = (PyArrayObject *)PyArray_FROMANY(fo, NPY_DOUBLE, 3, 3, NPY_ARRAY_IN_ARRAY);
    Pa = fa ? (PyArrayObject *)PyArray_FROMANY(Po, NPY_DOUBLE, 3, 3, NPY_ARRAY_IN_ARRAY) : NULL;
    if (!Pa) goto fail;
    M = PyArray_DIM(fa, 0);
    if (PyArray_DIM(fa, 1) != 3 || PyArray_DIM(fa, 2) != 3 || PyArray_DIM(Pa, 0) != M || PyArray_DIM(Pa, 1) != 3 ||
        PyArray_DIM(Pa, 2) != 3) {
        PyErr_SetString(PyExc_ValueError, "p3p_general_lanes: f and P must be (M, 3, 3)");
        goto fail;
    }
    if (!lanes_out_new(&o, M)) goto fail;
    {
        const double *f = (const double *)PyArray_DATA(fa), *P = (const double *)PyArray_DATA(Pa);
        npy_intp m0;
        Py_BEGIN_ALLOW_THREADS
        for (m0 = 0; m0 < M; m0 += OP_LANES) {
            double fl[9][OP_LANES], Pl[9][OP_LANES], R[4][9][OP_LANES], t[4][3][OP_LANES], valid[4][OP_LANES];
            int n[OP_LANES], scalar[OP_LANES], l, k;
            for (l = 0; l < OP_LANES; l++) {
                const npy_intp m = (m0 + l < M) ? m0 + l : M - 1;
                for (k = 0; k < 9; k++) {
                    fl[k][l] = f[9 * m + k];
                    Pl[k][l] = P[9 * m + k];
                }
            }
            op_p3p_general_lanes((const double(*)[OP_LANES])fl, (const double(*)[OP_LANES])Pl, normalized, R, t, valid,
                                 n, scalar);
            lanes_unpack(m0, M, R, t, valid, n, scalar, &o);
        }
        Py_END_ALLOW_THREADS
    }
    Py_DECREF(fa);
    Py_DECREF(Pa);
    return Py_BuildValue("NNNNN", o.R, o.t, o.valid, o.n, o.scalar);
fail:
    Py_XDECREF(fa);
    Py_XDECREF(Pa);
    return NULL;
}
/* ===== end section: P3P ===== */

/* ===== section: OLAE and pose ===== */
/*
 * OLAE (pipeline/olae.py) and the pose stage (pipeline/solve.py).  Arrays
 * arrive C-contiguous float64 from the Python side; the batch is the product
 * of the leading dimensions and the loops run here, without the GIL.
 * Precomputed per-target structs travel as bytes objects (the struct's raw
 * memory, made here and only read here).
 */
#include "olae.h"

/* float64 C-contiguous array with ndim >= min_nd whose trailing dims match tail (-1: any) */
static PyArrayObject *op_olae_array(PyObject *obj, int min_nd, int ntail, const npy_intp *tail,
                                    const char *what)
{
    PyArrayObject *arr = (PyArrayObject *)PyArray_FROMANY(obj, NPY_DOUBLE, 0, 0, NPY_ARRAY_IN_ARRAY);
    int d, nd;
    if (!arr) return NULL;
    nd = PyArray_NDIM(arr);
    if (nd < min_nd) {
        PyErr_Format(PyExc_ValueError, "%s: expected at least %d dimensions, got %d", what, min_nd, nd);
        Py_DECREF(arr);
        return NULL;
    }
    for (d = 0; d < ntail; d++) {
        if (tail[d] >= 0 && PyArray_DIM(arr, nd - ntail + d) != tail[d]) {
            PyErr_Format(PyExc_ValueError, "%s: wrong size of dimension %d", what, nd - ntail + d);
            Py_DECREF(arr);
            return NULL;
        }
    }
    return arr;
}

/* The optional prior rotation of the OLAE entry points: None, or (M, 3, 3) matching the batch. */
static int olae_prior_arg(PyObject *po, npy_intp M, PyArrayObject **out)
{
    static const npy_intp tail33[2] = {3, 3};
    *out = NULL;
    if (po == Py_None) return 1;
    *out = op_olae_array(po, 3, 2, tail33, "prior");
    if (!*out) return 0;
    if (PyArray_NDIM(*out) != 3 || PyArray_DIM(*out, 0) != M) {
        PyErr_SetString(PyExc_ValueError, "prior must be (M, 3, 3)");
        return 0;
    }
    return 1;
}

PyDoc_STRVAR(core_olae_doc,
"olae(body (M,N,3), cam (M,N,3), weights (M,N) or None, prior (M,3,3) or None) -> (R (M,3,3), t (M,3))\n\n"
"General OLAE per problem; failed problems are NaN.");

static PyObject *core_olae(PyObject *self, PyObject *args)
{
    PyObject *bo, *co, *wo, *po;
    PyArrayObject *ba = NULL, *ca = NULL, *wa = NULL, *pa = NULL, *Ra = NULL, *ta = NULL;
    npy_intp tailn3[2] = {-1, 3}, dims[3];
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOO", &bo, &co, &wo, &po)) return NULL;
    ba = op_olae_array(bo, 3, 2, tailn3, "body");
    ca = ba ? op_olae_array(co, 3, 2, tailn3, "cam") : NULL;
    if (!ca) goto fail;
    if (PyArray_NDIM(ba) != 3 || PyArray_NDIM(ca) != 3 || PyArray_DIM(ba, 0) != PyArray_DIM(ca, 0) ||
        PyArray_DIM(ba, 1) != PyArray_DIM(ca, 1)) {
        PyErr_SetString(PyExc_ValueError, "body and cam must both be (M, N, 3)");
        goto fail;
    }
    if (wo != Py_None) {
        wa = (PyArrayObject *)PyArray_FROMANY(wo, NPY_DOUBLE, 2, 2, NPY_ARRAY_IN_ARRAY);
        if (!wa) goto fail;
        if (PyArray_DIM(wa, 0) != PyArray_DIM(ba, 0) || PyArray_DIM(wa, 1) != PyArray_DIM(ba, 1)) {
            PyErr_SetString(PyExc_ValueError, "weights must be (M, N)");
            goto fail;
        }
    }
    if (!olae_prior_arg(po, PyArray_DIM(ba, 0), &pa)) goto fail;
    dims[0] = PyArray_DIM(ba, 0);
    dims[1] = 3;
    dims[2] = 3;
    Ra = (PyArrayObject *)PyArray_SimpleNew(3, dims, NPY_DOUBLE);
    ta = Ra ? (PyArrayObject *)PyArray_SimpleNew(2, dims, NPY_DOUBLE) : NULL;
    if (!ta) goto fail;
    {
        const npy_intp M = dims[0];
        const int N = (int)PyArray_DIM(ba, 1);
        const double *b = (const double *)PyArray_DATA(ba), *c = (const double *)PyArray_DATA(ca);
        const double *w = wa ? (const double *)PyArray_DATA(wa) : NULL;
        const double *p = pa ? (const double *)PyArray_DATA(pa) : NULL;
        double *R = (double *)PyArray_DATA(Ra), *t = (double *)PyArray_DATA(ta);
        npy_intp m;
        Py_BEGIN_ALLOW_THREADS
        for (m = 0; m < M; m++) {
            const npy_intp o = (npy_intp)3 * N * m;
            if (p)
                op_olae_prior(b + o, c + o, w ? w + N * m : NULL, N, p + 9 * m, R + 9 * m, t + 3 * m);
            else
                op_olae(b + o, c + o, w ? w + N * m : NULL, N, R + 9 * m, t + 3 * m);
        }
        Py_END_ALLOW_THREADS
    }
    Py_DECREF(ba);
    Py_DECREF(ca);
    Py_XDECREF(wa);
    Py_XDECREF(pa);
    return Py_BuildValue("NN", (PyObject *)Ra, (PyObject *)ta);
fail:
    Py_XDECREF(ba);
    Py_XDECREF(ca);
    Py_XDECREF(wa);
    Py_XDECREF(pa);
    Py_XDECREF(Ra);
    Py_XDECREF(ta);
    return NULL;
}

PyDoc_STRVAR(core_olae_target_init_doc,
"olae_target_init(body (N,3), weights (N,)) -> bytes: the precomputed op_olae_target.");

static PyObject *core_olae_target_init(PyObject *self, PyObject *args)
{
    PyObject *bo, *wo, *out = NULL;
    PyArrayObject *ba = NULL, *wa = NULL;
    npy_intp tailn3[2] = {-1, 3};
    op_olae_target tg;
    (void)self;
    if (!PyArg_ParseTuple(args, "OO", &bo, &wo)) return NULL;
    ba = op_olae_array(bo, 2, 2, tailn3, "body");
    wa = ba ? (PyArrayObject *)PyArray_FROMANY(wo, NPY_DOUBLE, 1, 1, NPY_ARRAY_IN_ARRAY) : NULL;
    if (!wa) goto done;
    if (PyArray_NDIM(ba) != 2 || PyArray_DIM(wa, 0) != PyArray_DIM(ba, 0)) {
        PyErr_SetString(PyExc_ValueError, "body (N, 3) and weights (N,)");
        goto done;
    }
    if (!op_olae_target_init(&tg, (const double *)PyArray_DATA(ba), (const double *)PyArray_DATA(wa),
                             (int)PyArray_DIM(ba, 0))) {
        PyErr_Format(PyExc_ValueError, "OLAE target: need 3..%d finite, non-collinear points",
                     OP_OLAE_MAX_POINTS);
        goto done;
    }
    out = PyBytes_FromStringAndSize((const char *)&tg, (Py_ssize_t)sizeof tg);
done:
    Py_XDECREF(ba);
    Py_XDECREF(wa);
    return out;
}

PyDoc_STRVAR(core_olae_tailored_doc,
"olae_tailored(target bytes, cam (M,N,3), prior (M,3,3) or None) -> (R (M,3,3), t (M,3))");

static PyObject *core_olae_tailored(PyObject *self, PyObject *args)
{
    PyObject *co, *po;
    Py_buffer tb;
    PyArrayObject *ca = NULL, *pa = NULL, *Ra = NULL, *ta = NULL;
    npy_intp tailn3[2] = {-1, 3}, dims[3];
    op_olae_target tg;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*OO", &tb, &co, &po)) return NULL;
    if (tb.len != (Py_ssize_t)sizeof tg) {
        PyBuffer_Release(&tb);
        PyErr_SetString(PyExc_ValueError, "not an OLAE target blob");
        return NULL;
    }
    memcpy(&tg, tb.buf, sizeof tg);
    PyBuffer_Release(&tb);
    ca = op_olae_array(co, 3, 2, tailn3, "cam");
    if (!ca) goto fail;
    if (PyArray_NDIM(ca) != 3 || PyArray_DIM(ca, 1) != tg.n) {
        PyErr_SetString(PyExc_ValueError, "cam must be (M, N, 3) with the target's N");
        goto fail;
    }
    if (!olae_prior_arg(po, PyArray_DIM(ca, 0), &pa)) goto fail;
    dims[0] = PyArray_DIM(ca, 0);
    dims[1] = 3;
    dims[2] = 3;
    Ra = (PyArrayObject *)PyArray_SimpleNew(3, dims, NPY_DOUBLE);
    ta = Ra ? (PyArrayObject *)PyArray_SimpleNew(2, dims, NPY_DOUBLE) : NULL;
    if (!ta) goto fail;
    {
        const npy_intp M = dims[0];
        const double *c = (const double *)PyArray_DATA(ca);
        const double *p = pa ? (const double *)PyArray_DATA(pa) : NULL;
        double *R = (double *)PyArray_DATA(Ra), *t = (double *)PyArray_DATA(ta);
        npy_intp m;
        Py_BEGIN_ALLOW_THREADS
        for (m = 0; m < M; m++)
            op_olae_tailored_prior(&tg, c + (npy_intp)3 * tg.n * m, p ? p + 9 * m : NULL, R + 9 * m, t + 3 * m);
        Py_END_ALLOW_THREADS
    }
    Py_DECREF(ca);
    Py_XDECREF(pa);
    return Py_BuildValue("NN", (PyObject *)Ra, (PyObject *)ta);
fail:
    Py_XDECREF(ca);
    Py_XDECREF(pa);
    Py_XDECREF(Ra);
    Py_XDECREF(ta);
    return NULL;
}


/* ----- pose stage (pipeline/solve.py) ----- */
#include "pose.h"
#include "pose_lanes.h"

PyDoc_STRVAR(core_lanes_build_doc,
"lanes_build() -> str\n\n"
"Which build of the lanes (pose_lanes.c, p3p_lanes.c) this CPU runs: 'x86-64-v3' (AVX2)\n"
"or 'baseline' (SSE2 on x86-64).");

static PyObject *core_lanes_build(PyObject *self, PyObject *args)
{
    (void)self;
    (void)args;
    return PyUnicode_FromString(op_lanes_build());
}

PyDoc_STRVAR(core_pose_target_init_doc,
"pose_target_init(P (N,3), ijk (T,3) intc, a (T,), b (T,), R_bc (T,3,3), t_bc (T,3)) -> float64 array\n\n"
"The op_pose_target struct, precomputed once per target, in an aligned float64 array.");

static PyObject *core_pose_target_init(PyObject *self, PyObject *args)
{
    PyObject *o[6];
    PyArrayObject *A[6] = {NULL, NULL, NULL, NULL, NULL, NULL}, *out = NULL;
    int k, types[6] = {NPY_DOUBLE, NPY_INT, NPY_DOUBLE, NPY_DOUBLE, NPY_DOUBLE, NPY_DOUBLE};
    int nd[6] = {2, 2, 1, 1, 3, 2};
    npy_intp T, dims[1];
    op_pose_target tg;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5])) return NULL;
    for (k = 0; k < 6; k++) {
        A[k] = (PyArrayObject *)PyArray_FROMANY(o[k], types[k], nd[k], nd[k], NPY_ARRAY_IN_ARRAY);
        if (!A[k]) goto done;
    }
    T = PyArray_DIM(A[1], 0);
    if (PyArray_DIM(A[0], 1) != 3 || PyArray_DIM(A[1], 1) != 3 || PyArray_DIM(A[2], 0) != T ||
        PyArray_DIM(A[3], 0) != T || PyArray_DIM(A[4], 0) != T || PyArray_DIM(A[4], 1) != 3 ||
        PyArray_DIM(A[4], 2) != 3 || PyArray_DIM(A[5], 0) != T || PyArray_DIM(A[5], 1) != 3) {
        PyErr_SetString(PyExc_ValueError, "pose_target_init: inconsistent shapes");
        goto done;
    }
    if (!op_pose_target_init(&tg, (const double *)PyArray_DATA(A[0]), (int)PyArray_DIM(A[0], 0),
                             (const int *)PyArray_DATA(A[1]), (const double *)PyArray_DATA(A[2]),
                             (const double *)PyArray_DATA(A[3]), (const double *)PyArray_DATA(A[4]),
                             (const double *)PyArray_DATA(A[5]), (int)T)) {
        PyErr_Format(PyExc_ValueError,
                     "pose target: need 4..%d finite emitters and at least one valid right-angle triple",
                     OP_POSE_MAX_POINTS);
        goto done;
    }
    dims[0] = (npy_intp)((sizeof tg + sizeof(double) - 1) / sizeof(double));
    out = (PyArrayObject *)PyArray_ZEROS(1, dims, NPY_DOUBLE, 0);
    if (out) memcpy(PyArray_DATA(out), &tg, sizeof tg);
done:
    for (k = 0; k < 6; k++) Py_XDECREF(A[k]);
    return (PyObject *)out;
}

PyDoc_STRVAR(core_estimate_pose_doc,
"estimate_pose(target, bearings (...,N,3) float64 C-contiguous, visible (...,N) uint8 or None, flags)\n"
"-> (R (...,3,3), t (...,3), ok (...) bool, triple (...,3) intc, n_candidates (...) intc,\n"
"    residual_rad (...), residuals_rad (...,N)).  flags (pose.h): 1 = Gauss-Newton, 2 = two OLAE\n"
"    passes, 4 = no object-space Newton step.");

static PyObject *core_estimate_pose(PyObject *self, PyObject *const *args, Py_ssize_t nargs)
{
    PyObject *to, *fo, *vo;
    int flags, nd, k;
    long lflags;
    PyArrayObject *fa = NULL, *va = NULL, *out[7] = {NULL, NULL, NULL, NULL, NULL, NULL, NULL};
    const op_pose_target *tg;
    npy_intp dims[NPY_MAXDIMS + 1], M = 1;
    (void)self;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "estimate_pose(target, bearings, visible, flags): 4 arguments");
        return NULL;
    }
    to = args[0];
    fo = args[1];
    vo = args[2];
    lflags = PyLong_AsLong(args[3]);
    if (lflags == -1 && PyErr_Occurred()) return NULL;
    flags = (int)lflags;
    if (!PyArray_Check(to) || PyArray_TYPE((PyArrayObject *)to) != NPY_DOUBLE ||
        !PyArray_IS_C_CONTIGUOUS((PyArrayObject *)to) ||
        PyArray_NBYTES((PyArrayObject *)to) < (npy_intp)sizeof(op_pose_target)) {
        PyErr_SetString(PyExc_TypeError, "target: not a pose target (use pose_target_init)");
        return NULL;
    }
    tg = (const op_pose_target *)PyArray_DATA((PyArrayObject *)to);
    if (tg->n < 4 || tg->n > OP_POSE_MAX_POINTS || tg->ntriples < 1 || tg->ntriples > OP_POSE_MAX_TRIPLES) {
        PyErr_SetString(PyExc_ValueError, "target: corrupt pose target");
        return NULL;
    }
    if (PyArray_Check(fo) && PyArray_TYPE((PyArrayObject *)fo) == NPY_DOUBLE &&
        PyArray_IS_C_CONTIGUOUS((PyArrayObject *)fo) && PyArray_ISNOTSWAPPED((PyArrayObject *)fo) &&
        PyArray_ISALIGNED((PyArrayObject *)fo) && PyArray_NDIM((PyArrayObject *)fo) >= 2) {
        fa = (PyArrayObject *)fo; /* already what the loop reads: used in place */
        Py_INCREF(fo);
    } else {
        fa = (PyArrayObject *)PyArray_FROMANY(fo, NPY_DOUBLE, 2, NPY_MAXDIMS, NPY_ARRAY_IN_ARRAY);
        if (!fa) return NULL;
    }
    nd = PyArray_NDIM(fa);
    if (PyArray_DIM(fa, nd - 1) != 3 || PyArray_DIM(fa, nd - 2) != tg->n) {
        PyErr_Format(PyExc_ValueError, "bearings must have shape (..., %d, 3)", tg->n);
        goto fail;
    }
    for (k = 0; k < nd - 2; k++) {
        dims[k] = PyArray_DIM(fa, k);
        M *= dims[k];
    }
    if (vo != Py_None) {
        /* a C-contiguous bool array is used in place (npy_bool is 0 / 1 in one byte); anything else is cast */
        if (PyArray_Check(vo) && PyArray_TYPE((PyArrayObject *)vo) == NPY_BOOL &&
            PyArray_IS_C_CONTIGUOUS((PyArrayObject *)vo)) {
            va = (PyArrayObject *)vo;
            Py_INCREF(vo);
        } else {
            va = (PyArrayObject *)PyArray_FROMANY(vo, NPY_UINT8, 0, NPY_MAXDIMS, NPY_ARRAY_IN_ARRAY);
        }
        if (!va) goto fail;
        if (PyArray_SIZE(va) != M * tg->n) {
            PyErr_SetString(PyExc_ValueError, "visible must have shape (..., N) like the bearings");
            goto fail;
        }
    }
    /* R */
    dims[nd - 2] = 3;
    dims[nd - 1] = 3;
    out[0] = (PyArrayObject *)PyArray_SimpleNew(nd, dims, NPY_DOUBLE);
    /* t, triple */
    out[1] = (PyArrayObject *)PyArray_SimpleNew(nd - 1, dims, NPY_DOUBLE);
    out[3] = (PyArrayObject *)PyArray_SimpleNew(nd - 1, dims, NPY_INT);
    /* ok, n_candidates, residual */
    out[2] = (PyArrayObject *)PyArray_SimpleNew(nd - 2, dims, NPY_BOOL);
    out[4] = (PyArrayObject *)PyArray_SimpleNew(nd - 2, dims, NPY_INT);
    out[5] = (PyArrayObject *)PyArray_SimpleNew(nd - 2, dims, NPY_DOUBLE);
    /* residuals */
    dims[nd - 2] = tg->n;
    out[6] = (PyArrayObject *)PyArray_SimpleNew(nd - 1, dims, NPY_DOUBLE);
    for (k = 0; k < 7; k++)
        if (!out[k]) goto fail;
    {
        const double *f = (const double *)PyArray_DATA(fa);
        const unsigned char *v = va ? (const unsigned char *)PyArray_DATA(va) : NULL;
        double *R = (double *)PyArray_DATA(out[0]), *t = (double *)PyArray_DATA(out[1]);
        npy_bool *ok = (npy_bool *)PyArray_DATA(out[2]);
        int *tri = (int *)PyArray_DATA(out[3]), *nc = (int *)PyArray_DATA(out[4]);
        double *res = (double *)PyArray_DATA(out[5]), *resv = (double *)PyArray_DATA(out[6]);
        const int n = tg->n;
        npy_intp m;
        /* a batch goes through the lanes (pose_lanes.h), results bit for bit those of op_estimate_pose */
        if (M > 64) {
            Py_BEGIN_ALLOW_THREADS
            op_estimate_pose_batch(tg, f, v, (long)M, flags, R, t, tri, nc, res, resv, ok);
            Py_END_ALLOW_THREADS
        } else if (M > 1) {
            op_estimate_pose_batch(tg, f, v, (long)M, flags, R, t, tri, nc, res, resv, ok);
        } else {
            for (m = 0; m < M; m++)
                ok[m] = (npy_bool)op_estimate_pose(tg, f + 3 * n * m, v ? v + n * m : NULL, flags, R + 9 * m,
                                                   t + 3 * m, tri + 3 * m, nc + m, res + m, resv + n * m);
        }
    }
    Py_DECREF(fa);
    Py_XDECREF(va);
    fa = va = NULL;
    {
        PyObject *res = PyTuple_New(7);
        if (!res) goto fail;
        for (k = 0; k < 7; k++) PyTuple_SET_ITEM(res, k, (PyObject *)out[k]); /* steals */
        return res;
    }
fail:
    Py_XDECREF(fa);
    Py_XDECREF(va);
    for (k = 0; k < 7; k++) Py_XDECREF(out[k]);
    return NULL;
}

/* ===== end section: OLAE and pose ===== */

/* ===== section: bench ===== */
/*
 * Timing loops for `orthopose bench` (pipeline/bench.py).  The clocks
 * (CLOCK_MONOTONIC, and CLOCK_THREAD_CPUTIME_ID: the thread's CPU time, as
 * the thesis's MATLAB cputime) are read around a whole C loop, so neither
 * Python nor NumPy blurs the comparison.  Solvers are alternated round by round as the
 * thesis did (ch. IV.F: A, B, A, B, ...).  Every result feeds a checksum that
 * is returned, so the compiler cannot drop the work; the core functions live
 * in other translation units and are not inlined.  Geometry that is fixed
 * per target (orthogonal geometry, tailored OLAE target) is set up once,
 * outside the timed loop, as the solvers are meant to be used.
 */
#include <time.h>

#include "kneip2011.h"

static double op_bench_now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

/* CPU time of this thread (what the thesis's MATLAB cputime measured): does
 * not count the time the thread waited for a core on a loaded machine. */
static double op_bench_cpu_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

/* C-contiguous float64 array with `ndim` dims: a non-empty leading batch and
 * then the trailing sizes `tail` (-1: any). */
static PyArrayObject *op_bench_array(PyObject *obj, int ndim, const npy_intp *tail,
                                     const char *what)
{
    PyArrayObject *arr = (PyArrayObject *)PyArray_FROMANY(obj, NPY_DOUBLE, ndim, ndim,
                                                          NPY_ARRAY_IN_ARRAY);
    int d;
    if (!arr) return NULL;
    for (d = 1; d < ndim; d++) {
        if (tail[d - 1] >= 0 && PyArray_DIM(arr, d) != tail[d - 1]) {
            PyErr_Format(PyExc_ValueError, "%s: wrong shape (dimension %d)", what, d);
            Py_DECREF(arr);
            return NULL;
        }
    }
    if (PyArray_DIM(arr, 0) < 1) {
        PyErr_Format(PyExc_ValueError, "%s: empty batch", what);
        Py_DECREF(arr);
        return NULL;
    }
    return arr;
}

#define OP_BENCH_MAX_SOLVERS 8

/* Solver codes of bench_p3p.  4-6: the thesis's own solvers written as it describes them
 * (core/thesis/kneip2011.c), so its timing experiment can be repeated beside ours. */
enum {
    OPB_KNEIP = 0,
    OPB_KNEIP_NORMALIZED = 1,
    OPB_KNEIP_ORTHOGONAL = 2,
    OPB_KNEIP_SQUARE = 3,
    OPB_KNEIP_2011 = 4,
    OPB_ORTHOGONAL_2011 = 5,
    OPB_ORTHOGONAL_2011_CANONICAL = 6
};

#define OPB_P3P_LOOP(CALL)                                            \
    for (m = 0; m < M; m++) {                                         \
        const double *fm = f + 9 * m;                                 \
        const double *Pm = P + 9 * m;                                 \
        (void)Pm;                                                     \
        for (rep = 0; rep < reps; rep++) {                            \
            int ns = CALL;                                            \
            chk += ns;                                                \
            if (ns > 0) chk += t[0];                                  \
        }                                                             \
    }

/* The arguments bench_p3p and bench_p3p_batch_lanes share, "OOddnnO": bearings, points (M, 3, 3) with
 * the same M, a, b, reps, rounds >= 1, and 1 to OP_BENCH_MAX_SOLVERS solver codes in 0..max_code.
 * Returns 1 with the three arrays set (new references), or 0 with a Python error and none held. */
static int op_bench_p3p_args(PyObject *args, int max_code, PyArrayObject **fa, PyArrayObject **Pa,
                             PyArrayObject **sa, double *a, double *b, Py_ssize_t *reps, Py_ssize_t *rounds)
{
    PyObject *fo, *Po, *so;
    npy_intp tail33[2] = {3, 3};
    npy_intp k;
    *fa = *Pa = *sa = NULL;
    if (!PyArg_ParseTuple(args, "OOddnnO", &fo, &Po, a, b, reps, rounds, &so)) return 0;
    if (*reps < 1 || *rounds < 1) {
        PyErr_SetString(PyExc_ValueError, "reps and rounds must be >= 1");
        return 0;
    }
    *fa = op_bench_array(fo, 3, tail33, "bearings");
    *Pa = *fa ? op_bench_array(Po, 3, tail33, "points") : NULL;
    *sa = *Pa ? (PyArrayObject *)PyArray_FROMANY(so, NPY_INT, 1, 1, NPY_ARRAY_IN_ARRAY) : NULL;
    if (!*sa) goto fail;
    if (PyArray_DIM(*Pa, 0) != PyArray_DIM(*fa, 0)) {
        PyErr_SetString(PyExc_ValueError, "bearings and points: different batch sizes");
        goto fail;
    }
    if (PyArray_DIM(*sa, 0) < 1 || PyArray_DIM(*sa, 0) > OP_BENCH_MAX_SOLVERS) {
        PyErr_SetString(PyExc_ValueError, "solvers: 1 to 8 codes");
        goto fail;
    }
    for (k = 0; k < PyArray_DIM(*sa, 0); k++) {
        const int code = ((const int *)PyArray_DATA(*sa))[k];
        if (code < 0 || code > max_code) {
            PyErr_Format(PyExc_ValueError, "solvers: codes 0..%d", max_code);
            goto fail;
        }
    }
    return 1;
fail:
    Py_XDECREF(*fa);
    Py_XDECREF(*Pa);
    Py_XDECREF(*sa);
    *fa = *Pa = *sa = NULL;
    return 0;
}

PyDoc_STRVAR(bench_p3p_doc,
"bench_p3p(bearings, points, a, b, reps, rounds, solvers) -> (ns, checksum)\n\n"
"bearings, points: (M, 3, 3) float64.  For each of `rounds` rounds and each\n"
"solver code in `solvers` in turn (0 kneip, 1 kneip_normalized,\n"
"2 kneip_orthogonal(a, b), 3 kneip_square(a); the thesis's solvers as written:\n"
"4 Kneip 2011, 5 its tailored orthogonal(a, b) on the points (in units of a),\n"
"6 the same on the canonical points, N = I), solves every problem `reps`\n"
"times in a row and returns ns per solve, shape (2, rounds, len(solvers)):\n"
"[0] CLOCK_MONOTONIC, [1] CLOCK_THREAD_CPUTIME_ID.");

static PyObject *bench_p3p(PyObject *self, PyObject *args)
{
    double a, b;
    Py_ssize_t reps, rounds;
    PyArrayObject *fa, *Pa, *sa, *out = NULL;
    (void)self;
    if (!op_bench_p3p_args(args, OPB_ORTHOGONAL_2011_CANONICAL, &fa, &Pa, &sa, &a, &b, &reps, &rounds))
        return NULL;
    {
        const npy_intp M = PyArray_DIM(fa, 0);
        const int K = (int)PyArray_DIM(sa, 0);
        const double *f = (const double *)PyArray_DATA(fa);
        const double *P = (const double *)PyArray_DATA(Pa);
        const int *codes = (const int *)PyArray_DATA(sa);
        npy_intp dims[3];
        double *res, chk = 0.0;
        op_orthogonal_geometry g;
        op_kneip2011_geometry g2011;
        int k;
        Py_ssize_t r;
        if (!op_orthogonal_geometry_init(&g, a, b) || !op_kneip2011_geometry_init(&g2011, a, b)) {
            PyErr_SetString(PyExc_ValueError, "a and b must be positive and finite");
            goto fail;
        }
        dims[0] = 2;
        dims[1] = (npy_intp)rounds;
        dims[2] = K;
        out = (PyArrayObject *)PyArray_SimpleNew(3, dims, NPY_DOUBLE);
        if (!out) goto fail;
        res = (double *)PyArray_DATA(out);
        Py_BEGIN_ALLOW_THREADS
        for (r = 0; r < rounds; r++) {
            for (k = 0; k < K; k++) {
                double R[36], t[12], t0, t1, c0, c1;
                npy_intp m;
                Py_ssize_t rep;
                c0 = op_bench_cpu_ns();
                t0 = op_bench_now_ns();
                switch (codes[k]) {
                case OPB_KNEIP:
                    OPB_P3P_LOOP(op_p3p_kneip(fm, Pm, R, t))
                    break;
                case OPB_KNEIP_NORMALIZED:
                    OPB_P3P_LOOP(op_p3p_kneip_normalized(fm, Pm, R, t))
                    break;
                case OPB_KNEIP_ORTHOGONAL:
                    OPB_P3P_LOOP(op_p3p_kneip_orthogonal(fm, &g, R, t))
                    break;
                case OPB_KNEIP_2011:
                    OPB_P3P_LOOP(op_kneip2011(fm, Pm, R, t))
                    break;
                case OPB_ORTHOGONAL_2011:
                    OPB_P3P_LOOP(op_kneip2011_orthogonal(fm, Pm, &g2011, R, t))
                    break;
                case OPB_ORTHOGONAL_2011_CANONICAL:
                    OPB_P3P_LOOP(op_kneip2011_orthogonal(fm, NULL, &g2011, R, t))
                    break;
                default:
                    OPB_P3P_LOOP(op_p3p_kneip_square(fm, a, R, t))
                    break;
                }
                t1 = op_bench_now_ns();
                c1 = op_bench_cpu_ns();
                res[r * K + k] = (t1 - t0) / ((double)M * (double)reps);
                res[(rounds + r) * K + k] = (c1 - c0) / ((double)M * (double)reps);
            }
        }
        Py_END_ALLOW_THREADS
        Py_DECREF(fa);
        Py_DECREF(Pa);
        Py_DECREF(sa);
        return Py_BuildValue("Nd", (PyObject *)out, chk);
    }
fail:
    Py_XDECREF(fa);
    Py_XDECREF(Pa);
    Py_XDECREF(sa);
    Py_XDECREF(out);
    return NULL;
}

PyDoc_STRVAR(p3p_2011_doc,
"p3p_2011(bearings, points, a, b, variant) -> (R, t, n)\n\n"
"The thesis's solvers as written (core/thesis/kneip2011.c), for the bench's\n"
"accuracy rows: variant 0 Kneip 2011 on `points`, 1 the thesis's tailored\n"
"orthogonal(a, b) on `points` (in units of a), 2 the same on the canonical\n"
"points (N = I).  bearings, points (M, 3, 3) float64; R (M, 4, 3, 3),\n"
"t (M, 4, 3) with unused slots NaN, n (M,) int.");

static PyObject *p3p_2011(PyObject *self, PyObject *args)
{
    PyObject *fo, *Po;
    double a, b;
    int variant;
    npy_intp tail33[2] = {3, 3};
    PyArrayObject *fa = NULL, *Pa = NULL, *Ra = NULL, *ta = NULL, *na = NULL;
    op_kneip2011_geometry g;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOddi", &fo, &Po, &a, &b, &variant)) return NULL;
    if (variant < 0 || variant > 2) {
        PyErr_SetString(PyExc_ValueError, "variant: 0, 1 or 2");
        return NULL;
    }
    if (!op_kneip2011_geometry_init(&g, a, b)) {
        PyErr_SetString(PyExc_ValueError, "a and b must be positive and finite");
        return NULL;
    }
    fa = op_bench_array(fo, 3, tail33, "bearings");
    Pa = fa ? op_bench_array(Po, 3, tail33, "points") : NULL;
    if (!Pa) goto fail;
    if (PyArray_DIM(Pa, 0) != PyArray_DIM(fa, 0)) {
        PyErr_SetString(PyExc_ValueError, "bearings and points: different batch sizes");
        goto fail;
    }
    {
        const npy_intp M = PyArray_DIM(fa, 0);
        npy_intp dR[4] = {M, 4, 3, 3}, dt[3] = {M, 4, 3};
        const double *f, *P;
        double *R, *t;
        int *n;
        npy_intp m;
        int k;
        Ra = (PyArrayObject *)PyArray_SimpleNew(4, dR, NPY_DOUBLE);
        ta = Ra ? (PyArrayObject *)PyArray_SimpleNew(3, dt, NPY_DOUBLE) : NULL;
        na = ta ? (PyArrayObject *)PyArray_SimpleNew(1, dR, NPY_INT) : NULL;
        if (!na) goto fail;
        f = (const double *)PyArray_DATA(fa);
        P = (const double *)PyArray_DATA(Pa);
        R = (double *)PyArray_DATA(Ra);
        t = (double *)PyArray_DATA(ta);
        n = (int *)PyArray_DATA(na);
        Py_BEGIN_ALLOW_THREADS
        for (m = 0; m < M; m++) {
            double *Rm = R + 36 * m, *tm = t + 12 * m;
            if (variant == 0)
                n[m] = op_kneip2011(f + 9 * m, P + 9 * m, Rm, tm);
            else
                n[m] = op_kneip2011_orthogonal(f + 9 * m, variant == 1 ? P + 9 * m : NULL, &g, Rm, tm);
            for (k = 9 * n[m]; k < 36; k++) Rm[k] = NAN;
            for (k = 3 * n[m]; k < 12; k++) tm[k] = NAN;
        }
        Py_END_ALLOW_THREADS
    }
    Py_DECREF(fa);
    Py_DECREF(Pa);
    return Py_BuildValue("NNN", (PyObject *)Ra, (PyObject *)ta, (PyObject *)na);
fail:
    Py_XDECREF(fa);
    Py_XDECREF(Pa);
    Py_XDECREF(Ra);
    Py_XDECREF(ta);
    Py_XDECREF(na);
    return NULL;
}

PyDoc_STRVAR(bench_olae_doc,
"bench_olae(body, cam, reps, rounds) -> (ns, checksum)\n\n"
"body (N, 3), cam (M, N, 3) float64.  Alternates general OLAE (column 0) and\n"
"tailored OLAE on the target precomputed once from `body` (column 1); each\n"
"problem is solved `reps` times in a row; ns per solve, shape (2, rounds, 2):\n"
"[0] CLOCK_MONOTONIC, [1] CLOCK_THREAD_CPUTIME_ID.");

static PyObject *bench_olae(PyObject *self, PyObject *args)
{
    PyObject *bo, *co;
    Py_ssize_t reps, rounds;
    npy_intp tail3[1] = {3}, tailn3[2] = {-1, 3};
    PyArrayObject *ba = NULL, *ca = NULL, *out = NULL;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOnn", &bo, &co, &reps, &rounds)) return NULL;
    if (reps < 1 || rounds < 1) {
        PyErr_SetString(PyExc_ValueError, "reps and rounds must be >= 1");
        return NULL;
    }
    ba = op_bench_array(bo, 2, tail3, "body");
    ca = ba ? op_bench_array(co, 3, tailn3, "cam") : NULL;
    if (!ca) goto fail;
    if (PyArray_DIM(ca, 1) != PyArray_DIM(ba, 0)) {
        PyErr_SetString(PyExc_ValueError, "cam must be (M, N, 3) with body's N");
        goto fail;
    }
    {
        const int N = (int)PyArray_DIM(ba, 0);
        const npy_intp M = PyArray_DIM(ca, 0);
        const double *body = (const double *)PyArray_DATA(ba);
        const double *cam = (const double *)PyArray_DATA(ca);
        npy_intp dims[3];
        double *res, chk = 0.0;
        op_olae_target tg;
        Py_ssize_t r;
        if (!op_olae_target_init(&tg, body, NULL, N)) {
            PyErr_SetString(PyExc_ValueError, "body points unusable for the tailored OLAE");
            goto fail;
        }
        dims[0] = 2;
        dims[1] = (npy_intp)rounds;
        dims[2] = 2;
        out = (PyArrayObject *)PyArray_SimpleNew(3, dims, NPY_DOUBLE);
        if (!out) goto fail;
        res = (double *)PyArray_DATA(out);
        Py_BEGIN_ALLOW_THREADS
        for (r = 0; r < rounds; r++) {
            int k;
            for (k = 0; k < 2; k++) {
                double R[9], t[3], t0, t1, c0, c1;
                npy_intp m;
                Py_ssize_t rep;
                c0 = op_bench_cpu_ns();
                t0 = op_bench_now_ns();
                if (k == 0) {
                    for (m = 0; m < M; m++)
                        for (rep = 0; rep < reps; rep++)
                            chk += op_olae(body, cam + 3 * N * m, NULL, N, R, t) + t[0];
                } else {
                    for (m = 0; m < M; m++)
                        for (rep = 0; rep < reps; rep++)
                            chk += op_olae_tailored(&tg, cam + 3 * N * m, R, t) + t[0];
                }
                t1 = op_bench_now_ns();
                c1 = op_bench_cpu_ns();
                res[r * 2 + k] = (t1 - t0) / ((double)M * (double)reps);
                res[(rounds + r) * 2 + k] = (c1 - c0) / ((double)M * (double)reps);
            }
        }
        Py_END_ALLOW_THREADS
        Py_DECREF(ba);
        Py_DECREF(ca);
        return Py_BuildValue("Nd", (PyObject *)out, chk);
    }
fail:
    Py_XDECREF(ba);
    Py_XDECREF(ca);
    Py_XDECREF(out);
    return NULL;
}


PyDoc_STRVAR(bench_pose_doc,
"bench_pose(target, bearings, visible, flags, reps, rounds) -> (ns, checksum)\n\n"
"target: the blob of pose_target_init; bearings (M, N, 3) float64; visible\n"
"(M, N) uint8; flags as estimate_pose (1 = Gauss-Newton, 2, 4).  Runs\n"
"op_estimate_pose over the M frames `reps` times per round; ns per frame,\n"
"shape (2, rounds): [0] CLOCK_MONOTONIC, [1] CLOCK_THREAD_CPUTIME_ID.\n"
"batch (default 1): the frames go through op_estimate_pose_batch (lanes);\n"
"0: one op_estimate_pose call per frame.");

static PyObject *bench_pose(PyObject *self, PyObject *args)
{
    PyObject *to, *fo, *vo;
    int flags, batch = 1;
    Py_ssize_t reps, rounds;
    PyArrayObject *fa = NULL, *va = NULL, *out = NULL;
    double *bR = NULL;
    int *bi = NULL;
    unsigned char *bok = NULL;
    const op_pose_target *tg;
    (void)self;
    if (!PyArg_ParseTuple(args, "OOOinn|p", &to, &fo, &vo, &flags, &reps, &rounds, &batch)) return NULL;
    if (reps < 1 || rounds < 1) {
        PyErr_SetString(PyExc_ValueError, "reps and rounds must be >= 1");
        return NULL;
    }
    if (!PyArray_Check(to) || PyArray_TYPE((PyArrayObject *)to) != NPY_DOUBLE ||
        !PyArray_IS_C_CONTIGUOUS((PyArrayObject *)to) ||
        PyArray_NBYTES((PyArrayObject *)to) < (npy_intp)sizeof(op_pose_target)) {
        PyErr_SetString(PyExc_TypeError, "target: not a pose target (use pose_target_init)");
        return NULL;
    }
    tg = (const op_pose_target *)PyArray_DATA((PyArrayObject *)to);
    if (tg->n < 4 || tg->n > OP_POSE_MAX_POINTS || tg->ntriples < 1 || tg->ntriples > OP_POSE_MAX_TRIPLES) {
        PyErr_SetString(PyExc_ValueError, "target: corrupt pose target");
        return NULL;
    }
    {
        npy_intp tailf[2] = {tg->n, 3};
        fa = op_bench_array(fo, 3, tailf, "bearings");
    }
    if (!fa) return NULL;
    va = (PyArrayObject *)PyArray_FROMANY(vo, NPY_UINT8, 2, 2, NPY_ARRAY_IN_ARRAY);
    if (!va) goto fail;
    if (PyArray_DIM(va, 0) != PyArray_DIM(fa, 0) || PyArray_DIM(va, 1) != tg->n) {
        PyErr_SetString(PyExc_ValueError, "visible must have shape (M, N) like the bearings");
        goto fail;
    }
    {
        const npy_intp M = PyArray_DIM(fa, 0);
        const int N = tg->n;
        const double *f = (const double *)PyArray_DATA(fa);
        const unsigned char *vis = (const unsigned char *)PyArray_DATA(va);
        npy_intp dims[2];
        double *res, chk = 0.0;
        Py_ssize_t r;
        dims[0] = 2;
        dims[1] = (npy_intp)rounds;
        out = (PyArrayObject *)PyArray_SimpleNew(2, dims, NPY_DOUBLE);
        if (!out) goto fail;
        res = (double *)PyArray_DATA(out);
        /* the batch's outputs, as estimate_pose's binding allocates them (outside the timed loop) */
        bR = PyMem_Malloc((size_t)M * (9 + 3 + 1 + N) * sizeof(double));
        bi = PyMem_Malloc((size_t)M * 4 * sizeof(int));
        bok = PyMem_Malloc((size_t)M);
        if (!bR || !bi || !bok) {
            PyErr_NoMemory();
            goto fail;
        }
        Py_BEGIN_ALLOW_THREADS
        for (r = 0; r < rounds; r++) {
            double R[9], t[3], rms, resid[OP_POSE_MAX_POINTS], t0, t1, c0, c1;
            int triple[3], ncand;
            npy_intp m;
            Py_ssize_t rep;
            c0 = op_bench_cpu_ns();
            t0 = op_bench_now_ns();
            for (rep = 0; rep < reps; rep++) {
                if (batch) {
                    op_estimate_pose_batch(tg, f, vis, (long)M, flags, bR, bR + 9 * M, bi, bi + 3 * M,
                                           bR + 12 * M, bR + 13 * M, bok);
                    for (m = 0; m < M; m++) {
                        chk += bok[m];
                        if (bok[m]) chk += bR[9 * M + 3 * m + 2];
                    }
                    continue;
                }
                for (m = 0; m < M; m++) {
                    int ok = op_estimate_pose(tg, f + 3 * N * m, vis + N * m, flags, R, t, triple, &ncand,
                                              &rms, resid);
                    chk += ok;
                    if (ok) chk += t[2];
                }
            }
            t1 = op_bench_now_ns();
            c1 = op_bench_cpu_ns();
            res[r] = (t1 - t0) / ((double)M * (double)reps);
            res[rounds + r] = (c1 - c0) / ((double)M * (double)reps);
        }
        Py_END_ALLOW_THREADS
        PyMem_Free(bR);
        PyMem_Free(bi);
        PyMem_Free(bok);
        Py_DECREF(fa);
        Py_DECREF(va);
        return Py_BuildValue("Nd", (PyObject *)out, chk);
    }
fail:
    PyMem_Free(bR);
    PyMem_Free(bi);
    PyMem_Free(bok);
    Py_XDECREF(fa);
    Py_XDECREF(va);
    Py_XDECREF(out);
    return NULL;
}

PyDoc_STRVAR(bench_p3p_batch_lanes_doc,
"bench_p3p_batch_lanes(bearings, points, a, b, reps, rounds, solvers) -> (ns, checksum)\n\n"
"bearings, points (M, 3, 3) float64 (M >= 4; the first M - M % 4 are used); solver codes as\n"
"bench_p3p (0 kneip, 1 kneip_normalized on the points; 2 kneip_orthogonal(a, b), 3 kneip_square(a)).\n"
"Round by round, for each solver in turn: one problem at a time (the one-problem solver, [..., 0]),\n"
"then the same problems four side by side (op_p3p_general_lanes / op_p3p_canonical_lanes, [..., 1];\n"
"lanes flagged scalar re-solved by the one-problem solver inside the timed loop; bearings and points\n"
"packed lane-major once, outside it).  ns per problem, shape (2, rounds, len(solvers), 2):\n"
"[0] CLOCK_MONOTONIC, [1] CLOCK_THREAD_CPUTIME_ID.");

static PyObject *bench_p3p_batch_lanes(PyObject *self, PyObject *args)
{
    double a, b;
    Py_ssize_t reps, rounds;
    PyArrayObject *fa, *Pa, *sa, *pfa = NULL, *pPa = NULL, *out = NULL;
    (void)self;
    if (!op_bench_p3p_args(args, OPB_KNEIP_SQUARE, &fa, &Pa, &sa, &a, &b, &reps, &rounds)) return NULL;
    if (PyArray_DIM(fa, 0) < OP_LANES) {
        PyErr_SetString(PyExc_ValueError, "bearings: at least 4 problems");
        goto fail;
    }
    {
        const npy_intp G = PyArray_DIM(fa, 0) / OP_LANES, M = G * OP_LANES;
        const int K = (int)PyArray_DIM(sa, 0);
        const double *f = (const double *)PyArray_DATA(fa), *P = (const double *)PyArray_DATA(Pa);
        const int *codes = (const int *)PyArray_DATA(sa);
        npy_intp dims[4];
        double *res, *pf, *pP, chk = 0.0;
        op_orthogonal_geometry g, gs;
        const op_orthogonal_geometry *gpo[OP_LANES], *gps[OP_LANES];
        int sqo[OP_LANES], sqs[OP_LANES], l, k;
        Py_ssize_t r;
        npy_intp gi, c;
        if (!op_orthogonal_geometry_init(&g, a, b) || !op_orthogonal_geometry_init(&gs, a, a)) {
            PyErr_SetString(PyExc_ValueError, "a and b must be positive and finite");
            goto fail;
        }
        dims[0] = G;
        dims[1] = 9 * OP_LANES;
        pfa = (PyArrayObject *)PyArray_SimpleNew(2, dims, NPY_DOUBLE);
        pPa = pfa ? (PyArrayObject *)PyArray_SimpleNew(2, dims, NPY_DOUBLE) : NULL;
        dims[0] = 2;
        dims[1] = (npy_intp)rounds;
        dims[2] = K;
        dims[3] = 2;
        out = pPa ? (PyArrayObject *)PyArray_SimpleNew(4, dims, NPY_DOUBLE) : NULL;
        if (!out) goto fail;
        pf = (double *)PyArray_DATA(pfa);
        pP = (double *)PyArray_DATA(pPa);
        res = (double *)PyArray_DATA(out);
        for (l = 0; l < OP_LANES; l++) {
            gpo[l] = &g;
            gps[l] = &gs;
            sqo[l] = 0;
            sqs[l] = 1;
        }
        for (gi = 0; gi < G; gi++)
            for (l = 0; l < OP_LANES; l++)
                for (c = 0; c < 9; c++) {
                    pf[(9 * gi + c) * OP_LANES + l] = f[9 * (OP_LANES * gi + l) + c];
                    pP[(9 * gi + c) * OP_LANES + l] = P[9 * (OP_LANES * gi + l) + c];
                }
        Py_BEGIN_ALLOW_THREADS
        for (r = 0; r < rounds; r++) {
            for (k = 0; k < K; k++) {
                const int code = codes[k];
                int which;
                for (which = 0; which < 2; which++) {
                    double R[36], t[12], t0, t1, c0, c1;
                    npy_intp m;
                    Py_ssize_t rep;
                    c0 = op_bench_cpu_ns();
                    t0 = op_bench_now_ns();
                    if (which == 0) {
                        switch (code) {
                        case OPB_KNEIP:
                            OPB_P3P_LOOP(op_p3p_kneip(fm, Pm, R, t))
                            break;
                        case OPB_KNEIP_NORMALIZED:
                            OPB_P3P_LOOP(op_p3p_kneip_normalized(fm, Pm, R, t))
                            break;
                        case OPB_KNEIP_ORTHOGONAL:
                            OPB_P3P_LOOP(op_p3p_kneip_orthogonal(fm, &g, R, t))
                            break;
                        default:
                            OPB_P3P_LOOP(op_p3p_kneip_square(fm, a, R, t))
                            break;
                        }
                    } else {
                        for (gi = 0; gi < G; gi++) {
                            const double(*fl)[OP_LANES] = (const double(*)[OP_LANES])(pf + 9 * OP_LANES * gi);
                            const double(*Pl)[OP_LANES] = (const double(*)[OP_LANES])(pP + 9 * OP_LANES * gi);
                            for (rep = 0; rep < reps; rep++) {
                                double RL[4][9][OP_LANES], tL[4][3][OP_LANES], vL[4][OP_LANES];
                                int n[OP_LANES], sc[OP_LANES];
                                if (code <= OPB_KNEIP_NORMALIZED)
                                    op_p3p_general_lanes(fl, Pl, code == OPB_KNEIP_NORMALIZED, RL, tL, vL, n, sc);
                                else if (code == OPB_KNEIP_ORTHOGONAL)
                                    op_p3p_canonical_lanes(fl, gpo, sqo, RL, tL, vL, n, sc);
                                else
                                    op_p3p_canonical_lanes(fl, gps, sqs, RL, tL, vL, n, sc);
                                for (l = 0; l < OP_LANES; l++) {
                                    if (sc[l]) {
                                        const double *fm = f + 9 * (OP_LANES * gi + l), *Pm = P + 9 * (OP_LANES * gi + l);
                                        switch (code) {
                                        case OPB_KNEIP: n[l] = op_p3p_kneip(fm, Pm, R, t); break;
                                        case OPB_KNEIP_NORMALIZED: n[l] = op_p3p_kneip_normalized(fm, Pm, R, t); break;
                                        case OPB_KNEIP_ORTHOGONAL: n[l] = op_p3p_kneip_orthogonal(fm, &g, R, t); break;
                                        default: n[l] = op_p3p_kneip_square(fm, a, R, t); break;
                                        }
                                    }
                                    chk += n[l];
                                }
                                if (vL[0][0] == 1.0) chk += tL[0][0][0];
                            }
                        }
                    }
                    t1 = op_bench_now_ns();
                    c1 = op_bench_cpu_ns();
                    res[(r * K + k) * 2 + which] = (t1 - t0) / ((double)M * (double)reps);
                    res[((rounds + r) * K + k) * 2 + which] = (c1 - c0) / ((double)M * (double)reps);
                }
            }
        }
        Py_END_ALLOW_THREADS
        Py_DECREF(fa);
        Py_DECREF(Pa);
        Py_DECREF(sa);
        Py_DECREF(pfa);
        Py_DECREF(pPa);
        return Py_BuildValue("Nd", (PyObject *)out, chk);
    }
fail:
    Py_XDECREF(fa);
    Py_XDECREF(Pa);
    Py_XDECREF(sa);
    Py_XDECREF(pfa);
    Py_XDECREF(pPa);
    Py_XDECREF(out);
    return NULL;
}

/* ===== end section: bench ===== */

/* ===== section: camera ===== */
/*
 * Camera (pipeline/camera.py): undistort(k (8,), xy (N, 2)) -> (xy (N, 2), ok (N,) bool).
 * Newton inverse of OpenCV's rational model, one call for all of a frame's
 * points: the per-point NumPy version cost more than the whole pose stage.
 */
#include "camera.h"

PyDoc_STRVAR(core_undistort_doc,
"undistort(k, xy) -> (xy, ok)\n\n"
"k (8,) float64 = (k1, k2, p1, p2, k3, k4, k5, k6); xy (N, 2) distorted normalised\n"
"coordinates.  Returns the ideal coordinates (NaN where ok is False).");

static PyObject *core_undistort(PyObject *self, PyObject *args)
{
    PyObject *ko, *xo;
    PyArrayObject *ka = NULL, *xa = NULL, *oa = NULL, *okarr = NULL;
    npy_intp n, i, dims[2];
    (void)self;
    if (!PyArg_ParseTuple(args, "OO", &ko, &xo))
        return NULL;
    ka = (PyArrayObject *)PyArray_FROMANY(ko, NPY_DOUBLE, 1, 1, NPY_ARRAY_IN_ARRAY);
    xa = (PyArrayObject *)PyArray_FROMANY(xo, NPY_DOUBLE, 2, 2, NPY_ARRAY_IN_ARRAY);
    if (!ka || !xa)
        goto fail;
    if (PyArray_DIM(ka, 0) != 8 || PyArray_DIM(xa, 1) != 2) {
        PyErr_SetString(PyExc_ValueError, "undistort: k must have 8 values and xy shape (N, 2)");
        goto fail;
    }
    n = PyArray_DIM(xa, 0);
    dims[0] = n;
    dims[1] = 2;
    oa = (PyArrayObject *)PyArray_SimpleNew(2, dims, NPY_DOUBLE);
    okarr = (PyArrayObject *)PyArray_SimpleNew(1, dims, NPY_BOOL);
    if (!oa || !okarr)
        goto fail;
    {
        const double *k = (const double *)PyArray_DATA(ka);
        const double *in = (const double *)PyArray_DATA(xa);
        double *out = (double *)PyArray_DATA(oa);
        npy_bool *ok = (npy_bool *)PyArray_DATA(okarr);
        Py_BEGIN_ALLOW_THREADS
        for (i = 0; i < n; ++i)
            ok[i] = (npy_bool)op_undistort(k, in[2 * i], in[2 * i + 1], &out[2 * i], &out[2 * i + 1]);
        Py_END_ALLOW_THREADS
    }
    Py_DECREF(ka);
    Py_DECREF(xa);
    return Py_BuildValue("NN", oa, okarr);
fail:
    Py_XDECREF(ka);
    Py_XDECREF(xa);
    Py_XDECREF(oa);
    Py_XDECREF(okarr);
    return NULL;
}

/* ===== end section: camera ===== */

static PyMethodDef core_methods[] = {
    /* ----- methods: P3P ----- */
    {"p3p_batch", core_p3p_batch, METH_VARARGS, core_p3p_batch_doc},
    {"p3p_canonical_lanes", core_p3p_canonical_lanes, METH_VARARGS, core_p3p_canonical_lanes_doc},
    {"p3p_general_lanes", core_p3p_general_lanes, METH_VARARGS, core_p3p_general_lanes_doc},
    /* ----- methods: OLAE and pose ----- */
    {"olae", core_olae, METH_VARARGS, core_olae_doc},
    {"olae_target_init", core_olae_target_init, METH_VARARGS, core_olae_target_init_doc},
    {"olae_tailored", core_olae_tailored, METH_VARARGS, core_olae_tailored_doc},
    {"pose_target_init", core_pose_target_init, METH_VARARGS, core_pose_target_init_doc},
    {"lanes_build", core_lanes_build, METH_NOARGS, core_lanes_build_doc},
    {"estimate_pose", (PyCFunction)(void (*)(void))core_estimate_pose, METH_FASTCALL, core_estimate_pose_doc},
    /* ----- methods: bench ----- */
    {"bench_p3p", bench_p3p, METH_VARARGS, bench_p3p_doc},
    {"bench_olae", bench_olae, METH_VARARGS, bench_olae_doc},
    {"bench_pose", bench_pose, METH_VARARGS, bench_pose_doc},
    {"bench_p3p_batch_lanes", bench_p3p_batch_lanes, METH_VARARGS, bench_p3p_batch_lanes_doc},
    {"p3p_2011", p3p_2011, METH_VARARGS, p3p_2011_doc},
    /* ----- methods: camera ----- */
    {"undistort", core_undistort, METH_VARARGS, core_undistort_doc},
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
