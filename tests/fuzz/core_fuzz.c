/*
 * Fuzz harness over every entry point of the C core (pipeline/core: p3p, olae, pose).
 *
 * One input = a byte string, read as a small header plus doubles (missing bytes are 0):
 *   byte 0  flags: bits 0-3 OLAE point count - 3 (3..16), bit 4 OLAE weights, bit 5 pose GN flag,
 *           bit 6 pose target perturbed by doubles, bit 7 OLAE prior taken raw (not a rotation)
 *   byte 1  pose target preset (mod 3: rect, 1u, 3u); bytes 2-3 pose visibility mask; 4-7 unused
 *   doubles from byte 8 (D[k] = bytes 8+8k .. 15+8k, native order):
 *     D[0..8] bearings f, D[9..17] points P, D[18] a, D[19] b        (P3P, all four variants)
 *     D[20..23] quaternion of the OLAE prior
 *     D[24..71] OLAE body, D[72..119] OLAE cam, D[120..135] OLAE weights
 *     D[136..183] pose bearings (n <= 16), D[184..207] pose target perturbation
 *
 * Beside "no crash" (AddressSanitizer + UndefinedBehaviorSanitizer catch memory and UB),
 * every call's output is checked against the headers' contracts:
 *   P3P: count in 0..4; each solution R orthonormal (|R R^T - I| <= 1e-9, det > 0), R and t finite;
 *        slots >= count untouched;
 *   OLAE: return 1 -> R orthonormal, t finite; return 0 -> R and t all NaN;
 *   pose: return 1 -> R orthonormal, t finite, triple indices valid and seen, 0 <= n_candidates <= 4,
 *         residual finite >= 0, per-point residuals finite where seen and NaN elsewhere;
 *         return 0 -> R, t, residual NaN, triple -1.
 * A violation prints what and where, and abort()s (so libFuzzer and the driver both stop on it).
 *
 * Builds:
 *   libFuzzer: clang -g -O1 -fsanitize=fuzzer,address,undefined -DOP_LIBFUZZER core_fuzz.c ../../pipeline/core/{p3p,olae,pose}.c -lm
 *   driver:    gcc -std=c99 -O1 -g -fsanitize=address,undefined core_fuzz.c core_fuzz_main.c ... -lm
 */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../../pipeline/core/olae.h"
#include "../../pipeline/core/p3p.h"
#include "../../pipeline/core/pose.h"

#include "core_fuzz.h"

#define ORTHO_TOL 1e-9
#define SENTINEL 12345.678

/* survey mode (op_fuzz_survey(1)): count violations instead of aborting on the first */
static int g_survey;
static unsigned long long g_violations, g_inputs_with_violation, g_last_counted_input, g_input_no;
static double g_worst_ortho;
static unsigned long long g_worst_input;
static char g_first[16][160];
static unsigned long long g_first_count[16], g_first_input[16];
static int g_nfirst;

void op_fuzz_survey(int on) { g_survey = on; }

void op_fuzz_survey_report(FILE *fh)
{
    int k;
    fprintf(fh, "survey: violations %llu in %llu inputs; worst |R R^T - I| of a returned rotation %.3g (input #%llu)\n",
            g_violations, g_inputs_with_violation, g_worst_ortho, g_worst_input);
    for (k = 0; k < g_nfirst; ++k)
        fprintf(fh, "VIOLATIONS %llu x %s (first: input #%llu)\n", g_first_count[k], g_first[k], g_first_input[k]);
}

unsigned long long op_fuzz_violations(void) { return g_violations; }

