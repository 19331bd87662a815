/*
 * Deterministic random/mutation fuzzer for the C core (no clang needed): builds inputs in the
 * layout of core_fuzz.c, from (a) raw random bytes, (b) doubles drawn from a nasty distribution
 * (NaN, +-inf, +-0, denormals, DBL_MAX, 1 +- eps, random bit patterns, 1e-320..1e308) and (c) valid
 * problems (random poses; canonical right-angle triples; OLAE point clouds; rect/1U/3U pose targets)
 * then perturbed (nasty values swapped in, bit flips, near-degenerate scalings, huge/tiny rescaling).
 *
 *   core_fuzz N SEED [FILE...]      replay FILEs (corpus), then N generated inputs
 *   core_fuzz --one INDEX SEED      regenerate and run only input INDEX (to reproduce a report)
 *   core_fuzz --write INDEX SEED F  write input INDEX to file F (for the corpus)
 *   core_fuzz --survey N SEED [FILE...]  replay FILEs, run N inputs, counting invariant violations instead of
 *                                        stopping at the first (sanitizer reports still abort)
 *
 * Input INDEX depends only on (SEED, INDEX), so any report is reproducible.  On abort (an invariant
 * violation, or a sanitizer report with abort_on_error=1) the input is saved as core-fuzz-crash.bin.
 */
#include <float.h>
#include <math.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "core_fuzz.h"

typedef struct {
    uint64_t s;
} rng_t;

static uint64_t next_u64(rng_t *r)
{
    uint64_t z = (r->s += 0x9E3779B97F4A7C15ULL);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
    return z ^ (z >> 31);
}
static double unif(rng_t *r) { return (double)(next_u64(r) >> 11) * (1.0 / 9007199254740992.0); }
static double unif_ab(rng_t *r, double a, double b) { return a + (b - a) * unif(r); }
static int below(rng_t *r, int n) { return (int)(next_u64(r) % (uint64_t)n); }
static double gauss(rng_t *r)
{
    double u = unif(r), v = unif(r);
    if (u < 1e-300) u = 1e-300;
    return sqrt(-2.0 * log(u)) * cos(6.283185307179586 * v);
}

static double nasty(rng_t *r)
{
    static const double k[] = {0.0, -0.0, 1.0, -1.0, 0.5, 2.0, 3.0, 1e-12, 1e-9, 1e-6, 1e-3, 1e3, 1e6, 1e9,
                               1e12, 1e16, 9007199254740992.0, 1e100, 1e-100, 1e300, -1e300, 1e-300, 1e308,
                               DBL_MAX, -DBL_MAX, DBL_MIN, -DBL_MIN, 4.9406564584124654e-324, 1e-310, -1e-310,
                               1.0 + DBL_EPSILON, 1.0 - DBL_EPSILON / 2, 3.141592653589793, 0.1, 0.3, 0.7071067811865476};
    int c = below(r, 10);
    if (c == 0) return NAN;
    if (c == 1) return below(r, 2) ? INFINITY : -INFINITY;
    if (c == 2) { /* any bit pattern: NaN payloads, denormals, everything */
        uint64_t u = next_u64(r);
        double d;
        memcpy(&d, &u, sizeof d);
        return d;
    }
    if (c == 3) return (below(r, 2) ? -1.0 : 1.0) * pow(10.0, unif_ab(r, -323.0, 308.0));
    if (c == 4) return unif_ab(r, -1.0, 1.0);
    return k[below(r, (int)(sizeof k / sizeof k[0]))];
}