static void violation(const char *what, const char *where, const double *R, const double *t)
{
    if (g_survey) {
        int k, dup = 0;
        char msg[160];
        ++g_violations;
        if (g_last_counted_input != g_input_no) {
            ++g_inputs_with_violation;
            g_last_counted_input = g_input_no;
        }
        snprintf(msg, sizeof msg, "%s: %s", where, what);
        for (k = 0; k < g_nfirst; ++k)
            if (strcmp(g_first[k], msg) == 0) {
                dup = 1;
                ++g_first_count[k];
            }
        if (!dup && g_nfirst < 16) {
            g_first_count[g_nfirst] = 1;
            g_first_input[g_nfirst] = g_input_no;
            strcpy(g_first[g_nfirst++], msg);
        }
        return;
    }
    fprintf(stderr, "INVARIANT VIOLATION in %s: %s\n", where, what);
    if (R)
        fprintf(stderr, "  R = [%.17g %.17g %.17g; %.17g %.17g %.17g; %.17g %.17g %.17g]\n", R[0], R[1], R[2], R[3],
                R[4], R[5], R[6], R[7], R[8]);
    if (t) fprintf(stderr, "  t = [%.17g %.17g %.17g]\n", t[0], t[1], t[2]);
    abort();
}

/* max |R R^T - I| (NaN if R is not finite) and det R */
static double ortho_error(const double *R, double *det)
{
    double e = 0.0;
    int r, c, k;
    for (k = 0; k < 9; ++k)
        if (!isfinite(R[k])) return NAN;
    for (r = 0; r < 3; ++r)
        for (c = 0; c < 3; ++c) {
            double s = 0.0, d;
            for (k = 0; k < 3; ++k) s += R[3 * r + k] * R[3 * c + k];
            d = fabs(s - (r == c ? 1.0 : 0.0));
            if (d > e) e = d;
        }
    *det = R[0] * (R[4] * R[8] - R[5] * R[7]) - R[1] * (R[3] * R[8] - R[5] * R[6]) + R[2] * (R[3] * R[7] - R[4] * R[6]);
    return e;
}

static void check_pose(const double *R, const double *t, const char *where)
{
    double det = 0.0, e = ortho_error(R, &det);
    if (e > g_worst_ortho) {
        g_worst_ortho = e;
        g_worst_input = g_input_no;
    }
    if (!(e <= ORTHO_TOL)) violation("rotation not orthonormal to 1e-9 (or not finite)", where, R, t);
    if (!(fabs(det - 1.0) <= 1e-8)) violation("rotation determinant not +1", where, R, t);
    if (!isfinite(t[0]) || !isfinite(t[1]) || !isfinite(t[2])) violation("translation not finite", where, R, t);
}

static void check_all_nan(const double *x, int n, const char *what, const char *where)
{
    int k;
    for (k = 0; k < n; ++k)
        if (!isnan(x[k])) violation(what, where, 0, 0);
}

static void check_p3p(int n, const double *R, const double *t, const char *where)
{
    int s, k;
    if (n < 0 || n > OP_P3P_MAX_SOLUTIONS) violation("solution count out of 0..4", where, 0, 0);
    for (s = 0; s < n; ++s) check_pose(R + 9 * s, t + 3 * s, where);
    for (s = n; s < OP_P3P_MAX_SOLUTIONS; ++s) {
        for (k = 0; k < 9; ++k)
            if (R[9 * s + k] != SENTINEL) violation("slot beyond the count was written (R)", where, 0, 0);
        for (k = 0; k < 3; ++k)
            if (t[3 * s + k] != SENTINEL) violation("slot beyond the count was written (t)", where, 0, 0);
    }
}

static void fill(double *x, int n, double v)
{
    int k;
    for (k = 0; k < n; ++k) x[k] = v;
}

/* ------------------------------------------------------------------ preset targets and their triples */

static int preset_points(int which, double P[3 * 8])
{
    static const double ext[3][3] = {{0.1, 0.3, 0.0}, {0.1, 0.1, 0.1135}, {0.1, 0.1, 0.3405}};
    int i, n = 0;
    if (which == 0) {
        const double a = 0.1, b = 0.3, c[4][2] = {{-a / 2, -b / 2}, {a / 2, -b / 2}, {a / 2, b / 2}, {-a / 2, b / 2}};
        for (i = 0; i < 4; ++i) {
            P[3 * i] = c[i][0];
            P[3 * i + 1] = c[i][1];
            P[3 * i + 2] = 0.0;
        }
        return 4;
    }
    for (i = 0; i < 8; ++i) {
        P[3 * n] = ((i >> 2) & 1 ? 0.5 : -0.5) * ext[which][0];
        P[3 * n + 1] = ((i >> 1) & 1 ? 0.5 : -0.5) * ext[which][1];
        P[3 * n + 2] = (i & 1 ? 0.5 : -0.5) * ext[which][2];
        ++n;
    }
    return n;
}

/* right-angle triples as pipeline/target.py:find_right_angle_triples (cos tolerance 1e-3), i < k */
static int find_triples(const double *P, int n, int *ijk, double *a, double *b, double *Rbc, double *tbc, int max)
{
    int i, j, k, m = 0, c;
    for (j = 0; j < n; ++j)
        for (i = 0; i < n; ++i)
            for (k = i + 1; k < n; ++k) {
                double u[3], v[3], na, nb, ex[3], ey[3], ez[3], d, ne;
                if (i == j || k == j || m >= max) continue;
                for (c = 0; c < 3; ++c) {
                    u[c] = P[3 * j + c] - P[3 * i + c];
                    v[c] = P[3 * k + c] - P[3 * j + c];
                }
                na = sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2]);
                nb = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
                if (!(na >= 1e-9) || !(nb >= 1e-9) || !isfinite(na) || !isfinite(nb)) continue;
                if (!(fabs(u[0] * v[0] + u[1] * v[1] + u[2] * v[2]) / (na * nb) <= 1e-3)) continue;
                for (c = 0; c < 3; ++c) {
                    ex[c] = u[c] / na;
                    ey[c] = v[c] / nb;
                }
                d = ex[0] * ey[0] + ex[1] * ey[1] + ex[2] * ey[2];
                for (c = 0; c < 3; ++c) ey[c] -= d * ex[c];
                ne = sqrt(ey[0] * ey[0] + ey[1] * ey[1] + ey[2] * ey[2]);
                if (!(ne > 0.0)) continue;
                for (c = 0; c < 3; ++c) ey[c] /= ne;
                ez[0] = ex[1] * ey[2] - ex[2] * ey[1];
                ez[1] = ex[2] * ey[0] - ex[0] * ey[2];
                ez[2] = ex[0] * ey[1] - ex[1] * ey[0];
                ijk[3 * m] = i;
                ijk[3 * m + 1] = j;
                ijk[3 * m + 2] = k;
                a[m] = na;
                b[m] = nb;
                for (c = 0; c < 3; ++c) {
                    Rbc[9 * m + 3 * c] = ex[c];
                    Rbc[9 * m + 3 * c + 1] = ey[c];
                    Rbc[9 * m + 3 * c + 2] = ez[c];
                    tbc[3 * m + c] = P[3 * i + c];
                }
                ++m;
            }
    return m;
}

int op_fuzz_pose_target(int which, const double *perturb, op_pose_target *tg)
{
    double P[3 * 8];
    int ijk[3 * 64], n, m, k;
    double a[64], b[64], Rbc[9 * 64], tbc[3 * 64];
    n = preset_points(which % 3, P);
    if (perturb)
        for (k = 0; k < 3 * n; ++k) P[k] += perturb[k];
    m = find_triples(P, n, ijk, a, b, Rbc, tbc, 64);
    return op_pose_target_init(tg, P, n, ijk, a, b, Rbc, tbc, m);
}

/* ------------------------------------------------------------------ one input */

static void quat_to_R(const double *q, double R[9])
{
    double x = q[0], y = q[1], z = q[2], w = q[3], s = fabs(x);
    if (fabs(y) > s) s = fabs(y);
    if (fabs(z) > s) s = fabs(z);
    if (fabs(w) > s) s = fabs(w);
    if (!(s > 0.0) || !isfinite(s)) {
        x = y = z = 0.0;
        w = 1.0;
    } else {
        double nn;
        x /= s;
        y /= s;
        z /= s;
        w /= s;
        nn = sqrt(x * x + y * y + z * z + w * w);
        x /= nn;
        y /= nn;
        z /= nn;
        w /= nn;
    }
    R[0] = 1 - 2 * (y * y + z * z);
    R[1] = 2 * (x * y - z * w);
    R[2] = 2 * (x * z + y * w);
    R[3] = 2 * (x * y + z * w);
    R[4] = 1 - 2 * (x * x + z * z);
    R[5] = 2 * (y * z - x * w);
    R[6] = 2 * (x * z - y * w);
    R[7] = 2 * (y * z + x * w);
    R[8] = 1 - 2 * (x * x + y * y);
}