static void rand_rot(rng_t *r, double R[9])
{
    double q[4], n = 0.0, x, y, z, w;
    int i;
    for (i = 0; i < 4; ++i) {
        q[i] = gauss(r);
        n += q[i] * q[i];
    }
    n = sqrt(n);
    if (!(n > 1e-12)) {
        q[0] = q[1] = q[2] = 0.0;
        q[3] = n = 1.0;
    }
    x = q[0] / n, y = q[1] / n, z = q[2] / n, w = q[3] / n;
    R[0] = 1 - 2 * (y * y + z * z), R[1] = 2 * (x * y - z * w), R[2] = 2 * (x * z + y * w);
    R[3] = 2 * (x * y + z * w), R[4] = 1 - 2 * (x * x + z * z), R[5] = 2 * (y * z - x * w);
    R[6] = 2 * (x * z - y * w), R[7] = 2 * (y * z + x * w), R[8] = 1 - 2 * (x * x + y * y);
}

/* camera-frame X = R P + t, bearing = X / |X| */
static void bearing(const double R[9], const double t[3], const double *P, double *f)
{
    double X[3], n;
    int c;
    for (c = 0; c < 3; ++c) X[c] = R[3 * c] * P[0] + R[3 * c + 1] * P[1] + R[3 * c + 2] * P[2] + t[c];
    n = sqrt(X[0] * X[0] + X[1] * X[1] + X[2] * X[2]);
    for (c = 0; c < 3; ++c) f[c] = X[c] / n;
}

static void valid_problem(rng_t *r, unsigned char *buf, double *D)
{
    double R[9], t[3], P[9], scale = pow(10.0, unif_ab(r, -3.0, 2.0));
    int i, c, n;
    op_pose_target tg;
    buf[0] = (unsigned char)next_u64(r);
    buf[1] = (unsigned char)below(r, 3);
    buf[2] = (unsigned char)(below(r, 4) ? 0xFF : next_u64(r));
    buf[3] = (unsigned char)(below(r, 4) ? 0xFF : next_u64(r));
    buf[0] &= (unsigned char)~(below(r, 4) ? 64 : 0); /* mostly unperturbed pose targets */
    /* P3P: canonical right-angle triple or general points, seen from a random pose in front */
    rand_rot(r, R);
    D[18] = scale * pow(10.0, unif_ab(r, -1.0, 1.0));
    D[19] = below(r, 4) ? scale * pow(10.0, unif_ab(r, -1.0, 1.0)) : D[18];
    if (below(r, 2)) {
        const double Pc[9] = {0, 0, 0, D[18], 0, 0, D[18], D[19], 0};
        memcpy(P, Pc, sizeof P);
    } else
        for (i = 0; i < 9; ++i) P[i] = scale * unif_ab(r, -1.0, 1.0);
    if (!below(r, 8)) /* near-collinear points */
        for (c = 0; c < 3; ++c) P[6 + c] = 0.5 * (P[c] + P[3 + c]) + scale * pow(10.0, unif_ab(r, -14.0, -2.0)) * gauss(r);
    t[0] = scale * unif_ab(r, -2.0, 2.0);
    t[1] = scale * unif_ab(r, -2.0, 2.0);
    t[2] = scale * unif_ab(r, 2.0, 100.0);
    if (!below(r, 8)) t[2] = scale * pow(10.0, unif_ab(r, -3.0, 6.0)); /* very near / very far */
    for (i = 0; i < 3; ++i) bearing(R, t, P + 3 * i, D + 3 * i);
    memcpy(D + 9, P, sizeof P);
    /* OLAE: cloud, exact or noisy correspondences, weights */
    for (i = 0; i < 4; ++i) D[20 + i] = gauss(r);
    rand_rot(r, R);
    n = 3 + (buf[0] & 15);
    for (i = 0; i < 16; ++i) {
        double *b = D + 24 + 3 * i, *cm = D + 72 + 3 * i, noise = below(r, 2) ? 0.0 : pow(10.0, unif_ab(r, -12.0, 0.0));
        for (c = 0; c < 3; ++c) b[c] = scale * unif_ab(r, -1.0, 1.0);
        if (i >= 3 && !below(r, 6)) /* collinear / coplanar tails */
            for (c = 0; c < 3; ++c) b[c] = b[c - 3] * 0.5 + D[24 + c] * 0.5;
        for (c = 0; c < 3; ++c) cm[c] = R[3 * c] * b[0] + R[3 * c + 1] * b[1] + R[3 * c + 2] * b[2] + t[c] + noise * gauss(r);
        D[120 + i] = below(r, 8) ? unif_ab(r, 0.0, 2.0) : (below(r, 2) ? 0.0 : -1.0);
    }
    (void)n;
    /* pose: a preset target from a random pose in front of the camera */
    for (i = 0; i < 24; ++i) D[184 + i] = below(r, 2) ? 0.0 : 1e-3 * gauss(r);
    if (op_fuzz_pose_target(buf[1], (buf[0] & 64) ? D + 184 : 0, &tg)) {
        double tp[3];
        rand_rot(r, R);
        tp[0] = unif_ab(r, -0.5, 0.5);
        tp[1] = unif_ab(r, -0.5, 0.5);
        tp[2] = unif_ab(r, 0.5, 30.0);
        for (i = 0; i < tg.n; ++i) {
            bearing(R, tp, tg.P + 3 * i, D + 136 + 3 * i);
            if (!below(r, 16)) D[136 + 3 * i] = D[137 + 3 * i] = D[138 + 3 * i] = NAN; /* unseen row */
        }
        if (below(r, 2)) /* pixel-like noise */
            for (i = 0; i < 3 * tg.n; ++i) D[136 + i] += 1e-4 * gauss(r);
    }
}