static void run_p3p(const double *D)
{
    double R[36], t[12];
    op_orthogonal_geometry g;
    int n, ok;
    fill(R, 36, SENTINEL);
    fill(t, 12, SENTINEL);
    n = op_p3p_kneip(D, D + 9, R, t);
    check_p3p(n, R, t, "op_p3p_kneip");
    fill(R, 36, SENTINEL);
    fill(t, 12, SENTINEL);
    n = op_p3p_kneip_normalized(D, D + 9, R, t);
    check_p3p(n, R, t, "op_p3p_kneip_normalized");
    ok = op_orthogonal_geometry_init(&g, D[18], D[19]);
    if (ok != 0 && ok != 1) violation("geometry init returned neither 0 nor 1", "op_orthogonal_geometry_init", 0, 0);
    fill(R, 36, SENTINEL);
    fill(t, 12, SENTINEL);
    n = op_p3p_kneip_orthogonal(D, &g, R, t);
    check_p3p(n, R, t, "op_p3p_kneip_orthogonal");
    if (!ok && n != 0) violation("solutions for a geometry whose init failed", "op_p3p_kneip_orthogonal", 0, 0);
    fill(R, 36, SENTINEL);
    fill(t, 12, SENTINEL);
    n = op_p3p_kneip_square(D, D[18], R, t);
    check_p3p(n, R, t, "op_p3p_kneip_square");
}

static void check_olae(int ok, const double *R, const double *t, const char *where)
{
    if (ok == 1)
        check_pose(R, t, where);
    else if (ok == 0) {
        check_all_nan(R, 9, "failure without NaN rotation", where);
        check_all_nan(t, 3, "failure without NaN translation", where);
    } else
        violation("return value neither 0 nor 1", where, 0, 0);
}

static void run_olae(const unsigned char *hdr, const double *D)
{
    int n = 3 + (hdr[0] & 15);
    const double *body = D + 24, *cam = D + 72, *w = (hdr[0] & 16) ? D + 120 : 0;
    double R0[9], R[9], t[3];
    op_olae_target tg;
    int ok, raw_prior = (hdr[0] & 128) != 0;
    if (n > 16) n = 16;
    if (raw_prior)
        memcpy(R0, D + 20, 9 * sizeof(double)); /* spans D[20..28]: not a rotation; only "no crash" is checked */
    else
        quat_to_R(D + 20, R0);
    ok = op_olae(body, cam, w, n, R, t);
    check_olae(ok, R, t, "op_olae");
    ok = op_olae_prior(body, cam, w, n, R0, R, t);
    if (!raw_prior) check_olae(ok, R, t, "op_olae_prior");
    ok = op_olae_target_init(&tg, body, w, n);
    if (ok != 0 && ok != 1) violation("init returned neither 0 nor 1", "op_olae_target_init", 0, 0);
    {
        int ok2 = op_olae_tailored(&tg, cam, R, t);
        check_olae(ok2, R, t, "op_olae_tailored");
        if (!ok && ok2) violation("success on a target whose init failed", "op_olae_tailored", R, t);
        ok2 = op_olae_tailored_prior(&tg, cam, R0, R, t);
        if (!raw_prior) check_olae(ok2, R, t, "op_olae_tailored_prior");
    }
}