static void make_input(uint64_t seed, uint64_t index, unsigned char *buf, size_t *len)
{
    rng_t r;
    double D[OP_FUZZ_NDOUBLES];
    int mode, i, k;
    r.s = seed * 0xD1B54A32D192ED03ULL + index * 0x8CB92BA72F3D8DD7ULL + 1;
    next_u64(&r);
    memset(buf, 0, OP_FUZZ_INPUT_BYTES);
    *len = OP_FUZZ_INPUT_BYTES;
    mode = below(&r, 100);
    if (mode < 10) { /* raw bytes */
        *len = (size_t)below(&r, OP_FUZZ_INPUT_BYTES + 1);
        for (i = 0; i < (int)*len; ++i) buf[i] = (unsigned char)next_u64(&r);
        return;
    }
    if (mode < 25) { /* nasty doubles everywhere, random header */
        for (i = 0; i < 8; ++i) buf[i] = (unsigned char)next_u64(&r);
        for (i = 0; i < OP_FUZZ_NDOUBLES; ++i) D[i] = below(&r, 3) ? nasty(&r) : unif_ab(&r, -2.0, 2.0);
        memcpy(buf + 8, D, sizeof D);
        return;
    }
    memset(D, 0, sizeof D);
    valid_problem(&r, buf, D);
    if (below(&r, 2)) /* nasty values swapped in */
        for (k = 1 + below(&r, 4); k > 0; --k) D[below(&r, OP_FUZZ_NDOUBLES)] = nasty(&r);
    if (!below(&r, 5)) /* near-degenerate: tiny relative changes, or a whole section rescaled */
        for (k = 1 + below(&r, 6); k > 0; --k) D[below(&r, OP_FUZZ_NDOUBLES)] *= 1.0 + pow(10.0, unif_ab(&r, -16.0, -4.0)) * gauss(&r);
    if (!below(&r, 10)) {
        static const int start[] = {0, 9, 24, 72, 136};
        static const int count[] = {9, 9, 48, 48, 48};
        int s = below(&r, 5);
        double f = pow(10.0, below(&r, 2) ? unif_ab(&r, 100.0, 308.0) : unif_ab(&r, -320.0, -100.0));
        for (i = 0; i < count[s]; ++i) D[start[s] + i] *= f;
    }
    memcpy(buf + 8, D, sizeof D);
    if (!below(&r, 5)) /* bit flips */
        for (k = 1 + below(&r, 8); k > 0; --k) buf[below(&r, OP_FUZZ_INPUT_BYTES)] ^= (unsigned char)(1u << below(&r, 8));
}

static unsigned char g_buf[OP_FUZZ_INPUT_BYTES];
static size_t g_len;
static long long g_index = -1;

static void on_abort(int sig)
{
    FILE *fh = fopen("core-fuzz-crash.bin", "wb");
    (void)sig;
    if (fh) {
        fwrite(g_buf, 1, g_len, fh);
        fclose(fh);
        fprintf(stderr, "input saved to core-fuzz-crash.bin (generated input index %lld, -1: a replayed file)\n",
                g_index);
    }
    signal(SIGABRT, SIG_DFL);
    abort();
}

int main(int argc, char **argv)
{
    unsigned long long n, seed, i, replayed = 0;
    int a;
    if (argc >= 4 && strcmp(argv[1], "--one") == 0) {
        make_input(strtoull(argv[3], 0, 10), strtoull(argv[2], 0, 10), g_buf, &g_len);
        signal(SIGABRT, on_abort);
        op_fuzz_one(g_buf, g_len);
        printf("input %s of seed %s: ok\n", argv[2], argv[3]);
        return 0;
    }
    if (argc >= 5 && strcmp(argv[1], "--write") == 0) {
        FILE *fh = fopen(argv[4], "wb");
        make_input(strtoull(argv[3], 0, 10), strtoull(argv[2], 0, 10), g_buf, &g_len);
        if (!fh) return 2;
        fwrite(g_buf, 1, g_len, fh);
        fclose(fh);
        return 0;
    }
    if (argc >= 4 && strcmp(argv[1], "--survey") == 0) {
        n = strtoull(argv[2], 0, 10);
        seed = strtoull(argv[3], 0, 10);
        op_fuzz_survey(1);
        for (a = 4; a < argc; ++a) {
            FILE *fh = fopen(argv[a], "rb");
            if (!fh) {
                fprintf(stderr, "cannot open %s\n", argv[a]);
                return 2;
            }
            g_len = fread(g_buf, 1, sizeof g_buf, fh);
            fclose(fh);
            g_index = -1;
            op_fuzz_one(g_buf, g_len);
            ++replayed;
        }
        for (i = 0; i < n; ++i) {
            g_index = (long long)i;
            make_input(seed, i, g_buf, &g_len);
            op_fuzz_one(g_buf, g_len);
            if ((i + 1) % 1000000ULL == 0)
                fprintf(stderr, "%llu inputs, %llu invariant violations so far\n", i + 1, op_fuzz_violations());
        }
        printf("core_fuzz --survey: corpus files replayed %llu, inputs generated %llu (seed %llu), crashes 0, "
               "sanitizer reports 0\n", replayed, n, seed);
        op_fuzz_survey_report(stdout);
        return op_fuzz_violations() ? 1 : 0;
    }
    if (argc < 3) {
        fprintf(stderr, "usage: %s N SEED [FILE...] | --one INDEX SEED | --write INDEX SEED FILE\n", argv[0]);
        return 2;
    }
    n = strtoull(argv[1], 0, 10);
    seed = strtoull(argv[2], 0, 10);
    signal(SIGABRT, on_abort);
    for (a = 3; a < argc; ++a) {
        FILE *fh = fopen(argv[a], "rb");
        if (!fh) {
            fprintf(stderr, "cannot open %s\n", argv[a]);
            return 2;
        }
        g_len = fread(g_buf, 1, sizeof g_buf, fh);
        fclose(fh);
        op_fuzz_one(g_buf, g_len);
        ++replayed;
    }
    for (i = 0; i < n; ++i) {
        g_index = (long long)i;
        make_input(seed, i, g_buf, &g_len);
        op_fuzz_one(g_buf, g_len);
        if (n >= 10000000ULL && (i + 1) % 1000000ULL == 0) fprintf(stderr, "%llu inputs\n", i + 1);
    }
    printf("core_fuzz: corpus files replayed %llu, inputs generated %llu (seed %llu), crashes 0, "
           "invariant violations 0\n", replayed, n, seed);
    return 0;
}