static void run_pose(const unsigned char *hdr, const double *D)
{
    op_pose_target tg;
    double R[9], t[3], res, resv[OP_POSE_MAX_POINTS];
    int triple[3], ncand, ok, i, n;
    unsigned char vis[OP_POSE_MAX_POINTS];
    unsigned mask = (unsigned)hdr[2] | ((unsigned)hdr[3] << 8);
    if (!op_fuzz_pose_target(hdr[1], (hdr[0] & 64) ? D + 184 : 0, &tg)) return; /* perturbed beyond use */
    n = tg.n;
    for (i = 0; i < n; ++i) vis[i] = (unsigned char)((mask >> i) & 1);
    for (i = 0; i < 2; ++i) {
        const unsigned char *v = i == 0 ? vis : 0;
        int flags = (hdr[0] & 32) ? OP_POSE_GAUSS_NEWTON : 0, k;
        ok = op_estimate_pose(&tg, D + 136, v, flags, R, t, triple, &ncand, &res, resv);
        if (ok == 1) {
            check_pose(R, t, "op_estimate_pose");
            if (ncand < 1 || ncand > OP_P3P_MAX_SOLUTIONS) violation("n_candidates out of 1..4", "op_estimate_pose", R, t);
            if (!(res >= 0.0) || !isfinite(res)) violation("RMS residual not finite >= 0", "op_estimate_pose", R, t);
            for (k = 0; k < 3; ++k)
                if (triple[k] < 0 || triple[k] >= n) violation("triple index out of range", "op_estimate_pose", R, t);
            for (k = 0; k < n; ++k) {
                int seen = (!v || v[k]) && !isnan(D[136 + 3 * k]) && !isnan(D[137 + 3 * k]) && !isnan(D[138 + 3 * k]);
                if (seen && !(isfinite(resv[k]) && resv[k] >= 0.0))
                    violation("residual of a seen emitter not finite >= 0", "op_estimate_pose", R, t);
                if (!seen && !isnan(resv[k])) violation("residual of an unseen emitter not NaN", "op_estimate_pose", R, t);
            }
            for (k = 0; k < 3; ++k) {
                int j = triple[k];
                if ((v && !v[j]) || isnan(D[136 + 3 * j])) violation("triple uses an unseen emitter", "op_estimate_pose", R, t);
            }
        } else if (ok == 0) {
            check_all_nan(R, 9, "failure without NaN rotation", "op_estimate_pose");
            check_all_nan(t, 3, "failure without NaN translation", "op_estimate_pose");
            if (!isnan(res)) violation("failure without NaN residual", "op_estimate_pose", 0, 0);
            if (triple[0] != -1 || triple[1] != -1 || triple[2] != -1)
                violation("failure without triple -1", "op_estimate_pose", 0, 0);
        } else
            violation("return value neither 0 nor 1", "op_estimate_pose", 0, 0);
    }
}

int op_fuzz_one(const uint8_t *data, size_t size)
{
    unsigned char buf[OP_FUZZ_INPUT_BYTES];
    double D[OP_FUZZ_NDOUBLES];
    ++g_input_no;
    memset(buf, 0, sizeof buf);
    memcpy(buf, data, size < sizeof buf ? size : sizeof buf);
    memcpy(D, buf + 8, sizeof D);
    run_p3p(D);
    run_olae(buf, D);
    run_pose(buf, D);
    return 0;
}

#ifdef OP_LIBFUZZER
/* OP_FUZZ_SURVEY=1 in the environment: count invariant violations (report at exit) instead of aborting,
 * so a long run stops only on crashes and sanitizer reports */
static void survey_at_exit(void)
{
    fprintf(stderr, "inputs run %llu\n", g_input_no);
    op_fuzz_survey_report(stderr);
}
int LLVMFuzzerInitialize(int *argc, char ***argv);
int LLVMFuzzerInitialize(int *argc, char ***argv)
{
    const char *s = getenv("OP_FUZZ_SURVEY");
    (void)argc;
    (void)argv;
    if (s && s[0] == '1') {
        op_fuzz_survey(1);
        atexit(survey_at_exit);
    }
    return 0;
}
int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size);
int LLVMFuzzerTestOneInput(const uint8_t *data, size_t size) { return op_fuzz_one(data, size); }
#endif
